//! Network benchmark: FLOPs per pass counted from occupied kernel-map pairs, timed forwards, per-layer sparse
//! conv rates, and a dense f32 GEMM of the same FLOP count as the heaviest conv layer, timed in the same run
//! (the practical ceiling of the machine). Used by `mcl-dlf describe --bench`.
//!
//! Timing only; never used in pass/fail tests.

use super::NetError;
use super::minkunext::{MinkUNeXt, Mode, SparseInput};
use crate::sparse::{KernelMap, sparse_conv_forward};
use std::sync::Arc;
use std::time::Instant;

/// One convolution layer's measured rate.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LayerRate {
    /// Layer name (state_dict prefix).
    pub name: String,
    /// Input rows.
    pub n_in: usize,
    /// Output rows.
    pub n_out: usize,
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Occupied (input, output) pairs.
    pub pairs: usize,
    /// GFLOP of one application (2 · pairs · cin · cout).
    pub gflop: f64,
    /// Best time, ms.
    pub ms: f64,
    /// Achieved GFLOP/s.
    pub gflops: f64,
}

/// The benchmark of one network on one input.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BenchReport {
    /// Config name.
    pub config: String,
    /// (tensor stride, voxels) per level.
    pub voxels: Vec<(i32, usize)>,
    /// GFLOP of one forward pass (all convolutions, 1×1 included).
    pub gflop_per_pass: f64,
    /// Best forward time of the graph-free inference path (kernel maps prebuilt), ms.
    pub forward_ms: f64,
    /// Best forward time of the candle eval-mode path (the training graph code, detached), ms.
    pub candle_forward_ms: f64,
    /// Time to build the kernel-map pyramid, ms.
    pub kernel_maps_ms: f64,
    /// Whole-pass GFLOP/s.
    pub forward_gflops: f64,
    /// Per-layer sparse conv rates.
    pub layers: Vec<LayerRate>,
    /// Sum of the sparse-conv layers' time, ms.
    pub conv_ms: f64,
    /// Sparse-conv layers' aggregate GFLOP/s.
    pub conv_gflops: f64,
    /// Dense GEMM (m, k, n) timed as the ceiling.
    pub dense_shape: (usize, usize, usize),
    /// Dense GEMM GFLOP/s.
    pub dense_gflops: f64,
    /// conv_gflops / dense_gflops.
    pub conv_ratio_to_dense: f64,
    /// Repetitions per timing (the best is reported).
    pub reps: usize,
}

impl BenchReport {
    /// A human table.
    pub fn table(&self) -> String {
        let mut s = format!(
            "bench ({}, best of {}): {:.2} GFLOP/pass, forward {:.1} ms = {:.1} GFLOP/s (candle eval path {:.1} ms); kernel maps {:.1} ms\n",
            self.config,
            self.reps,
            self.gflop_per_pass,
            self.forward_ms,
            self.forward_gflops,
            self.candle_forward_ms,
            self.kernel_maps_ms
        );
        s += &format!(
            "sparse conv layers: {:.1} ms, {:.1} GFLOP/s = {:.0} % of dense GEMM {:?} at {:.1} GFLOP/s\n",
            self.conv_ms,
            self.conv_gflops,
            100.0 * self.conv_ratio_to_dense,
            self.dense_shape,
            self.dense_gflops
        );
        s += "layer                  n_in    n_out  cin  cout    pairs   GFLOP     ms  GFLOP/s\n";
        for l in &self.layers {
            s += &format!(
                "{:<20} {:>6} {:>8} {:>4} {:>5} {:>8} {:>7.3} {:>6.2} {:>8.1}\n",
                l.name, l.n_in, l.n_out, l.cin, l.cout, l.pairs, l.gflop, l.ms, l.gflops
            );
        }
        s
    }
}

/// Best of the repetitions: on a shared machine the minimum is the least load-disturbed estimate.
fn best_of(v: Vec<f64>) -> f64 {
    v.into_iter().fold(f64::INFINITY, f64::min)
}

