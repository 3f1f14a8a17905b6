//! The MinkUNeXt building blocks, each usable on its own (the NumPy parity test composes a slice from them):
//! sparse convolution with packed `[K, Cin, Cout]` weights, 1×1 convolution (optional bias), BatchNorm
//! (running statistics in eval, batch statistics + running-stat update in training), channel LayerNorm
//! (eps 1e-6, biased variance, built from differentiable primitives — never `candle_nn::LayerNorm`), the
//! MinkNeXt block and GeM pooling with a learned p, per batch item.
//!
//! Parameters are candle [`Var`]s; in [`Mode::Eval`] they are used detached so no autodiff graph is built.
//! Layers never build kernel maps: callers pass them in.

use crate::sparse::{KernelMap, sparse_conv};
use candle_core::{D, DType, Result, Tensor, Var};
use std::sync::Arc;
use std::sync::atomic::{AtomicI64, Ordering};

/// Whether a forward trains (batch statistics, graph) or infers (running statistics, no graph).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Training: BatchNorm uses and updates batch statistics; parameters are tracked by autodiff.
    Train,
    /// Inference: BatchNorm uses running statistics; parameters are detached (no graph).
    Eval,
}

/// The tensor of a parameter as the mode wants it (tracked in training, detached in inference).
pub fn param(v: &Var, mode: Mode) -> Tensor {
    match mode {
        Mode::Train => v.as_tensor().clone(),
        Mode::Eval => v.as_tensor().detach(),
    }
}

/// A sparse convolution (stride 1, strided or transposed, decided by the kernel map it is applied with).
#[derive(Debug, Clone)]
pub struct SparseConv {
    /// Packed weights `[K, Cin, Cout]`.
    pub weight: Var,
}

impl SparseConv {
    /// Applies the convolution with `map` to features `[n_in, Cin]`.
    pub fn forward(&self, x: &Tensor, map: &Arc<KernelMap>, mode: Mode) -> Result<Tensor> {
        sparse_conv(x, &param(&self.weight, mode), map)
    }
}

/// A 1×1 convolution: `x · W (+ b)`, W `[Cin, Cout]`, b `[1, Cout]`.
#[derive(Debug, Clone)]
pub struct Linear {
    /// Weights `[Cin, Cout]`.
    pub weight: Var,
    /// Optional bias `[1, Cout]`.
    pub bias: Option<Var>,
}

impl Linear {
    /// Applies the 1×1 convolution.
    pub fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let y = x.matmul(&param(&self.weight, mode))?;
        match &self.bias {
            Some(b) => y.broadcast_add(&param(b, mode)),
            None => Ok(y),
        }
    }
}

/// BatchNorm1d over the rows of `[N, C]` features (eps 1e-5, momentum 0.1), as MinkowskiBatchNorm.
#[derive(Debug)]
pub struct BatchNorm {
    /// Scale γ `[C]`.
    pub weight: Var,
    /// Shift β `[C]`.
    pub bias: Var,
    /// Running mean `[C]` (a buffer, not trained).
    pub running_mean: Var,
    /// Running (unbiased) variance `[C]` (a buffer, not trained).
    pub running_var: Var,
    /// Number of training batches seen (torch's `num_batches_tracked`).
    pub num_batches_tracked: AtomicI64,
}

/// BatchNorm epsilon.
pub const BN_EPS: f64 = 1e-5;
/// BatchNorm running-statistics momentum.
pub const BN_MOMENTUM: f64 = 0.1;
/// LayerNorm epsilon.
pub const LN_EPS: f64 = 1e-6;

impl BatchNorm {
    /// The per-channel (scale, shift) of the inference transform `y = x·scale + shift`.
    pub fn eval_affine(&self) -> Result<(Tensor, Tensor)> {
        let scale = (self.weight.as_tensor() / (self.running_var.as_tensor() + BN_EPS)?.sqrt()?)?;
        let shift = (self.bias.as_tensor() - (self.running_mean.as_tensor() * &scale)?)?;
        Ok((scale.detach(), shift.detach()))
    }

