//! Multi-staged backpropagation (MinkLoc3Dv2): the exact gradient of a loss over a large batch, with the
//! memory of one chunk's graph.
//!
//! 1. The embeddings of every chunk, in training mode (BatchNorm statistics per chunk, as the reference), with
//!    no graph kept; the BatchNorm running statistics are put back afterwards, so this pass leaves no trace.
//! 2. The loss over the whole batch of embeddings, and its gradient with respect to them.
//! 3. Each chunk again with the graph, backpropagating `Σ embedding · its gradient`; the parameter gradients of
//!    the chunks add up to the gradient of the whole-batch loss.
//!
//! The price is one extra forward pass; in exchange the ranking loss sees the whole batch exactly, not a stale
//! memory of earlier batches.

use super::TrainError;
use crate::net::minkunext::{MinkUNeXt, Mode, SparseInput};
use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

/// The loss value, the parameter gradients of `loss(all embeddings)` over the chunks `inputs`, computed in
/// three stages (see the module docs), and the embeddings themselves (detached). `loss` gets the `(B, D)`
/// embeddings of all chunks, in order. Only the model's parameters keep a gradient between chunks, so the memory
/// held is one chunk's graph.
pub fn multi_staged_grads(
    model: &MinkUNeXt,
    inputs: &[SparseInput],
    loss: impl Fn(&Tensor) -> Result<Tensor, TrainError>,
) -> Result<(f64, GradStore, Tensor), TrainError> {
    let net = |e: crate::net::NetError| TrainError::Data(e.to_string());
    // Stage 1: embeddings without a graph; the running statistics are restored so that stage 3 counts once.
    let stats = model.batch_norm_state().map_err(net)?;
    let mut chunks = Vec::with_capacity(inputs.len());
    for input in inputs {
        chunks.push(model.forward(input, Mode::Train).map_err(net)?.detach());
    }
    model.restore_batch_norm_state(&stats).map_err(net)?;
    // Stage 2: the whole-batch loss and its gradient with respect to the embeddings.
    let all = Var::from_tensor(&Tensor::cat(&chunks, 0)?)?;
    let l = loss(all.as_tensor())?;
    let value = l.to_scalar::<f32>()? as f64;
    let g_all = l
        .backward()?
        .get(all.as_tensor())
        .cloned()
        .ok_or_else(|| TrainError::Data("the loss does not depend on the embeddings".into()))?;
    // Stage 3: each chunk with its graph, backpropagating its slice of the embedding gradient.
    let vars = model.varmap().all_vars();
    let mut grads = GradStore::default();
    let mut start = 0;
    for (input, e) in inputs.iter().zip(&chunks) {
        let n = e.dim(0)?;
        let g = g_all.narrow(0, start, n)?;
        start += n;
        let emb = model.forward(input, Mode::Train).map_err(net)?;
        let mut chunk_grads = (emb * g)?.sum_all()?.backward()?;
        for v in &vars {
            let Some(cg) = chunk_grads.remove(v.as_tensor()) else {
                continue;
            };
            let sum = match grads.get(v.as_tensor()) {
                Some(prev) => (prev + cg)?,
                None => cg,
            };
            grads.insert(v.as_tensor(), sum);
        }
    }
    Ok((value, grads, all.as_tensor().detach()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::MinkConfig;
    use crate::train::loss::{SmoothApParams, truncated_smooth_ap};
    use rand::{Rng, SeedableRng};

    fn cloud(seed: u64) -> Vec<[i32; 3]> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut c: Vec<[i32; 3]> = (0..300)
            .map(|_| {
                [
                    rng.random_range(-40..40),
                    rng.random_range(-40..40),
                    rng.random_range(-6..6),
                ]
            })
            .collect();
        c.sort();
        c.dedup();
        c
    }

    #[test]
    fn multi_staged_gradients_equal_single_stage_gradients() {
        let model = MinkUNeXt::init(MinkConfig::Tiny, 4).unwrap();
        // Two chunks of 3 clouds; places: 0 = {0, 3}, 1 = {1, 4}, 2 = {2, 5} (positives across the chunks).
        let chunks: Vec<SparseInput> = [[0u64, 1, 2], [3, 4, 5]]
            .iter()
            .map(|ids| {
                let clouds: Vec<_> = ids.iter().map(|&i| cloud(i % 3 * 10 + i / 3)).collect();
                SparseInput::from_clouds(&clouds).unwrap()
            })
            .collect();
        let b = 6;
        let mut pos = vec![false; b * b];
        let mut neg = vec![false; b * b];
        for i in 0..b {
            for j in 0..b {
                pos[i * b + j] = i != j && i % 3 == j % 3;
                neg[i * b + j] = i % 3 != j % 3;
            }
        }
        let params = SmoothApParams {
            tau: 0.1,
            positives_per_query: 1,
        };
        let loss = |e: &Tensor| truncated_smooth_ap(e, &pos, &neg, &params);
        let stats = model.batch_norm_state().unwrap();
        // Single stage: both chunks' graphs at once, one backward.
        let embs: Vec<Tensor> = chunks
            .iter()
            .map(|c| model.forward(c, Mode::Train).unwrap())
            .collect();
        let l = loss(&Tensor::cat(&embs, 0).unwrap()).unwrap();
        let single_value = l.to_scalar::<f32>().unwrap() as f64;
        let single = l.backward().unwrap();
        let single_stats = model.batch_norm_state().unwrap();
        model.restore_batch_norm_state(&stats).unwrap();
        let (value, staged, staged_emb) = multi_staged_grads(&model, &chunks, loss).unwrap();
        assert_eq!(staged_emb.dims2().unwrap(), (6, model.config.out_dim()));
        assert!(
            (value - single_value).abs() < 1e-6,
            "{value} vs {single_value}"
        );
        let vars = model.varmap().all_vars();
        let (mut compared, mut nonzero) = (0, 0);
        for v in &vars {
            let (Some(a), Some(g)) = (single.get(v.as_tensor()), staged.get(v.as_tensor())) else {
                assert!(single.get(v.as_tensor()).is_none() && staged.get(v.as_tensor()).is_none());
                continue;
            };
            let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
            let g: Vec<f32> = g.flatten_all().unwrap().to_vec1().unwrap();
            let diff: f64 = a
                .iter()
                .zip(&g)
                .map(|(x, y)| ((x - y) as f64).powi(2))
                .sum::<f64>()
                .sqrt();
            let norm: f64 = a.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
            if norm > 0.0 {
                nonzero += 1;
                assert!(
                    diff <= 1e-5 * norm,
                    "relative gradient difference {} ",
                    diff / norm
                );
            }
            compared += 1;
        }
        assert!(
            compared > 100 && nonzero > 100,
            "{compared} tensors, {nonzero} with gradient"
        );
        // The staged run counted each chunk's statistics once, as the single-stage run did.
        let staged_stats = model.batch_norm_state().unwrap();
        for ((m1, v1, n1), (m2, v2, n2)) in single_stats.iter().zip(&staged_stats) {
            assert_eq!(n1, n2);
            let d = (m1 - m2)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                + (v1 - v2)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
            assert!(d < 1e-6, "running statistics differ by {d}");
        }
    }
}