fn weights_of(v: &candle_core::Var) -> Result<(Vec<f32>, usize, usize), NetError> {
    let dims = v.dims().to_vec();
    let (cin, cout) = match dims.as_slice() {
        [_, a, b] | [a, b] => (*a, *b),
        _ => {
            return Err(NetError::ConfigMismatch(format!(
                "unexpected weight shape {dims:?}"
            )));
        }
    };
    Ok((v.flatten_all()?.to_vec1::<f32>()?, cin, cout))
}

/// Every convolution of a forward as (name, kernel map, weights var).
fn conv_layers<'a>(
    m: &'a MinkUNeXt,
    input: &SparseInput,
) -> Vec<(String, Arc<KernelMap>, &'a candle_core::Var)> {
    let py = &input.pyramid;
    let id = |l: usize| Arc::new(KernelMap::identity(py.levels[l].len()));
    let mut v = vec![(
        "conv0p1s1".to_string(),
        py.stem.clone(),
        &m.conv0p1s1.weight,
    )];
    let block = |v: &mut Vec<_>, name: String, b: &'a super::layers::Block, l: usize| {
        v.push((format!("{name}.conv"), id(l), &b.conv.weight));
        v.push((
            format!("{name}.pwconv1"),
            py.k3[l].clone(),
            &b.pwconv1.weight,
        ));
        v.push((
            format!("{name}.pwconv2"),
            py.k3[l].clone(),
            &b.pwconv2.weight,
        ));
        if let Some((c, _)) = &b.downsample {
            v.push((format!("{name}.downsample.0"), id(l), &c.weight));
        }
    };
    for l in 0..4 {
        v.push((
            format!("conv{}p{}s2", l + 1, 1 << l),
            py.down[l].clone(),
            &m.down[l].weight,
        ));
        block(&mut v, format!("block{}.0", l + 1), &m.enc[l], l + 1);
    }
    for d in 0..3 {
        v.push((
            format!("convtr{}p{}s2", d + 4, 16 >> d),
            py.up[3 - d].clone(),
            &m.up[d].weight,
        ));
        block(&mut v, format!("block{}.0", d + 5), &m.dec[d], 3 - d);
    }
    v.push(("final".to_string(), id(1), &m.final_conv.weight));
    v
}

