//! The graph-free inference path for global descriptors: weights snapshotted once with every eval-mode
//! BatchNorm folded into the convolution before it (W·scale, bias = shift), features as plain row-major `Vec<f32>`,
//! the fused sparse conv for every convolution, and rayon-parallel fused element-wise passes (bias + ReLU,
//! LayerNorm + GELU, LayerNorm + residual + GELU). It computes exactly the eval forward of
//! [`MinkUNeXt::forward`] up to float rounding; a test holds the two together.
//!
//! Inference only: no autodiff, no training-mode BatchNorm, no intermediate-layer taps.

use super::NetError;
use super::layers::{BatchNorm, Block, LN_EPS, LayerNorm};
use super::minkunext::{MinkUNeXt, SparseInput};
use crate::sparse::{KernelMap, sparse_conv_forward};
use candle_core::cpu::erf::erf_f32;
use candle_core::{Tensor, Var};
use rayon::prelude::*;
use std::sync::Arc;

const ROWS: usize = 64;

/// A convolution with an optional per-channel bias (a folded BatchNorm shift or `final.bias`).
#[derive(Debug, Clone)]
struct Conv {
    w: Vec<f32>,
    bias: Option<Vec<f32>>,
    cin: usize,
    cout: usize,
}

impl Conv {
    fn apply(&self, x: &[f32], map: &KernelMap) -> Result<Vec<f32>, NetError> {
        let mut y = sparse_conv_forward(map, x, &self.w, self.cin, self.cout)?;
        if let Some(b) = &self.bias {
            y.par_chunks_mut(self.cout * ROWS).for_each(|rows| {
                for r in rows.chunks_mut(self.cout) {
                    r.iter_mut().zip(b).for_each(|(v, b)| *v += b);
                }
            });
        }
        Ok(y)
    }
}

fn values(v: &Var) -> Result<Vec<f32>, NetError> {
    Ok(v.flatten_all()?.to_vec1::<f32>()?)
}

fn tensor_values(t: &Tensor) -> Result<Vec<f32>, NetError> {
    Ok(t.flatten_all()?.to_vec1::<f32>()?)
}

fn conv_of(w: &Var, bias: Option<&Var>) -> Result<Conv, NetError> {
    let dims = w.dims().to_vec();
    let (cin, cout) = match dims.as_slice() {
        [_, a, b] | [a, b] => (*a, *b),
        _ => return Err(NetError::ConfigMismatch(format!("weight shape {dims:?}"))),
    };
    Ok(Conv {
        w: values(w)?,
        bias: bias.map(values).transpose()?,
        cin,
        cout,
    })
}

fn folded(w: &Var, bn: &BatchNorm) -> Result<Conv, NetError> {
    let mut c = conv_of(w, None)?;
    let (scale, shift) = bn.eval_affine()?;
    let (scale, shift) = (tensor_values(&scale)?, tensor_values(&shift)?);
    for row in c.w.chunks_mut(c.cout) {
        row.iter_mut().zip(&scale).for_each(|(v, s)| *v *= s);
    }
    c.bias = Some(shift);
    Ok(c)
}

#[derive(Debug, Clone)]
struct Ln {
    w: Vec<f32>,
    b: Vec<f32>,
}

fn ln_of(l: &LayerNorm) -> Result<Ln, NetError> {
    Ok(Ln {
        w: values(&l.weight)?,
        b: values(&l.bias)?,
    })
}

#[inline]
fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + erf_f32(x * std::f32::consts::FRAC_1_SQRT_2))
}

#[inline]
fn ln_row(r: &mut [f32], ln: &Ln) {
    let n = r.len() as f32;
    let mean = r.iter().sum::<f32>() / n;
    let var = r.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    let inv = 1.0 / (var + LN_EPS as f32).sqrt();
    for ((v, w), b) in r.iter_mut().zip(&ln.w).zip(&ln.b) {
        *v = (*v - mean) * inv * w + b;
    }
}

/// In place: LayerNorm then GELU on every row of width `c`.
fn ln_gelu(y: &mut [f32], c: usize, ln: &Ln) {
    y.par_chunks_mut(c * ROWS).for_each(|rows| {
        for r in rows.chunks_mut(c) {
            ln_row(r, ln);
            r.iter_mut().for_each(|v| *v = gelu(*v));
        }
    });
}

fn relu(y: &mut [f32]) {
    y.par_chunks_mut(4096)
        .for_each(|c| c.iter_mut().for_each(|v| *v = v.max(0.0)));
}

#[derive(Debug, Clone)]
struct FastBlock {
    conv: Conv,
    norm: Ln,
    pwconv1: Conv,
    norm1: Ln,
    pwconv2: Conv,
    norm2: Ln,
    downsample: Option<Conv>,
}

impl FastBlock {
    fn of(b: &Block) -> Result<Self, NetError> {
        Ok(Self {
            conv: conv_of(&b.conv.weight, None)?,
            norm: ln_of(&b.norm)?,
            pwconv1: conv_of(&b.pwconv1.weight, None)?,
            norm1: ln_of(&b.norm1)?,
            pwconv2: conv_of(&b.pwconv2.weight, None)?,
            norm2: ln_of(&b.norm2)?,
            downsample: b
                .downsample
                .as_ref()
                .map(|(c, bn)| folded(&c.weight, bn))
                .transpose()?,
        })
    }

