//! Channel LayerNorm of each row of `[N, C]` features as one fused op, forward and backward: candle's
//! composition (mean, subtract, square, mean, add, sqrt, divide, multiply, add) allocates nine tensors forward
//! and about twice as many backward, and the network applies 21 LayerNorms per pass. Per row:
//! `y = (x − μ) / σ · w + b`, `σ = √(var + eps)` (biased variance); backward with `x̂ = (x − μ) / σ`,
//! `g' = g · w`: `∂x = (g' − mean(g') − x̂ · mean(g' · x̂)) / σ`, `∂w = Σ g · x̂`, `∂b = Σ g`.

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Storage, Tensor};
use rayon::prelude::*;

/// Rows per parallel task.
const ROWS: usize = 256;

trait Real: Copy + Send + Sync + candle_core::WithDType {
    fn f(self) -> f64;
    fn of(v: f64) -> Self;
}
impl Real for f32 {
    fn f(self) -> f64 {
        self as f64
    }
    fn of(v: f64) -> Self {
        v as f32
    }
}
impl Real for f64 {
    fn f(self) -> f64 {
        self
    }
    fn of(v: f64) -> Self {
        v
    }
}

/// Mean and 1/σ of one row.
#[inline]
fn moments<T: Real>(r: &[T], eps: f64) -> (f64, f64) {
    let n = r.len() as f64;
    let mean = r.iter().map(|v| v.f()).sum::<f64>() / n;
    let var = r.iter().map(|v| (v.f() - mean).powi(2)).sum::<f64>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

fn forward<T: Real>(x: &[T], w: &[T], b: &[T], c: usize, eps: f64) -> Vec<T> {
    let mut y = vec![T::of(0.0); x.len()];
    y.par_chunks_mut(c * ROWS)
        .zip(x.par_chunks(c * ROWS))
        .for_each(|(yo, xi)| {
            for (yr, xr) in yo.chunks_mut(c).zip(xi.chunks(c)) {
                let (mean, inv) = moments(xr, eps);
                for k in 0..c {
                    yr[k] = T::of((xr[k].f() - mean) * inv * w[k].f() + b[k].f());
                }
            }
        });
    y
}

fn backward<T: Real>(x: &[T], w: &[T], g: &[T], c: usize, eps: f64) -> (Vec<T>, Vec<T>, Vec<T>) {
    let mut dx = vec![T::of(0.0); x.len()];
    let partial: Vec<(Vec<f64>, Vec<f64>)> = dx
        .par_chunks_mut(c * ROWS)
        .zip(x.par_chunks(c * ROWS).zip(g.par_chunks(c * ROWS)))
        .map(|(dxo, (xi, gi))| {
            let (mut dw, mut db) = (vec![0.0f64; c], vec![0.0f64; c]);
            let mut xh = vec![0.0f64; c];
            for ((dr, xr), gr) in dxo.chunks_mut(c).zip(xi.chunks(c)).zip(gi.chunks(c)) {
                let (mean, inv) = moments(xr, eps);
                let (mut m_g, mut m_gx) = (0.0, 0.0);
                for k in 0..c {
                    xh[k] = (xr[k].f() - mean) * inv;
                    let gk = gr[k].f();
                    dw[k] += gk * xh[k];
                    db[k] += gk;
                    let gw = gk * w[k].f();
                    m_g += gw;
                    m_gx += gw * xh[k];
                }
                let (m_g, m_gx) = (m_g / c as f64, m_gx / c as f64);
                for k in 0..c {
                    dr[k] = T::of((gr[k].f() * w[k].f() - m_g - xh[k] * m_gx) * inv);
                }
            }
            (dw, db)
        })
        .collect();
    let (mut dw, mut db) = (vec![0.0f64; c], vec![0.0f64; c]);
    for (pw, pb) in &partial {
        for k in 0..c {
            dw[k] += pw[k];
            db[k] += pb[k];
        }
    }
    (
        dx,
        dw.into_iter().map(T::of).collect(),
        db.into_iter().map(T::of).collect(),
    )
}

fn slice<'a, T: candle_core::WithDType>(
    s: &'a CpuStorage,
    l: &Layout,
) -> candle_core::Result<&'a [T]> {
    let all = s.as_slice::<T>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&all[a..b]),
        None => candle_core::bail!("layer norm needs contiguous tensors"),
    }
}