    /// Normalises `[N, C]` features.
    pub fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        match mode {
            Mode::Eval => {
                let (scale, shift) = self.eval_affine()?;
                x.broadcast_mul(&scale)?.broadcast_add(&shift)
            }
            Mode::Train => {
                let n = x.dim(0)?;
                let mean = x.mean_keepdim(0)?;
                let centred = x.broadcast_sub(&mean)?;
                let var = centred.sqr()?.mean_keepdim(0)?;
                let y = centred.broadcast_div(&(var.clone() + BN_EPS)?.sqrt()?)?;
                let y = y
                    .broadcast_mul(self.weight.as_tensor())?
                    .broadcast_add(self.bias.as_tensor())?;
                // Running statistics: torch uses the unbiased variance for the running estimate.
                let unbiased = if n > 1 {
                    n as f64 / (n as f64 - 1.0)
                } else {
                    1.0
                };
                let m = BN_MOMENTUM;
                let rm = ((self.running_mean.as_tensor() * (1.0 - m))?
                    + (mean.squeeze(0)?.detach() * m)?)?;
                let rv = ((self.running_var.as_tensor() * (1.0 - m))?
                    + (var.squeeze(0)?.detach() * (m * unbiased))?)?;
                self.running_mean.set(&rm)?;
                self.running_var.set(&rv)?;
                self.num_batches_tracked.fetch_add(1, Ordering::Relaxed);
                Ok(y)
            }
        }
    }
}

/// Channel LayerNorm of each row (eps 1e-6, biased variance), differentiable through candle primitives.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    /// Scale `[C]`.
    pub weight: Var,
    /// Shift `[C]`.
    pub bias: Var,
}

impl LayerNorm {
    /// Normalises every row of `[N, C]`.
    pub fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        layer_norm(
            x,
            &param(&self.weight, mode),
            &param(&self.bias, mode),
            LN_EPS,
        )
    }
}

/// `(x − mean) / sqrt(var + eps) · w + b` over the last axis, biased variance.
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    if x.rank() == 2 && !super::gelu::reference_ops() {
        return super::layernorm::layer_norm_fused(x, w, b, eps);
    }
    let mean = x.mean_keepdim(D::Minus1)?;
    let centred = x.broadcast_sub(&mean)?;
    let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
    centred
        .broadcast_div(&(var + eps)?.sqrt()?)?
        .broadcast_mul(w)?
        .broadcast_add(b)
}

/// The MinkNeXt block (docs/minkunext.md §1.3): 1×1 conv → LN → GELU → 3³ conv (P→4P) → LN → GELU →
/// 3³ conv (4P→P) → LN → + residual (identity or 1×1 conv + BN) → GELU.
#[derive(Debug)]
pub struct Block {
    /// `conv`: 1×1, Cin → P.
    pub conv: Linear,
    /// `norm`: LN(P).
    pub norm: LayerNorm,
    /// `pwconv1`: 3³, P → 4P.
    pub pwconv1: SparseConv,
    /// `norm1`: LN(4P).
    pub norm1: LayerNorm,
    /// `pwconv2`: 3³, 4P → P.
    pub pwconv2: SparseConv,
    /// `norm2`: LN(P).
    pub norm2: LayerNorm,
    /// `downsample`: 1×1 conv Cin → P and BN(P), present when Cin ≠ P.
    pub downsample: Option<(Linear, BatchNorm)>,
}

