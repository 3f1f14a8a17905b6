//! Metric-learning losses on a batch of embeddings `(B, D)`: Truncated Smooth AP (the loss MinkUNeXt trains with,
//! docs/minkunext.md §5) and a batch-hard triplet loss. Both are built from candle primitives that have correct
//! gradients (no fused candle-nn ops), and are checked against finite differences.
//!
//! Masks are row-major `B × K` booleans: `pos[i*K + j]` says key j is a positive of query i (never i itself).
//! The keys are the batch itself (`K = B`) or, with a cross-batch memory, the batch followed by detached
//! embeddings of earlier batches: the reference ranks each query among 2,048 clouds per batch, which these CPUs
//! cannot hold in one backward pass, and a memory of recent embeddings gives the ranking those candidates back.

use super::TrainError;
use candle_core::{D, DType, Device, Tensor};

/// Pairwise Euclidean distances `(B, B)` of the rows of `emb`, differentiable (a tiny floor inside the square
/// root keeps the diagonal's gradient finite).
pub fn pairwise_distances(emb: &Tensor) -> Result<Tensor, TrainError> {
    cross_distances(emb, emb)
}

/// Euclidean distances `(B, K)` from the rows of `q` to the rows of `keys`, differentiable in both.
pub fn cross_distances(q: &Tensor, keys: &Tensor) -> Result<Tensor, TrainError> {
    let sq_q = q.sqr()?.sum_keepdim(1)?; // (B,1)
    let sq_k = keys.sqr()?.sum_keepdim(1)?; // (K,1)
    let gram = q.matmul(&keys.t()?)?;
    let d2 = sq_q.broadcast_add(&sq_k.t()?)?.sub(&(gram * 2.0)?)?;
    Ok(d2.clamp(1e-12, f64::INFINITY)?.sqrt()?)
}

/// Parameters of Truncated Smooth AP.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SmoothApParams {
    /// Sigmoid temperature τ (0.01 in MinkUNeXt).
    pub tau: f64,
    /// Number of most-similar positives per query that enter the AP (4 in MinkUNeXt).
    pub positives_per_query: usize,
}

impl Default for SmoothApParams {
    fn default() -> Self {
        Self {
            tau: 0.01,
            positives_per_query: 4,
        }
    }
}

fn check_masks(b: usize, k: usize, pos: &[bool], neg: &[bool]) -> Result<(), TrainError> {
    if pos.len() != b * k || neg.len() != b * k {
        return Err(TrainError::Shape(format!(
            "masks must be {b}×{k}, got {} and {} entries",
            pos.len(),
            neg.len()
        )));
    }
    Ok(())
}

/// Truncated Smooth AP loss = 1 − mean over valid queries of the smoothed average precision of each query's
/// `positives_per_query` most similar positives, similarity = −Euclidean distance. Queries without positives
/// are left out; a batch with none is [`TrainError::NoValidTuples`].
pub fn truncated_smooth_ap(
    emb: &Tensor,
    pos: &[bool],
    neg: &[bool],
    params: &SmoothApParams,
) -> Result<Tensor, TrainError> {
    truncated_smooth_ap_against(emb, emb, pos, neg, params)
}

/// [`truncated_smooth_ap`] of the queries `q` (B,D) ranked among `keys` (K,D), masks `B × K`.
pub fn truncated_smooth_ap_against(
    q: &Tensor,
    keys: &Tensor,
    pos: &[bool],
    neg: &[bool],
    params: &SmoothApParams,
) -> Result<Tensor, TrainError> {
    let (b, _) = q.dims2()?;
    let (nk, _) = keys.dims2()?;
    check_masks(b, nk, pos, neg)?;
    let k = params.positives_per_query.max(1);
    let dev = q.device();
    let dtype = q.dtype();
    let sim = cross_distances(q, keys)?.neg()?; // (B,K)
    let sim_vals: Vec<f64> = sim.to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;

    // The k most similar positives of each query (chosen on detached values, as the reference does).
    let mut closest = vec![0u32; b * k];
    let mut valid = vec![0f64; b * k];
    let mut self_mask = vec![1f64; b * k * nk];
    let mut query_weight = vec![0f64; b];
    let mut n_valid_queries = 0usize;
    for q in 0..b {
        let mut cand: Vec<usize> = (0..nk).filter(|&j| pos[q * nk + j]).collect();
        cand.sort_by(|&x, &y| sim_vals[q * nk + y].total_cmp(&sim_vals[q * nk + x]));
        let n = cand.len().min(k);
        for j in 0..k {
            let idx = if j < n { cand[j] } else { q };
            closest[q * k + j] = idx as u32;
            if j < n {
                valid[q * k + j] = 1.0;
                self_mask[(q * k + j) * nk + idx] = 0.0;
            }
        }
        if n > 0 {
            query_weight[q] = 1.0 / n as f64;
            n_valid_queries += 1;
        }
    }
    if n_valid_queries == 0 {
        return Err(TrainError::NoValidTuples);
    }
    let to_t = |v: Vec<f64>, shape: &[usize]| -> Result<Tensor, TrainError> {
        Ok(Tensor::from_vec(v, shape, &Device::Cpu)?
            .to_dtype(dtype)?
            .to_device(dev)?)
    };
    let idx = Tensor::from_vec(closest, (b, k), dev)?;
    let s_pos = sim.gather(&idx, 1)?; // (B,k)
    let diff = sim.unsqueeze(1)?.broadcast_sub(&s_pos.unsqueeze(2)?)?; // (B,k,K): s(q,z) − s(q,p)
    let expo = (diff * (-1.0 / params.tau))?.clamp(-50.0, 50.0)?;
    let sig = (expo.exp()? + 1.0)?.recip()?;
    let posf: Vec<f64> = pos.iter().map(|&p| p as u8 as f64).collect();
    let negf: Vec<f64> = neg.iter().map(|&p| p as u8 as f64).collect();
    let pos_w = to_t(posf, &[b, 1, nk])?.broadcast_mul(&to_t(self_mask, &[b, k, nk])?)?;
    let neg_w = to_t(negf, &[b, 1, nk])?;
    let r_p = (sig.mul(&pos_w)?.sum(D::Minus1)? + 1.0)?; // (B,k)
    let r_all = r_p.add(&sig.broadcast_mul(&neg_w)?.sum(D::Minus1)?)?;
    let ratio = r_p.div(&r_all)?.mul(&to_t(valid, &[b, k])?)?;
    let ap_q = ratio.sum(1)?.mul(&to_t(query_weight, &[b])?)?; // (B)
    let mean_ap = (ap_q.sum_all()? / n_valid_queries as f64)?;
    Ok((mean_ap.neg()? + 1.0)?)
}