/// Runs the benchmark with `reps` repetitions per timing.
pub fn run(model: &MinkUNeXt, input: &SparseInput, reps: usize) -> Result<BenchReport, NetError> {
    let reps = reps.max(1);
    // Kernel maps.
    let coords = input.pyramid.levels[0].coords.clone();
    let mut t = Vec::new();
    for _ in 0..reps {
        let t0 = Instant::now();
        let p = crate::sparse::Pyramid::build(coords.clone(), 4)?;
        t.push(t0.elapsed().as_secs_f64() * 1e3);
        drop(p);
    }
    let kernel_maps_ms = best_of(t);
    // Whole forward.
    model.forward(input, Mode::Eval)?;
    let mut t = Vec::new();
    for _ in 0..reps {
        let t0 = Instant::now();
        model.forward(input, Mode::Eval)?;
        t.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    let candle_forward_ms = best_of(t);
    let fast = super::infer::FastNet::new(model)?;
    fast.descriptors(input)?;
    let mut t = Vec::new();
    for _ in 0..reps {
        let t0 = Instant::now();
        std::hint::black_box(fast.descriptors(input)?);
        t.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    let forward_ms = best_of(t);
    // Dense GEMM ceiling, timed before and after the layers (best of both) so load spikes do not bias it.
    let dense = |m: usize, k: usize, n: usize| -> Result<f64, NetError> {
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 31) % 97) as f32 * 1e-2).collect();
        let b: Vec<f32> = (0..k * n).map(|i| ((i * 17) % 89) as f32 * 1e-2).collect();
        let dense_map = KernelMap::identity(m);
        sparse_conv_forward(&dense_map, &a, &b, k, n)?;
        let mut t = Vec::new();
        for _ in 0..reps {
            let t0 = Instant::now();
            let y = sparse_conv_forward(&dense_map, &a, &b, k, n)?;
            t.push(t0.elapsed().as_secs_f64());
            std::hint::black_box(y);
        }
        Ok(2.0 * (m * k * n) as f64 * 1e-9 / best_of(t))
    };
    let heavy = conv_layers(model, input)
        .into_iter()
        .map(|(_, map, var)| (map.total_pairs(), var.dims().to_vec()))
        .max_by_key(|(p, d)| p * d[d.len() - 2] * d[d.len() - 1])
        .map(|(p, d)| (p, d[d.len() - 2], d[d.len() - 1]))
        .unwrap_or((1, 1, 1));
    let dense_before = dense(heavy.0, heavy.1, heavy.2)?;
    // Per layer.
    let mut layers = Vec::new();
    for (name, map, var) in conv_layers(model, input) {
        let (w, cin, cout) = weights_of(var)?;
        let x: Vec<f32> = (0..map.n_in * cin)
            .map(|i| ((i * 7919) % 1000) as f32 * 1e-3)
            .collect();
        let pairs = map.total_pairs();
        let gflop = 2.0 * (pairs * cin * cout) as f64 * 1e-9;
        sparse_conv_forward(&map, &x, &w, cin, cout)?;
        let mut t = Vec::new();
        for _ in 0..reps {
            let t0 = Instant::now();
            let y = sparse_conv_forward(&map, &x, &w, cin, cout)?;
            t.push(t0.elapsed().as_secs_f64() * 1e3);
            std::hint::black_box(y);
        }
        let ms = best_of(t);
        layers.push(LayerRate {
            name,
            n_in: map.n_in,
            n_out: map.n_out,
            cin,
            cout,
            pairs,
            gflop,
            ms,
            gflops: gflop / (ms * 1e-3),
        });
    }
    let gflop_per_pass: f64 = layers.iter().map(|l| l.gflop).sum();
    let conv_ms: f64 = layers.iter().map(|l| l.ms).sum();
    let conv_gflops = gflop_per_pass / (conv_ms * 1e-3);
    let (m, k, n) = heavy;
    let dense_gflops = dense_before.max(dense(m, k, n)?);
    Ok(BenchReport {
        config: model.config.name().to_string(),
        voxels: input.pyramid.voxels(),
        gflop_per_pass,
        forward_ms,
        candle_forward_ms,
        kernel_maps_ms,
        forward_gflops: gflop_per_pass / (forward_ms * 1e-3),
        layers,
        conv_ms,
        conv_gflops,
        dense_shape: (m, k, n),
        dense_gflops,
        conv_ratio_to_dense: conv_gflops / dense_gflops,
        reps,
    })
}

/// GFLOP of one forward pass of `model` on `input`: every convolution, 2 · pairs · cin · cout (the backward pass
/// costs about twice as much: ∂X and ∂W are one such product each).
pub fn gflop_per_pass(model: &MinkUNeXt, input: &SparseInput) -> f64 {
    conv_layers(model, input)
        .into_iter()
        .map(|(_, map, var)| {
            let d = var.dims();
            let (cin, cout) = (d[d.len() - 2], d[d.len() - 1]);
            2.0 * (map.total_pairs() * cin * cout) as f64 * 1e-9
        })
        .sum()
}

/// The dense GEMM rate of this machine, GFLOP/s: an `m × k` by `k × n` f32 product through the same GEMM the
/// sparse convolution calls, best of `reps`.
pub fn dense_gemm_gflops(m: usize, k: usize, n: usize, reps: usize) -> Result<f64, NetError> {
    let a: Vec<f32> = (0..m * k).map(|i| ((i * 31) % 97) as f32 * 1e-2).collect();
    let b: Vec<f32> = (0..k * n).map(|i| ((i * 17) % 89) as f32 * 1e-2).collect();
    let map = KernelMap::identity(m);
    sparse_conv_forward(&map, &a, &b, k, n)?;
    let mut t = Vec::new();
    for _ in 0..reps.max(1) {
        let t0 = Instant::now();
        std::hint::black_box(sparse_conv_forward(&map, &a, &b, k, n)?);
        t.push(t0.elapsed().as_secs_f64());
    }
    Ok(2.0 * (m * k * n) as f64 * 1e-9 / best_of(t))
}