impl Block {
    /// Runs the block on features at one level, with that level's K = 3 map.
    pub fn forward(&self, x: &Tensor, k3: &Arc<KernelMap>, mode: Mode) -> Result<Tensor> {
        let y = self.conv.forward(x, mode)?;
        let y = self
            .norm
            .forward(&y, mode)?
            .apply(&super::gelu::gelu_tensor)?;
        let y = self.pwconv1.forward(&y, k3, mode)?;
        let y = self
            .norm1
            .forward(&y, mode)?
            .apply(&super::gelu::gelu_tensor)?;
        let y = self.pwconv2.forward(&y, k3, mode)?;
        let y = self.norm2.forward(&y, mode)?;
        let residual = match &self.downsample {
            Some((conv, bn)) => bn.forward(&conv.forward(x, mode)?, mode)?,
            None => x.clone(),
        };
        super::gelu::gelu_tensor(&(y + residual)?)
    }
}

/// GeM pooling: per batch item (rows `segments[b]` consecutive rows), `(mean(max(x, 1e-6)^p))^(1/p)`;
/// returns `[B, C]`.
pub fn gem(x: &Tensor, p: &Tensor, segments: &[usize]) -> Result<Tensor> {
    if !super::gelu::reference_ops() {
        return super::gem::gem_fused(x, p, segments);
    }
    let p = p.reshape((1, 1))?;
    let z = x.maximum(1e-6)?.log()?.broadcast_mul(&p)?.exp()?;
    let mut rows = Vec::with_capacity(segments.len());
    let mut start = 0;
    for &n in segments {
        if n == 0 {
            candle_core::bail!("GeM: a batch item has no voxels");
        }
        rows.push(z.narrow(0, start, n)?.mean_keepdim(0)?);
        start += n;
    }
    let m = Tensor::cat(&rows, 0)?;
    m.log()?.broadcast_div(&p)?.exp()
}

/// Concatenates decoder and skip features along channels (decoder first, as `ME.cat(out, skip)`).
pub fn concat(decoder: &Tensor, skip: &Tensor) -> Result<Tensor> {
    Tensor::cat(&[decoder, skip], 1)
}

