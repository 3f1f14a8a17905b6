//! Place proxies: one learned embedding per place of the training sites, and the loss that ranks every scan of
//! a batch against all of them (a proxy-NCA loss on squared Euclidean distances, with the tuple radii).
//!
//! Why: the reference ranks each query among the 2,048 clouds of its batch; a batch that fits these CPUs holds
//! a few dozen, and a random few dozen rarely contain the places that look alike. A remembered embedding goes
//! stale as the network moves (the cross-batch memory made training worse), a proxy does not: it is a parameter
//! trained with the network, so every query meets every place of the training data at every step.
//!
//! Places are centres picked greedily along the drives, at least `spacing` apart, so every scan lies within
//! `spacing` of one. A centre within the positive radius of a scan is its positive, beyond the negative radius its
//! negative, and in between neither — the same rule as scan tuples. A proxy joins the loss once seeded: the first
//! batch with one of its scans sets it to their (detached) embeddings' mean, so proxies start on the data.

use super::TrainError;
use super::tuples::TupleRadii;
use candle_core::{D, DType, Device, Tensor, Var};
use std::collections::HashMap;
use std::path::Path;

/// The places of the training data and their learned embeddings.
pub struct PlaceProxies {
    /// Planar position of each place, metres (in the shifted multi-site frame of the training scans).
    pub centers: Vec<[f64; 2]>,
    /// Per training scan, the places within the positive radius.
    positives: Vec<Vec<u32>>,
    /// Per training scan, the places within the negative radius (positives included).
    non_negatives: Vec<Vec<u32>>,
    /// `(places, dim)` embeddings.
    pub weights: Var,
    /// Whether each place's proxy was seeded from data (unseeded ones stay out of the loss).
    seeded: Vec<bool>,
    dim: usize,
}

/// Bucketed neighbour search in the plane (cells of `cell` metres), enough for a few thousand centres.
struct PlaneGrid {
    cell: f64,
    buckets: HashMap<(i64, i64), Vec<u32>>,
}

impl PlaneGrid {
    fn new(cell: f64) -> Self {
        Self {
            cell,
            buckets: HashMap::new(),
        }
    }
    fn key(&self, p: [f64; 2]) -> (i64, i64) {
        (
            (p[0] / self.cell).floor() as i64,
            (p[1] / self.cell).floor() as i64,
        )
    }
    fn insert(&mut self, p: [f64; 2], id: u32) {
        let k = self.key(p);
        self.buckets.entry(k).or_default().push(id);
    }
    /// Ids within `r` of `p` (sorted), given the points the ids index.
    fn within(&self, points: &[[f64; 2]], p: [f64; 2], r: f64) -> Vec<u32> {
        let (cx, cy) = self.key(p);
        let reach = (r / self.cell).ceil() as i64;
        let mut out = Vec::new();
        for dx in -reach..=reach {
            for dy in -reach..=reach {
                if let Some(ids) = self.buckets.get(&(cx + dx, cy + dy)) {
                    for &id in ids {
                        let q = points[id as usize];
                        if (q[0] - p[0]).hypot(q[1] - p[1]) <= r {
                            out.push(id);
                        }
                    }
                }
            }
        }
        out.sort_unstable();
        out
    }
}

impl PlaceProxies {
    /// Places for the training scans at `xy`, at least `spacing` metres apart (`0 < spacing ≤ pos_radius`, so
    /// that every scan has a positive place), with `dim`-d proxies.
    pub fn build(
        xy: &[[f64; 2]],
        radii: TupleRadii,
        spacing: f64,
        dim: usize,
    ) -> Result<Self, TrainError> {
        if !(spacing.is_finite() && spacing > 0.0 && spacing <= radii.pos_radius) {
            return Err(TrainError::Data(format!(
                "place spacing must lie in (0, pos_radius = {} m], got {spacing}",
                radii.pos_radius
            )));
        }
        if xy.is_empty() || dim == 0 {
            return Err(TrainError::Data(
                "place proxies need training scans and a descriptor dimension".into(),
            ));
        }
        let mut centers: Vec<[f64; 2]> = Vec::new();
        let mut grid = PlaneGrid::new(radii.neg_radius.max(spacing));
        for &p in xy {
            if grid.within(&centers, p, spacing).is_empty() {
                grid.insert(p, centers.len() as u32);
                centers.push(p);
            }
        }
        let positives = xy
            .iter()
            .map(|&p| grid.within(&centers, p, radii.pos_radius))
            .collect();
        let non_negatives = xy
            .iter()
            .map(|&p| grid.within(&centers, p, radii.neg_radius))
            .collect();
        let weights = Var::zeros((centers.len(), dim), DType::F32, &Device::Cpu)?;
        Ok(Self {
            seeded: vec![false; centers.len()],
            centers,
            positives,
            non_negatives,
            weights,
            dim,
        })
    }

