//! GeM pooling per batch item as one fused op: `y[b, c] = (mean_i max(x[i, c], ε)^p)^(1/p)` over the rows of
//! item `b`, with its gradients in `x` and in the learned exponent `p`.
//!
//! Built from candle primitives, the pooling narrowed the features once per batch item, and the backward pass
//! of each narrow pads its gradient back to the whole `[N, C]` matrix: a cost that grows with the square of the
//! batch size (a 64-scan training step spent most of its backward pass there). Here it is one pass each way.
//!
//! With `z = max(x, ε)^p` and `m = mean z`: `∂y/∂x = m^(1/p − 1) · x^(p − 1) / n` where `x > ε` (else 0), and
//! `∂y/∂p = y · (−ln m / p² + mean(z ln x) / (m p))`.

use candle_core::{CpuStorage, CustomOp2, Layout, Shape, Storage, Tensor};
use rayon::prelude::*;

/// The clamp below which features do not contribute gradient (the reference's `clamp(min=eps)`).
pub const EPS: f64 = 1e-6;

struct GemOp {
    segments: Vec<usize>,
}

fn slice<T: candle_core::WithDType>(s: &CpuStorage, l: &Layout) -> candle_core::Result<Vec<f64>> {
    let all = s.as_slice::<T>()?;
    let Some((a, b)) = l.contiguous_offsets() else {
        candle_core::bail!("GeM needs contiguous tensors");
    };
    Ok(all[a..b].iter().map(|v| v.to_f64()).collect())
}

fn values(s: &CpuStorage, l: &Layout) -> candle_core::Result<Vec<f64>> {
    match s {
        CpuStorage::F32(_) => slice::<f32>(s, l),
        CpuStorage::F64(_) => slice::<f64>(s, l),
        _ => candle_core::bail!("GeM supports f32 and f64"),
    }
}

impl GemOp {
    fn starts(&self, n: usize) -> candle_core::Result<Vec<usize>> {
        let mut starts = Vec::with_capacity(self.segments.len() + 1);
        let mut s = 0;
        starts.push(0);
        for &k in &self.segments {
            if k == 0 {
                candle_core::bail!("GeM: a batch item has no voxels");
            }
            s += k;
            starts.push(s);
        }
        if s != n {
            candle_core::bail!("GeM: segments cover {s} rows of {n}");
        }
        Ok(starts)
    }

    /// Per (item, channel): m = mean z and mean(z ln x).
    fn moments(&self, x: &[f64], c: usize, p: f64, starts: &[usize]) -> Vec<(f64, f64)> {
        (0..self.segments.len())
            .into_par_iter()
            .flat_map_iter(|b| {
                let (lo, hi) = (starts[b], starts[b + 1]);
                let n = (hi - lo) as f64;
                let mut acc = vec![(0.0f64, 0.0f64); c];
                for row in x[lo * c..hi * c].chunks_exact(c) {
                    for (a, &v) in acc.iter_mut().zip(row) {
                        let v = v.max(EPS);
                        let lv = v.ln();
                        let z = (p * lv).exp();
                        a.0 += z;
                        a.1 += z * lv;
                    }
                }
                acc.into_iter().map(move |(m, zl)| (m / n, zl / n))
            })
            .collect()
    }
}

fn storage(v: Vec<f64>, like: &CpuStorage) -> CpuStorage {
    match like {
        CpuStorage::F64(_) => CpuStorage::F64(v),
        _ => CpuStorage::F32(v.into_iter().map(|x| x as f32).collect()),
    }
}

impl CustomOp2 for GemOp {
    fn name(&self) -> &'static str {
        "gem-pool"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (n, c) = l1.shape().dims2()?;
        let p = values(s2, l2)?.first().copied().unwrap_or(3.0);
        let x = values(s1, l1)?;
        let starts = self.starts(n)?;
        let y: Vec<f64> = self
            .moments(&x, c, p, &starts)
            .into_iter()
            .map(|(m, _)| (m.ln() / p).exp())
            .collect();
        Ok((storage(y, s1), Shape::from((self.segments.len(), c))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        p: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (x, p, grad) = (x.contiguous()?, p.contiguous()?, grad.contiguous()?);
        let (n, c) = x.dims2()?;
        let (xs, xl) = x.storage_and_layout();
        let (ps, pl) = p.storage_and_layout();
        let (gs, gl) = grad.storage_and_layout();
        let (Storage::Cpu(xs), Storage::Cpu(ps), Storage::Cpu(gs)) = (&*xs, &*ps, &*gs) else {
            candle_core::bail!("GeM backward runs on the CPU only");
        };
        let pv = values(ps, pl)?.first().copied().unwrap_or(3.0);
        let xv = values(xs, xl)?;
        let g = values(gs, gl)?;
        let starts = self.starts(n)?;
        let mom = self.moments(&xv, c, pv, &starts);
        let mut dx = vec![0.0f64; n * c];
        let mut dp = 0.0;
        for b in 0..self.segments.len() {
            let (lo, hi) = (starts[b], starts[b + 1]);
            let nb = (hi - lo) as f64;
            for k in 0..c {
                let (m, zl) = mom[b * c + k];
                let y = (m.ln() / pv).exp();
                let gy = g[b * c + k];
                dp += gy * y * (-m.ln() / (pv * pv) + zl / (m * pv));
                // m^(1/p − 1) / n, shared by the item's rows.
                let scale = gy * (m.ln() * (1.0 / pv - 1.0)).exp() / nb;
                for i in lo..hi {
                    let v = xv[i * c + k];
                    if v > EPS {
                        dx[i * c + k] = scale * ((pv - 1.0) * v.ln()).exp();
                    }
                }
            }
        }
        let dev = x.device();
        let dx = Tensor::from_vec(dx, (n, c), dev)?.to_dtype(x.dtype())?;
        let dp = Tensor::from_vec(vec![dp], p.shape(), dev)?.to_dtype(p.dtype())?;
        Ok((Some(dx), Some(dp)))
    }
}

/// GeM pooling of `x [N, C]` per batch item (`segments[b]` consecutive rows each) with the exponent `p` (one
/// value); returns `[B, C]`, differentiable in `x` and `p`.
pub fn gem_fused(x: &Tensor, p: &Tensor, segments: &[usize]) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op2(
        &p.contiguous()?,
        GemOp {
            segments: segments.to_vec(),
        },
    )
}
