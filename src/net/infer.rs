//! The graph-free inference path for global descriptors and local features: weights snapshotted once, eval-mode
//! BatchNorm applied as a fused per-channel affine (+ ReLU) pass after its conv (folded into the conv for the
//! block downsample branch), features as plain row-major `Vec<f32>`,
//! the fused sparse conv for every convolution, and rayon-parallel fused element-wise passes (bias + ReLU,
//! LayerNorm + GELU, LayerNorm + residual + GELU). It computes exactly the eval forward of
//! [`MinkUNeXt::forward`] up to float rounding; a test holds the two together.
//!
//! Inference only: no autodiff, no training-mode BatchNorm.

use super::NetError;
use super::layers::{BatchNorm, Block, LN_EPS, LayerNorm};
use super::minkunext::{LAYERS, MinkUNeXt, SparseInput};
use crate::sparse::{KernelMap, sparse_conv_forward};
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

/// An eval-mode BatchNorm as a per-channel affine map.
#[derive(Debug, Clone)]
struct Affine {
    scale: Vec<f32>,
    shift: Vec<f32>,
}

fn with_bn(w: &Var, bn: &BatchNorm) -> Result<(Conv, Affine), NetError> {
    let (scale, shift) = bn.eval_affine()?;
    Ok((
        conv_of(w, None)?,
        Affine {
            scale: tensor_values(&scale)?,
            shift: tensor_values(&shift)?,
        },
    ))
}