    /// Number of places.
    pub fn len(&self) -> usize {
        self.centers.len()
    }

    /// True when there are no places.
    pub fn is_empty(&self) -> bool {
        self.centers.is_empty()
    }

    /// Places seeded so far.
    pub fn seeded_count(&self) -> usize {
        self.seeded.iter().filter(|&&s| s).count()
    }

    /// Seeds every unseeded positive place of the scans `batch` with the mean of their detached embeddings
    /// `emb` (B, dim).
    pub fn seed(&mut self, batch: &[usize], emb: &Tensor) -> Result<(), TrainError> {
        let (b, d) = emb.dims2()?;
        if b != batch.len() || d != self.dim {
            return Err(TrainError::Shape(format!(
                "{}-d proxies got {b}×{d} embeddings for {} scans",
                self.dim,
                batch.len()
            )));
        }
        let mut sums: HashMap<u32, (Vec<f32>, usize)> = HashMap::new();
        let mut rows: Option<Vec<Vec<f32>>> = None;
        for (k, &scan) in batch.iter().enumerate() {
            for &c in &self.positives[scan] {
                if self.seeded[c as usize] {
                    continue;
                }
                if rows.is_none() {
                    rows = Some(emb.detach().to_dtype(DType::F32)?.to_vec2()?);
                }
                let Some(row) = rows.as_ref().and_then(|r| r.get(k)) else {
                    continue;
                };
                let e = sums.entry(c).or_insert_with(|| (vec![0.0; d], 0));
                for (s, v) in e.0.iter_mut().zip(row) {
                    *s += v;
                }
                e.1 += 1;
            }
        }
        if sums.is_empty() {
            return Ok(());
        }
        let mut all: Vec<f32> = self.weights.as_tensor().flatten_all()?.to_vec1()?;
        for (c, (sum, n)) in sums {
            let c = c as usize;
            for (j, s) in sum.into_iter().enumerate() {
                all[c * d + j] = s / n as f32;
            }
            self.seeded[c] = true;
        }
        self.weights
            .set(&Tensor::from_vec(all, (self.len(), d), &Device::Cpu)?)?;
        Ok(())
    }

    /// `B × places` positive and negative masks of the scans `batch`; unseeded places are neither.
    pub fn masks(&self, batch: &[usize]) -> (Vec<bool>, Vec<bool>) {
        let p = self.len();
        let mut pos = vec![false; batch.len() * p];
        let mut neg = vec![false; batch.len() * p];
        for (i, &scan) in batch.iter().enumerate() {
            let row = i * p;
            for (c, seeded) in self.seeded.iter().enumerate() {
                neg[row + c] = *seeded;
            }
            for &c in &self.non_negatives[scan] {
                neg[row + c as usize] = false;
            }
            for &c in &self.positives[scan] {
                pos[row + c as usize] = self.seeded[c as usize];
            }
        }
        (pos, neg)
    }

    /// Writes the proxies and their seeded flags (for `--resume`).
    pub fn save(&self, path: &Path) -> Result<(), TrainError> {
        let flags: Vec<u8> = self.seeded.iter().map(|&s| s as u8).collect();
        let mut map = HashMap::new();
        map.insert("proxies".to_string(), self.weights.as_tensor().clone());
        map.insert(
            "seeded".to_string(),
            Tensor::from_vec(flags, self.len(), &Device::Cpu)?,
        );
        candle_core::safetensors::save(&map, path)?;
        Ok(())
    }