    fn apply(&self, x: &[f32], id: &KernelMap, k3: &KernelMap) -> Result<Vec<f32>, NetError> {
        let p = self.conv.cout;
        let mut y = self.conv.apply(x, id)?;
        ln_gelu(&mut y, p, &self.norm);
        let mut y = self.pwconv1.apply(&y, k3)?;
        ln_gelu(&mut y, 4 * p, &self.norm1);
        let mut y = self.pwconv2.apply(&y, k3)?;
        let residual = match &self.downsample {
            Some(d) => std::borrow::Cow::Owned(d.apply(x, id)?),
            None => std::borrow::Cow::Borrowed(x),
        };
        y.par_chunks_mut(p * ROWS)
            .zip(residual.par_chunks(p * ROWS))
            .for_each(|(rows, res)| {
                for (r, s) in rows.chunks_mut(p).zip(res.chunks(p)) {
                    ln_row(r, &self.norm2);
                    r.iter_mut().zip(s).for_each(|(v, s)| *v = gelu(*v + s));
                }
            });
        Ok(y)
    }
}

/// A weights snapshot of a [`MinkUNeXt`] prepared for fast inference (BN folded, plain vectors).
#[derive(Debug, Clone)]
pub struct FastNet {
    stem: Conv,
    down: Vec<Conv>,
    enc: Vec<FastBlock>,
    up: Vec<Conv>,
    dec: Vec<FastBlock>,
    final_conv: Conv,
    p: f32,
    out_dim: usize,
}

fn concat_rows(a: &[f32], ca: usize, b: &[f32], cb: usize) -> Vec<f32> {
    let mut out = vec![0f32; a.len() / ca * (ca + cb)];
    out.par_chunks_mut((ca + cb) * ROWS)
        .zip(a.par_chunks(ca * ROWS).zip(b.par_chunks(cb * ROWS)))
        .for_each(|(o, (a, b))| {
            for (o, (a, b)) in o.chunks_mut(ca + cb).zip(a.chunks(ca).zip(b.chunks(cb))) {
                o[..ca].copy_from_slice(a);
                o[ca..].copy_from_slice(b);
            }
        });
    out
}

impl FastNet {
    /// Snapshots the model's current weights (eval-mode BatchNorm folded into the preceding convolutions).
    pub fn new(m: &MinkUNeXt) -> Result<Self, NetError> {
        let p = values(&m.gem_p)?;
        Ok(Self {
            stem: folded(&m.conv0p1s1.weight, &m.bn0)?,
            down: (0..4)
                .map(|l| folded(&m.down[l].weight, &m.down_bn[l]))
                .collect::<Result<_, _>>()?,
            enc: m.enc.iter().map(FastBlock::of).collect::<Result<_, _>>()?,
            up: (0..3)
                .map(|d| folded(&m.up[d].weight, &m.up_bn[d]))
                .collect::<Result<_, _>>()?,
            dec: m.dec.iter().map(FastBlock::of).collect::<Result<_, _>>()?,
            final_conv: conv_of(&m.final_conv.weight, m.final_conv.bias.as_ref())?,
            p: p.first().copied().unwrap_or(3.0),
            out_dim: m.config.out_dim(),
        })
    }

    /// Descriptors (one `Vec` per batch item) of a batch.
    pub fn descriptors(&self, input: &SparseInput) -> Result<Vec<Vec<f32>>, NetError> {
        let py = &input.pyramid;
        let ids: Vec<Arc<KernelMap>> = py
            .levels
            .iter()
            .map(|l| Arc::new(KernelMap::identity(l.len())))
            .collect();
        let ones = vec![1f32; py.levels[0].len()];
        let mut x = self.stem.apply(&ones, &py.stem)?;
        relu(&mut x);
        let mut skips = Vec::new();
        for l in 0..4 {
            let mut y = self.down[l].apply(&x, &py.down[l])?;
            relu(&mut y);
            x = self.enc[l].apply(&y, &ids[l + 1], &py.k3[l + 1])?;
            if l < 3 {
                skips.push((x.clone(), self.enc[l].conv.cout));
            }
        }
        for d in 0..3 {
            let lvl = 3 - d;
            let mut y = self.up[d].apply(&x, &py.up[lvl])?;
            relu(&mut y);
            let (skip, cs) = &skips[2 - d];
            let cat = concat_rows(&y, self.up[d].cout, skip, *cs);
            x = self.dec[d].apply(&cat, &ids[lvl], &py.k3[lvl])?;
        }
        let f = self.final_conv.apply(&x, &ids[1])?;
        let c = self.out_dim;
        let segments = py.levels[1].batch_counts(input.batch_size);
        let mut out = Vec::with_capacity(segments.len());
        let mut start = 0;
        for n in segments {
            if n == 0 {
                return Err(NetError::EmptyCloud);
            }
            let rows = &f[start * c..(start + n) * c];
            let sums = rows
                .par_chunks(c * ROWS)
                .map(|chunk| {
                    let mut s = vec![0f64; c];
                    for r in chunk.chunks(c) {
                        for (acc, v) in s.iter_mut().zip(r) {
                            *acc += (self.p * v.max(1e-6).ln()).exp() as f64;
                        }
                    }
                    s
                })
                .reduce(
                    || vec![0f64; c],
                    |mut a, b| {
                        a.iter_mut().zip(b).for_each(|(a, b)| *a += b);
                        a
                    },
                );
            out.push(
                sums.iter()
                    .map(|s| (s / n as f64).powf(1.0 / self.p as f64) as f32)
                    .collect(),
            );
            start += n;
        }
        Ok(out)
    }
}