/// Runs the conv, then (optionally) its BN and ReLU, stopping at the named tap: returns the features and
/// whether the tap named one of these three layers.
fn conv_bn_relu(
    layer: &(Conv, Affine),
    x: &[f32],
    map: &KernelMap,
    names: [&str; 3],
    stop: Option<&str>,
) -> Result<(Vec<f32>, bool), NetError> {
    let (conv, aff) = layer;
    let mut y = conv.apply(x, map)?;
    if stop == Some(names[0]) {
        return Ok((y, true));
    }
    let c = conv.cout;
    let relu_too = stop != Some(names[1]);
    y.par_chunks_mut(c * ROWS).for_each(|rows| {
        for r in rows.chunks_mut(c) {
            for ((v, s), t) in r.iter_mut().zip(&aff.scale).zip(&aff.shift) {
                *v = *v * s + t;
                if relu_too {
                    *v = v.max(0.0);
                }
            }
        }
    });
    Ok((y, !relu_too || stop == Some(names[2])))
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

use super::gelu::gelu;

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

enum FastOutput {
    Descriptors(Vec<Vec<f32>>),
    Layer {
        level: usize,
        features: Vec<f32>,
        dim: usize,
    },
}

/// A weights snapshot of a [`MinkUNeXt`] prepared for fast inference (BN folded, plain vectors).
#[derive(Debug, Clone)]
pub struct FastNet {
    stem: (Conv, Affine),
    down: Vec<(Conv, Affine)>,
    enc: Vec<FastBlock>,
    up: Vec<(Conv, Affine)>,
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
    /// Snapshots the model's current weights.
    pub fn new(m: &MinkUNeXt) -> Result<Self, NetError> {
        let p = values(&m.gem_p)?;
        Ok(Self {
            stem: with_bn(&m.conv0p1s1.weight, &m.bn0)?,
            down: (0..4)
                .map(|l| with_bn(&m.down[l].weight, &m.down_bn[l]))
                .collect::<Result<_, _>>()?,
            enc: m.enc.iter().map(FastBlock::of).collect::<Result<_, _>>()?,
            up: (0..3)
                .map(|d| with_bn(&m.up[d].weight, &m.up_bn[d]))
                .collect::<Result<_, _>>()?,
            dec: m.dec.iter().map(FastBlock::of).collect::<Result<_, _>>()?,
            final_conv: conv_of(&m.final_conv.weight, m.final_conv.bias.as_ref())?,
            p: p.first().copied().unwrap_or(3.0),
            out_dim: m.config.out_dim(),
        })
    }

    /// Descriptors (one `Vec` per batch item) of a batch.
    pub fn descriptors(&self, input: &SparseInput) -> Result<Vec<Vec<f32>>, NetError> {
        match self.run(input, None)? {
            FastOutput::Descriptors(d) => Ok(d),
            FastOutput::Layer { .. } => {
                Err(NetError::ConfigMismatch("internal: stopped early".into()))
            }
        }
    }

    /// The output of a named layer (see [`crate::net::minkunext::LAYERS`]; not `descriptor`) as
    /// (level, row-major features, width), computing only as far as that layer.
    pub fn layer(
        &self,
        input: &SparseInput,
        name: &str,
    ) -> Result<(usize, Vec<f32>, usize), NetError> {
        if name == "descriptor" || !LAYERS.iter().any(|(n, _)| *n == name) {
            return Err(NetError::UnknownLayer {
                name: name.to_string(),
                known: LAYERS
                    .iter()
                    .map(|(n, _)| *n)
                    .collect::<Vec<_>>()
                    .join(", "),
            });
        }
        match self.run(input, Some(name))? {
            FastOutput::Layer {
                level,
                features,
                dim,
            } => Ok((level, features, dim)),
            FastOutput::Descriptors(_) => {
                Err(NetError::ConfigMismatch("internal: tap not reached".into()))
            }
        }
    }

    fn run(&self, input: &SparseInput, stop: Option<&str>) -> Result<FastOutput, NetError> {
        macro_rules! tap {
            ($hit:expr, $level:expr, $t:expr, $dim:expr) => {
                if $hit {
                    return Ok(FastOutput::Layer {
                        level: $level,
                        features: $t,
                        dim: $dim,
                    });
                }
            };
        }
        let py = &input.pyramid;
        let ids: Vec<Arc<KernelMap>> = py
            .levels
            .iter()
            .map(|l| Arc::new(KernelMap::identity(l.len())))
            .collect();
        let ones = vec![1f32; py.levels[0].len()];
        let (mut x, hit) = conv_bn_relu(
            &self.stem,
            &ones,
            &py.stem,
            ["conv0p1s1", "bn0", "relu1"],
            stop,
        )?;
        tap!(hit, 0, x, self.stem.0.cout);
        let mut skips = Vec::new();
        for l in 0..4 {
            let names = [
                LAYERS[3 + 4 * l].0,
                LAYERS[4 + 4 * l].0,
                LAYERS[5 + 4 * l].0,
            ];
            let (y, hit) = conv_bn_relu(&self.down[l], &x, &py.down[l], names, stop)?;
            tap!(hit, l + 1, y, self.down[l].0.cout);
            x = self.enc[l].apply(&y, &ids[l + 1], &py.k3[l + 1])?;
            tap!(
                stop == Some(LAYERS[6 + 4 * l].0),
                l + 1,
                x,
                self.enc[l].conv.cout
            );
            if l < 3 {
                skips.push((x.clone(), self.enc[l].conv.cout));
            }
        }
        for d in 0..3 {
            let lvl = 3 - d;
            let names = [
                LAYERS[19 + 4 * d].0,
                LAYERS[20 + 4 * d].0,
                LAYERS[21 + 4 * d].0,
            ];
            let (y, hit) = conv_bn_relu(&self.up[d], &x, &py.up[lvl], names, stop)?;
            tap!(hit, lvl, y, self.up[d].0.cout);
            let (skip, cs) = &skips[2 - d];
            let cat = concat_rows(&y, self.up[d].0.cout, skip, *cs);
            x = self.dec[d].apply(&cat, &ids[lvl], &py.k3[lvl])?;
            tap!(
                stop == Some(LAYERS[22 + 4 * d].0),
                lvl,
                x,
                self.dec[d].conv.cout
            );
        }
        let f = self.final_conv.apply(&x, &ids[1])?;
        let c = self.out_dim;
        tap!(matches!(stop, Some("final") | Some("gem_input")), 1, f, c);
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
        Ok(FastOutput::Descriptors(out))
    }
}