    /// Restores what [`PlaceProxies::save`] wrote; the places must be the same (same data and spacing).
    pub fn load(&mut self, path: &Path) -> Result<(), TrainError> {
        let map = candle_core::safetensors::load(path, &Device::Cpu)?;
        let (Some(w), Some(s)) = (map.get("proxies"), map.get("seeded")) else {
            return Err(TrainError::Shape(format!(
                "{}: not a place-proxy file",
                path.display()
            )));
        };
        if w.dims() != [self.len(), self.dim] || s.dims() != [self.len()] {
            return Err(TrainError::Shape(format!(
                "{}: proxies {:?} for {} places of {} dims (other training data or spacing?)",
                path.display(),
                w.dims(),
                self.len(),
                self.dim
            )));
        }
        self.weights.set(&w.to_dtype(DType::F32)?)?;
        self.seeded = s.to_vec1::<u8>()?.into_iter().map(|f| f != 0).collect();
        Ok(())
    }
}

/// Proxy-NCA with several positives: for each query i with a positive and a negative place,
/// `−log(Σ_pos exp(−d²(i,c)/Tu) / Σ_{pos ∪ neg} exp(−d²(i,c)/Tu))`, averaged over those queries; places that
/// are neither are left out; `u` is the mean d² over the pairs in the loss, taken as a constant.
/// `emb` (B,D), `proxies` (P,D), masks `B × P`. Differentiable in both.
pub fn proxy_nca(
    emb: &Tensor,
    proxies: &Tensor,
    pos: &[bool],
    neg: &[bool],
    temperature: f64,
) -> Result<Tensor, TrainError> {
    proxy_nca_in_units(emb, proxies, pos, neg, temperature, None)
}