/// A zero-filled f32 variable (helper for tests and initialisation).
pub fn zeros_var(shape: &[usize]) -> Result<Var> {
    Var::zeros(shape, DType::F32, &candle_core::Device::Cpu)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn rvec(n: usize, rng: &mut ChaCha8Rng) -> Vec<f64> {
        (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    /// Checks autodiff of `f` at the variables against central finite differences, in f64.
    fn check(vars: &[Var], f: &dyn Fn() -> Tensor) {
        let grads = f().backward().unwrap();
        let h = 1e-6;
        for v in vars {
            let g = grads
                .get(v)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f64>()
                .unwrap();
            let base = v.flatten_all().unwrap().to_vec1::<f64>().unwrap();
            for i in (0..base.len()).step_by((base.len() / 5).max(1)) {
                let eval = |d: f64| {
                    let mut b = base.clone();
                    b[i] += d;
                    v.set(&Tensor::from_vec(b, v.shape(), &Device::Cpu).unwrap())
                        .unwrap();
                    f().to_scalar::<f64>().unwrap()
                };
                let fd = (eval(h) - eval(-h)) / (2.0 * h);
                v.set(&Tensor::from_vec(base.clone(), v.shape(), &Device::Cpu).unwrap())
                    .unwrap();
                assert!(
                    (fd - g[i]).abs() < 1e-5 * (1.0 + fd.abs()),
                    "grad {i}: fd {fd} vs autodiff {}",
                    g[i]
                );
            }
        }
    }

    #[test]
    fn layer_norm_gradients_match_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let dev = Device::Cpu;
        let x = Var::from_vec(rvec(6 * 5, &mut rng), (6, 5), &dev).unwrap();
        let w = Var::from_vec(rvec(5, &mut rng), 5, &dev).unwrap();
        let b = Var::from_vec(rvec(5, &mut rng), 5, &dev).unwrap();
        let r = Tensor::from_vec(rvec(30, &mut rng), (6, 5), &dev).unwrap();
        let ln = LayerNorm {
            weight: w.clone(),
            bias: b.clone(),
        };
        check(&[x.clone(), w, b], &|| {
            (ln.forward(&x, Mode::Train).unwrap() * &r)
                .unwrap()
                .sum_all()
                .unwrap()
        });
        // Forward: each row has mean b and (biased) std |w| up to eps.
        let y = layer_norm(
            &Tensor::new(&[[1.0f64, 2.0, 3.0]], &dev).unwrap(),
            &Tensor::new(&[1.0f64, 1.0, 1.0], &dev).unwrap(),
            &Tensor::new(&[0.0f64, 0.0, 0.0], &dev).unwrap(),
            0.0,
        )
        .unwrap()
        .to_vec2::<f64>()
        .unwrap();
        let s = (2.0f64 / 3.0).sqrt();
        assert!((y[0][0] + 1.0 / s).abs() < 1e-12 && y[0][1].abs() < 1e-12);
    }

    #[test]
    fn gem_gradients_match_finite_differences_per_batch_item() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let dev = Device::Cpu;
        let xv: Vec<f64> = (0..7 * 3).map(|_| rng.random_range(0.1..2.0)).collect();
        let x = Var::from_vec(xv.clone(), (7, 3), &dev).unwrap();
        let p = Var::from_vec(vec![3.0f64], 1, &dev).unwrap();
        let r = Tensor::from_vec(rvec(6, &mut rng), (2, 3), &dev).unwrap();
        check(&[x.clone(), p.clone()], &|| {
            (gem(&x, &p, &[4, 3]).unwrap() * &r)
                .unwrap()
                .sum_all()
                .unwrap()
        });
        let out = gem(&x, &p, &[4, 3]).unwrap().to_vec2::<f64>().unwrap();
        let want: f64 = ((0..4).map(|i| xv[i * 3].powi(3)).sum::<f64>() / 4.0).cbrt();
        assert!((out[0][0] - want).abs() < 1e-12);
    }

    #[test]
    fn batch_norm_train_uses_batch_stats_and_updates_running_stats() {
        let dev = Device::Cpu;
        let bn = BatchNorm {
            weight: Var::from_vec(vec![1.0f64, 2.0], 2, &dev).unwrap(),
            bias: Var::from_vec(vec![0.0f64, 1.0], 2, &dev).unwrap(),
            running_mean: Var::from_vec(vec![0.0f64, 0.0], 2, &dev).unwrap(),
            running_var: Var::from_vec(vec![1.0f64, 1.0], 2, &dev).unwrap(),
            num_batches_tracked: AtomicI64::new(0),
        };
        let x = Var::from_vec(vec![1.0f64, 0.0, 3.0, 4.0, 5.0, 8.0], (3, 2), &dev).unwrap();
        let y = bn
            .forward(&x, Mode::Train)
            .unwrap()
            .to_vec2::<f64>()
            .unwrap();
        // Column 0: mean 3, biased var 8/3.
        assert!((y[0][0] - (1.0 - 3.0) / (8.0f64 / 3.0 + 1e-5).sqrt()).abs() < 1e-12);
        let rm = bn.running_mean.to_vec1::<f64>().unwrap();
        let rv = bn.running_var.to_vec1::<f64>().unwrap();
        assert!((rm[0] - 0.3).abs() < 1e-12);
        assert!((rv[0] - (0.9 + 0.1 * 4.0)).abs() < 1e-12); // unbiased var of [1,3,5] is 4
        assert_eq!(bn.num_batches_tracked.load(Ordering::Relaxed), 1);
        let r = Tensor::new(&[[0.3f64, -1.0], [0.7, 0.2], [-0.5, 0.9]], &dev).unwrap();
        check(&[x.clone(), bn.weight.clone()], &|| {
            (bn.forward(&x, Mode::Train).unwrap() * &r)
                .unwrap()
                .sum_all()
                .unwrap()
        });
    }
}