struct LayerNormOp {
    eps: f64,
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (_, c) = l1.shape().dims2()?;
        if l2.shape().elem_count() != c || l3.shape().elem_count() != c {
            candle_core::bail!("layer norm: weight and bias must have {c} values");
        }
        let out = match s1 {
            CpuStorage::F32(_) => CpuStorage::F32(forward::<f32>(
                slice(s1, l1)?,
                slice(s2, l2)?,
                slice(s3, l3)?,
                c,
                self.eps,
            )),
            CpuStorage::F64(_) => CpuStorage::F64(forward::<f64>(
                slice(s1, l1)?,
                slice(s2, l2)?,
                slice(s3, l3)?,
                c,
                self.eps,
            )),
            _ => candle_core::bail!("layer norm supports f32 and f64"),
        };
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (x, w, grad) = (x.contiguous()?, w.contiguous()?, grad.contiguous()?);
        let (_, c) = x.dims2()?;
        let (xs, xl) = x.storage_and_layout();
        let (ws, wl) = w.storage_and_layout();
        let (gs, gl) = grad.storage_and_layout();
        let (Storage::Cpu(xs), Storage::Cpu(ws), Storage::Cpu(gs)) = (&*xs, &*ws, &*gs) else {
            candle_core::bail!("layer norm backward runs on the CPU only");
        };
        let dev = x.device();
        let (dx, dw, db) = match xs {
            CpuStorage::F32(_) => {
                let (a, b, c2) =
                    backward::<f32>(slice(xs, xl)?, slice(ws, wl)?, slice(gs, gl)?, c, self.eps);
                (
                    Tensor::from_vec(a, x.shape(), dev)?,
                    Tensor::from_vec(b, w.shape(), dev)?,
                    Tensor::from_vec(c2, w.shape(), dev)?,
                )
            }
            CpuStorage::F64(_) => {
                let (a, b, c2) =
                    backward::<f64>(slice(xs, xl)?, slice(ws, wl)?, slice(gs, gl)?, c, self.eps);
                (
                    Tensor::from_vec(a, x.shape(), dev)?,
                    Tensor::from_vec(b, w.shape(), dev)?,
                    Tensor::from_vec(c2, w.shape(), dev)?,
                )
            }
            _ => candle_core::bail!("layer norm supports f32 and f64"),
        };
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// LayerNorm of every row of `x [N, C]` with weight and bias `[C]`, differentiable in all three.
pub fn layer_norm_fused(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    eps: f64,
) -> candle_core::Result<Tensor> {
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, LayerNormOp { eps })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{D, Device, Var};
    use rand::{Rng, SeedableRng};

    fn composed(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Tensor {
        let mean = x.mean_keepdim(D::Minus1).unwrap();
        let centred = x.broadcast_sub(&mean).unwrap();
        let var = centred.sqr().unwrap().mean_keepdim(D::Minus1).unwrap();
        centred
            .broadcast_div(&(var + eps).unwrap().sqrt().unwrap())
            .unwrap()
            .broadcast_mul(w)
            .unwrap()
            .broadcast_add(b)
            .unwrap()
    }

    #[test]
    fn fused_layer_norm_equals_the_composition_of_primitives_with_gradients() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let dev = Device::Cpu;
        // 700 rows: several parallel tasks of ROWS rows and a partial one.
        let (n, c) = (700, 12);
        let mk = |k: usize, rng: &mut rand_chacha::ChaCha8Rng| -> Vec<f64> {
            (0..k).map(|_| rng.random_range(-2.0..2.0)).collect()
        };
        let x = Var::from_vec(mk(n * c, &mut rng), (n, c), &dev).unwrap();
        let w = Var::from_vec(mk(c, &mut rng), c, &dev).unwrap();
        let b = Var::from_vec(mk(c, &mut rng), c, &dev).unwrap();
        let r = Tensor::from_vec(mk(n * c, &mut rng), (n, c), &dev).unwrap();
        let f = layer_norm_fused(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-6).unwrap();
        let p = composed(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-6);
        let max = |t: Tensor| {
            t.abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        assert!(max((&f - &p).unwrap()) < 1e-12);
        let gf = (f * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let gp = (p * &r).unwrap().sum_all().unwrap().backward().unwrap();
        for v in [&x, &w, &b] {
            let (a, e) = (
                gf.get(v.as_tensor()).unwrap(),
                gp.get(v.as_tensor()).unwrap(),
            );
            assert!(max((a - e).unwrap()) < 1e-9 * (1.0 + max(e.clone())));
        }
        // f32 agrees with f64 to float precision.
        let x32 = x.as_tensor().to_dtype(candle_core::DType::F32).unwrap();
        let w32 = w.as_tensor().to_dtype(candle_core::DType::F32).unwrap();
        let b32 = b.as_tensor().to_dtype(candle_core::DType::F32).unwrap();
        let f32y = layer_norm_fused(&x32, &w32, &b32, 1e-6).unwrap();
        let f64y = layer_norm_fused(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-6).unwrap();
        let d = (f32y.to_dtype(candle_core::DType::F64).unwrap() - f64y).unwrap();
        assert!(max(d) < 1e-5);
    }
}
