//! GELU with the exact-erf definition (`nn.GELU()`, as the reference network uses), computed with a rational
//! erf approximation (Abramowitz & Stegun 7.1.26, absolute error < 1.5·10⁻⁷) in one pass, forward and backward.
//!
//! candle's `gelu_erf` calls libm's `erff` per element and builds its derivative from several element-wise
//! tensor ops; in a training step of the tiny network those took about a tenth of the time (perf, 2 cores).
//! The inference path ([`crate::net::infer`]) uses the same [`gelu`] so that both agree.

use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor};
use rayon::prelude::*;

const P: f64 = 0.327_591_1;
const A: [f64; 5] = [
    0.254_829_592,
    -0.284_496_736,
    1.421_413_741,
    -1.453_152_027,
    1.061_405_429,
];

/// erf(x) within 1.5·10⁻⁷ (A&S 7.1.26).
#[inline]
pub fn erf(x: f64) -> f64 {
    let a = x.abs();
    let t = 1.0 / (1.0 + P * a);
    let poly = t * (A[0] + t * (A[1] + t * (A[2] + t * (A[3] + t * A[4]))));
    let y = 1.0 - poly * (-a * a).exp();
    if x < 0.0 { -y } else { y }
}

/// erf(x) of an f32 (the same approximation, evaluated in f64: in f32, `1 − poly · e^(−x²)` cancels near 0).
#[inline]
pub fn erf_f32(x: f32) -> f32 {
    erf(x as f64) as f32
}

/// GELU(x) = x · Φ(x) = ½ x (1 + erf(x / √2)).
#[inline]
pub fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + erf_f32(x * std::f32::consts::FRAC_1_SQRT_2))
}

/// dGELU/dx = Φ(x) + x φ(x).
#[inline]
fn gelu_grad64(x: f64) -> f64 {
    let cdf = 0.5 * (1.0 + erf(x * std::f64::consts::FRAC_1_SQRT_2));
    let pdf = (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
    cdf + x * pdf
}

#[inline]
fn gelu64(x: f64) -> f64 {
    0.5 * x * (1.0 + erf(x * std::f64::consts::FRAC_1_SQRT_2))
}

/// Rows per parallel task.
const CHUNK: usize = 16 * 1024;

fn map_storage(
    s: &CpuStorage,
    l: &Layout,
    f32_op: fn(f32) -> f32,
    f64_op: fn(f64) -> f64,
) -> candle_core::Result<(CpuStorage, Shape)> {
    let Some((a, b)) = l.contiguous_offsets() else {
        candle_core::bail!("gelu needs a contiguous tensor");
    };
    let out = match s {
        CpuStorage::F32(v) => {
            let mut o = v[a..b].to_vec();
            o.par_chunks_mut(CHUNK)
                .for_each(|c| c.iter_mut().for_each(|x| *x = f32_op(*x)));
            CpuStorage::F32(o)
        }
        CpuStorage::F64(v) => {
            let mut o = v[a..b].to_vec();
            o.par_chunks_mut(CHUNK)
                .for_each(|c| c.iter_mut().for_each(|x| *x = f64_op(*x)));
            CpuStorage::F64(o)
        }
        _ => candle_core::bail!("gelu supports f32 and f64"),
    };
    Ok((out, l.shape().clone()))
}

struct Gelu;
struct GeluGrad;

impl CustomOp1 for GeluGrad {
    fn name(&self) -> &'static str {
        "gelu-erf-grad"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        map_storage(s, l, |x| gelu_grad64(x as f64) as f32, gelu_grad64)
    }
}

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "gelu-erf"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        map_storage(s, l, gelu, gelu64)
    }
    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let d = arg.detach().contiguous()?.apply_op1_no_bwd(&GeluGrad)?;
        Ok(Some(grad.mul(&d)?))
    }
}

/// When set, [`gelu_tensor`] is candle's own `gelu_erf` (the reference the `train_step` bench compares with).
static REFERENCE: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Makes [`gelu_tensor`] use candle's `gelu_erf` (libm `erff` and a derivative built from tensor ops) instead
/// of the fused op, and LayerNorm and GeM pooling candle's compositions of primitives instead of
/// [`crate::net::layernorm`] and [`crate::net::gem`], for every network of this process. For benchmarks that compare them.
pub fn use_reference_gelu(on: bool) {
    REFERENCE.store(on, std::sync::atomic::Ordering::Relaxed);
}

/// Whether [`use_reference_gelu`] asked for candle's own compositions (GELU and LayerNorm).
pub fn reference_ops() -> bool {
    REFERENCE.load(std::sync::atomic::Ordering::Relaxed)
}

/// GELU (exact-erf definition) of every element, differentiable.
pub fn gelu_tensor(x: &Tensor) -> candle_core::Result<Tensor> {
    if REFERENCE.load(std::sync::atomic::Ordering::Relaxed) {
        return x.gelu_erf();
    }
    x.contiguous()?.apply_op1(Gelu)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn erf_matches_libm_and_gelu_matches_candle_and_its_derivative() {
        for i in -4000..=4000 {
            let x = i as f64 * 1e-3;
            let want = candle_core::cpu::erf::erf_f64(x);
            assert!((erf(x) - want).abs() < 2e-7, "erf({x})");
            assert!(
                (erf_f32(x as f32) as f64 - want).abs() < 2.5e-7,
                "erf_f32({x})"
            );
        }
        let xs: Vec<f64> = (-300..=300).map(|i| i as f64 * 0.02).collect();
        let v = Var::from_vec(xs.clone(), xs.len(), &Device::Cpu).unwrap();
        let ours = gelu_tensor(v.as_tensor()).unwrap();
        let theirs = v.as_tensor().gelu_erf().unwrap();
        let diff = (&ours - &theirs).unwrap().abs().unwrap().max_all().unwrap();
        // |x| ≤ 6: the erf error of 1.5e-7 times x / 2.
        assert!(diff.to_scalar::<f64>().unwrap() < 5e-7);
        // The gradient against central differences of the exact function.
        let g = ours.sum_all().unwrap().backward().unwrap();
        let g: Vec<f64> = g.get(v.as_tensor()).unwrap().to_vec1().unwrap();
        let exact = |x: f64| 0.5 * x * (1.0 + candle_core::cpu::erf::erf_f64(x / 2f64.sqrt()));
        for (x, g) in xs.iter().zip(&g) {
            let fd = (exact(x + 1e-5) - exact(x - 1e-5)) / 2e-5;
            assert!((g - fd).abs() < 1e-5, "x {x}: {g} vs {fd}");
        }
        // f32 forward.
        let t = Tensor::from_vec(vec![-1.0f32, 0.0, 0.5, 2.0], 4, &Device::Cpu).unwrap();
        let y: Vec<f32> = gelu_tensor(&t).unwrap().to_vec1().unwrap();
        assert!((y[0] + 0.158_655_25).abs() < 1e-6 && y[1] == 0.0 && (y[3] - 1.954_5).abs() < 1e-3);
    }
}