/// [`proxy_nca`] with the distance unit `u` given (`None`: the batch mean, as `proxy_nca`).
fn proxy_nca_in_units(
    emb: &Tensor,
    proxies: &Tensor,
    pos: &[bool],
    neg: &[bool],
    temperature: f64,
    unit: Option<f64>,
) -> Result<Tensor, TrainError> {
    let (b, d) = emb.dims2()?;
    let (p, dp) = proxies.dims2()?;
    if d != dp || pos.len() != b * p || neg.len() != b * p {
        return Err(TrainError::Shape(format!(
            "proxy NCA: {b}×{d} embeddings, {p}×{dp} proxies, masks of {} and {}",
            pos.len(),
            neg.len()
        )));
    }
    if !(temperature.is_finite() && temperature > 0.0) {
        return Err(TrainError::Data(format!(
            "proxy temperature must be positive, got {temperature}"
        )));
    }
    let dtype = emb.dtype();
    let dev = emb.device();
    let proxies = proxies.to_dtype(dtype)?;
    let sq_e = emb.sqr()?.sum_keepdim(1)?;
    let sq_p = proxies.sqr()?.sum_keepdim(1)?;
    let d2 = sq_e
        .broadcast_add(&sq_p.t()?)?
        .sub(&(emb.matmul(&proxies.t()?)? * 2.0)?)?
        .clamp(0.0, f64::INFINITY)?;
    // Distances are measured in units of their batch mean (a constant): the loss is then blind to the overall
    // scale of the embeddings, which an untrained network sets arbitrarily and which the network could
    // otherwise inflate to sharpen the softmax instead of separating places.
    let unit = match unit {
        Some(u) => u,
        None => {
            let d2_vals: Vec<f64> = d2.to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
            let (sum, n) = d2_vals
                .iter()
                .zip(pos.iter().zip(neg))
                .filter(|(_, (a, n))| **a || **n)
                .fold((0.0, 0usize), |(s, k), (v, _)| (s + v, k + 1));
            if n > 0 && sum > 0.0 {
                sum / n as f64
            } else {
                1.0
            }
        }
    };
    let logits = (d2 * (-1.0 / (temperature * unit)))?;
    let vals: Vec<f64> = logits.to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
    // Row maxima over the places in the loss, as constants: the log-sum-exp shift.
    let mut shift = vec![0f64; b];
    let mut row_weight = vec![0f64; b];
    let mut n_valid = 0usize;
    for i in 0..b {
        let row = i * p..(i + 1) * p;
        let has_pos = pos[row.clone()].iter().any(|&x| x);
        let has_neg = neg[row.clone()].iter().any(|&x| x);
        if has_pos && has_neg {
            row_weight[i] = 1.0;
            n_valid += 1;
            shift[i] = row
                .filter(|&k| pos[k] || neg[k])
                .map(|k| vals[k])
                .fold(f64::NEG_INFINITY, f64::max);
        }
    }
    if n_valid == 0 {
        return Err(TrainError::NoValidTuples);
    }
    let to_t = |v: Vec<f64>, shape: (usize, usize)| -> Result<Tensor, TrainError> {
        Ok(Tensor::from_vec(v, shape, &Device::Cpu)?
            .to_dtype(dtype)?
            .to_device(dev)?)
    };
    let posf: Vec<f64> = pos.iter().map(|&x| x as u8 as f64).collect();
    let allf: Vec<f64> = pos
        .iter()
        .zip(neg)
        .map(|(&a, &n)| (a || n) as u8 as f64)
        .collect();
    let z = logits
        .broadcast_sub(&to_t(shift, (b, 1))?)?
        .clamp(-80.0, 50.0)?
        .exp()?;
    let num = z.mul(&to_t(posf, (b, p))?)?.sum(D::Minus1)?;
    let den = z.mul(&to_t(allf, (b, p))?)?.sum(D::Minus1)?;
    // Rows left out get num = den = 1 so that their log terms are 0 (and masked by the weight anyway).
    let w = to_t(row_weight.clone(), (b, 1))?.squeeze(1)?;
    let one_minus_w = (w.neg()? + 1.0)?;
    let num = num.mul(&w)?.add(&one_minus_w)?;
    let den = den.mul(&w)?.add(&one_minus_w)?;
    let per_row = den.log()?.sub(&num.log()?)?.mul(&w)?;
    Ok((per_row.sum_all()? / n_valid as f64)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(n: usize, step: f64) -> Vec<[f64; 2]> {
        (0..n).map(|i| [i as f64 * step, 0.0]).collect()
    }

    #[test]
    fn places_cover_every_scan_and_follow_the_radii() {
        let xy = line(200, 1.0);
        let radii = TupleRadii::default();
        let pp = PlaceProxies::build(&xy, radii, 5.0, 8).unwrap();
        // Greedy along a line at 1 m: a centre every 6 m (the first scan farther than 5 m).
        assert_eq!(pp.len(), 34);
        for (i, p) in xy.iter().enumerate() {
            assert!(!pp.positives[i].is_empty(), "scan {i} has a positive place");
            for c in 0..pp.len() {
                let dist = (pp.centers[c][0] - p[0]).hypot(pp.centers[c][1] - p[1]);
                assert_eq!(pp.positives[i].contains(&(c as u32)), dist <= 10.0);
                assert_eq!(pp.non_negatives[i].contains(&(c as u32)), dist <= 25.0);
            }
        }
        assert!(PlaceProxies::build(&xy, radii, 12.0, 8).is_err());
        assert!(PlaceProxies::build(&xy, radii, 0.0, 8).is_err());
    }

    #[test]
    fn seeding_sets_the_mean_and_admits_places_to_the_masks() {
        let xy = line(100, 1.0);
        let mut pp = PlaceProxies::build(&xy, TupleRadii::default(), 5.0, 2).unwrap();
        let (pos, neg) = pp.masks(&[0]);
        assert!(!pos.iter().any(|&x| x) && !neg.iter().any(|&x| x));
        // Scans 0 and 3 share the first place (centre at x = 0).
        let emb = Tensor::new(&[[1.0f32, 2.0], [3.0, 6.0]], &Device::Cpu).unwrap();
        pp.seed(&[0, 3], &emb).unwrap();
        let w: Vec<Vec<f32>> = pp.weights.as_tensor().to_vec2().unwrap();
        assert_eq!(w[0], vec![2.0, 4.0]);
        assert!(pp.seeded_count() >= 1);
        // A far scan (x = 99) now sees the first place as a negative.
        let (pos, neg) = pp.masks(&[99]);
        assert!(neg[0] && !pos[0]);
        // Seeding again does not move a seeded proxy.
        pp.seed(&[0], &Tensor::new(&[[9.0f32, 9.0]], &Device::Cpu).unwrap())
            .unwrap();
        let w: Vec<Vec<f32>> = pp.weights.as_tensor().to_vec2().unwrap();
        assert_eq!(w[0], vec![2.0, 4.0]);
    }

    #[test]
    fn save_and_load_round_trip() {
        let xy = line(60, 1.0);
        let mut pp = PlaceProxies::build(&xy, TupleRadii::default(), 5.0, 3).unwrap();
        pp.seed(
            &[0, 30],
            &Tensor::new(&[[1.0f32, 2.0, 3.0], [4.0, 5.0, 6.0]], &Device::Cpu).unwrap(),
        )
        .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.safetensors");
        pp.save(&path).unwrap();
        let mut back = PlaceProxies::build(&xy, TupleRadii::default(), 5.0, 3).unwrap();
        back.load(&path).unwrap();
        assert_eq!(back.seeded, pp.seeded);
        let a: Vec<Vec<f32>> = back.weights.as_tensor().to_vec2().unwrap();
        let b: Vec<Vec<f32>> = pp.weights.as_tensor().to_vec2().unwrap();
        assert_eq!(a, b);
        let mut other = PlaceProxies::build(&line(90, 1.0), TupleRadii::default(), 5.0, 3).unwrap();
        assert!(matches!(other.load(&path), Err(TrainError::Shape(_))));
    }

    /// The loss against a hand computation, and its gradient against finite differences.
    #[test]
    fn proxy_nca_matches_hand_values_and_finite_differences() {
        let dev = Device::Cpu;
        let e = [[0.3f64, -0.2], [1.0, 0.5]];
        let w = [[0.0f64, 0.0], [1.0, 1.0], [-1.0, 0.5]];
        // Query 0: positive place 0, negatives 1 and 2. Query 1: positives 1, negative 0, place 2 neither.
        let pos = [true, false, false, false, true, false];
        let neg = [false, true, true, true, false, false];
        let t = 0.7;
        let sq = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2);
        let in_loss = [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1)];
        let unit = in_loss.iter().map(|&(i, c)| sq(e[i], w[c])).sum::<f64>() / 5.0;
        let d2 = |a: [f64; 2], b: [f64; 2]| sq(a, b) / unit;
        let hand = {
            let l0 = -((-d2(e[0], w[0]) / t).exp()
                / [0, 1, 2]
                    .iter()
                    .map(|&c| (-d2(e[0], w[c]) / t).exp())
                    .sum::<f64>())
            .ln();
            let l1 = -((-d2(e[1], w[1]) / t).exp()
                / [0, 1]
                    .iter()
                    .map(|&c| (-d2(e[1], w[c]) / t).exp())
                    .sum::<f64>())
            .ln();
            (l0 + l1) / 2.0
        };
        let ev = Var::new(&e, &dev).unwrap();
        let wv = Var::new(&w, &dev).unwrap();
        let loss = proxy_nca(ev.as_tensor(), wv.as_tensor(), &pos, &neg, t).unwrap();
        let got = loss.to_scalar::<f64>().unwrap();
        assert!((got - hand).abs() < 1e-12, "{got} vs {hand}");
        let grads = loss.backward().unwrap();
        let ge: Vec<Vec<f64>> = grads.get(ev.as_tensor()).unwrap().to_vec2().unwrap();
        let gw: Vec<Vec<f64>> = grads.get(wv.as_tensor()).unwrap().to_vec2().unwrap();
        // The unit is a constant of the step: differentiate with it held fixed.
        let f = |e: &[[f64; 2]; 2], w: &[[f64; 2]; 3]| -> f64 {
            proxy_nca_in_units(
                &Tensor::new(e, &dev).unwrap(),
                &Tensor::new(w, &dev).unwrap(),
                &pos,
                &neg,
                t,
                Some(unit),
            )
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
        };
        let h = 1e-6;
        for i in 0..2 {
            for j in 0..2 {
                let (mut a, mut b) = (e, e);
                a[i][j] += h;
                b[i][j] -= h;
                let fd = (f(&a, &w) - f(&b, &w)) / (2.0 * h);
                assert!((fd - ge[i][j]).abs() < 1e-6, "d/de[{i}][{j}]");
            }
        }
        for c in 0..3 {
            for j in 0..2 {
                let (mut a, mut b) = (w, w);
                a[c][j] += h;
                b[c][j] -= h;
                let fd = (f(&e, &a) - f(&e, &b)) / (2.0 * h);
                assert!((fd - gw[c][j]).abs() < 1e-6, "d/dw[{c}][{j}]");
            }
        }
        // Place 2 is neither for query 1 and only a negative for query 0: its gradient comes from query 0 alone.
        assert!(gw[2][0].abs() > 0.0);
        assert!(matches!(
            proxy_nca(ev.as_tensor(), wv.as_tensor(), &[false; 6], &neg, t),
            Err(TrainError::NoValidTuples)
        ));
    }
}