/// Batch-hard triplet loss: for each query with a positive and a negative in the batch,
/// max(0, d(hardest positive) − d(hardest negative) + margin), averaged over those queries.
pub fn batch_hard_triplet(
    emb: &Tensor,
    pos: &[bool],
    neg: &[bool],
    margin: f64,
) -> Result<Tensor, TrainError> {
    batch_hard_triplet_against(emb, emb, pos, neg, margin)
}

/// [`batch_hard_triplet`] of the queries `q` (B,D) with their hardest positive and negative among `keys` (K,D),
/// masks `B × K`.
pub fn batch_hard_triplet_against(
    q_emb: &Tensor,
    keys: &Tensor,
    pos: &[bool],
    neg: &[bool],
    margin: f64,
) -> Result<Tensor, TrainError> {
    let (b, _) = q_emb.dims2()?;
    let (nk, _) = keys.dims2()?;
    check_masks(b, nk, pos, neg)?;
    let dist = cross_distances(q_emb, keys)?;
    let d: Vec<f64> = dist.to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
    let (mut rows, mut hp, mut hn) = (Vec::new(), Vec::new(), Vec::new());
    for q in 0..b {
        let p = (0..nk)
            .filter(|&j| pos[q * nk + j])
            .max_by(|&x, &y| d[q * nk + x].total_cmp(&d[q * nk + y]));
        let n = (0..nk)
            .filter(|&j| neg[q * nk + j])
            .min_by(|&x, &y| d[q * nk + x].total_cmp(&d[q * nk + y]));
        if let (Some(p), Some(n)) = (p, n) {
            rows.push(q as u32);
            hp.push(p as u32);
            hn.push(n as u32);
        }
    }
    if rows.is_empty() {
        return Err(TrainError::NoValidTuples);
    }
    let m = rows.len();
    let dev = q_emb.device();
    let sel = dist.index_select(&Tensor::from_vec(rows, m, dev)?, 0)?; // (m,B)
    let dp = sel.gather(&Tensor::from_vec(hp, (m, 1), dev)?, 1)?;
    let dn = sel.gather(&Tensor::from_vec(hn, (m, 1), dev)?, 1)?;
    Ok(((dp - dn)? + margin)?.relu()?.mean_all()?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;
    use rand::{Rng, SeedableRng};

    fn setup(b: usize, dim: usize, seed: u64) -> (Vec<f64>, Vec<bool>, Vec<bool>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        // Places on a line, two scans per place; embeddings = noisy place coordinate.
        let places: Vec<f64> = (0..b).map(|i| (i / 2) as f64 * 12.0).collect();
        let emb: Vec<f64> = (0..b * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut pos = vec![false; b * b];
        let mut neg = vec![false; b * b];
        for i in 0..b {
            for j in 0..b {
                let d = (places[i] - places[j]).abs();
                pos[i * b + j] = i != j && d < 10.0;
                neg[i * b + j] = d > 20.0;
            }
        }
        (emb, pos, neg)
    }

    fn finite_difference_check(f: impl Fn(&Tensor) -> Tensor, emb: &[f64], shape: (usize, usize)) {
        let var = Var::from_vec(emb.to_vec(), shape, &Device::Cpu).unwrap();
        let loss = f(var.as_tensor());
        let grads = loss.backward().unwrap();
        let g: Vec<f64> = grads
            .get(&var)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let h = 1e-6;
        let mut max_abs = 0f64;
        for i in 0..emb.len() {
            let eval = |delta: f64| {
                let mut e = emb.to_vec();
                e[i] += delta;
                let t = Tensor::from_vec(e, shape, &Device::Cpu).unwrap();
                f(&t).to_scalar::<f64>().unwrap()
            };
            let fd = (eval(h) - eval(-h)) / (2.0 * h);
            max_abs = max_abs.max(fd.abs());
            assert!(
                (fd - g[i]).abs() < 1e-5 + 1e-3 * fd.abs(),
                "entry {i}: autodiff {} vs fd {fd}",
                g[i]
            );
        }
        assert!(
            max_abs > 1e-4,
            "gradient is identically ~0: the check would be vacuous"
        );
    }

    #[test]
    fn smooth_ap_gradient_matches_finite_differences() {
        let (emb, pos, neg) = setup(8, 3, 1);
        // A larger temperature keeps the sigmoids in their smooth range so the FD check is meaningful.
        let params = SmoothApParams {
            tau: 0.5,
            positives_per_query: 2,
        };
        finite_difference_check(
            |e| truncated_smooth_ap(e, &pos, &neg, &params).unwrap(),
            &emb,
            (8, 3),
        );
    }

    #[test]
    fn losses_against_remembered_keys_match_finite_differences() {
        // Queries: the first 4 of 8 scans (variables); keys: those 4 followed by the other 4 as constants.
        let (emb, pos, neg) = setup(8, 3, 4);
        let (b, k) = (4, 8);
        let qpos: Vec<bool> = pos[..b * k].to_vec();
        let qneg: Vec<bool> = neg[..b * k].to_vec();
        let mem = Tensor::from_vec(emb[b * 3..].to_vec(), (k - b, 3), &Device::Cpu).unwrap();
        let params = SmoothApParams {
            tau: 0.5,
            positives_per_query: 2,
        };
        let keys = |e: &Tensor| Tensor::cat(&[e, &mem], 0).unwrap();
        finite_difference_check(
            |e| truncated_smooth_ap_against(e, &keys(e), &qpos, &qneg, &params).unwrap(),
            &emb[..b * 3],
            (b, 3),
        );
        finite_difference_check(
            |e| batch_hard_triplet_against(e, &keys(e), &qpos, &qneg, 2.0).unwrap(),
            &emb[..b * 3],
            (b, 3),
        );
        // With every key in the batch the two forms agree.
        let all = Tensor::from_vec(emb.clone(), (8, 3), &Device::Cpu).unwrap();
        let a = truncated_smooth_ap(&all, &pos, &neg, &params)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        let c = truncated_smooth_ap_against(&all, &all, &pos, &neg, &params)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        assert_eq!(a, c);
        assert!(matches!(
            truncated_smooth_ap_against(&all, &mem, &pos, &neg, &params),
            Err(TrainError::Shape(_))
        ));
    }

    #[test]
    fn triplet_gradient_matches_finite_differences() {
        let (emb, pos, neg) = setup(8, 3, 2);
        finite_difference_check(
            |e| batch_hard_triplet(e, &pos, &neg, 2.0).unwrap(),
            &emb,
            (8, 3),
        );
    }

    #[test]
    fn smooth_ap_is_zero_for_a_perfect_embedding_and_high_for_a_bad_one() {
        let b = 6;
        let (_, pos, neg) = setup(b, 1, 3);
        // Perfect: embedding = place coordinate, positives coincide, negatives far away.
        let good: Vec<f32> = (0..b).map(|i| (i / 2) as f32 * 10.0).collect();
        let bad: Vec<f32> = (0..b)
            .map(|i| if i % 2 == 0 { 0.0 } else { 100.0 + i as f32 })
            .collect();
        let p = SmoothApParams::default();
        let l_good = truncated_smooth_ap(
            &Tensor::from_vec(good, (b, 1), &Device::Cpu).unwrap(),
            &pos,
            &neg,
            &p,
        )
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
        let l_bad = truncated_smooth_ap(
            &Tensor::from_vec(bad, (b, 1), &Device::Cpu).unwrap(),
            &pos,
            &neg,
            &p,
        )
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
        assert!(l_good < 1e-3, "{l_good}");
        assert!(l_bad > 0.3, "{l_bad}");
        let none = vec![false; b * b];
        assert!(matches!(
            truncated_smooth_ap(
                &Tensor::zeros((b, 1), DType::F32, &Device::Cpu).unwrap(),
                &none,
                &neg,
                &p
            ),
            Err(TrainError::NoValidTuples)
        ));
        assert!(matches!(
            truncated_smooth_ap(
                &Tensor::zeros((b, 1), DType::F32, &Device::Cpu).unwrap(),
                &pos[..4],
                &neg,
                &p
            ),
            Err(TrainError::Shape(_))
        ));
    }
}
