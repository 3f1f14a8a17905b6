//! Training throughput: forward + backward + optimiser step of the `tiny` MinkUNeXt on simulated scans, at
//! batch 16 and 64, split into read, preprocess, augment, voxelize, forward, backward and step, with the
//! achieved GFLOP/s beside the dense GEMM rate measured in the same run.
//!
//! Two pipelines in one run (each in a child process of this bench, because candle fixes its thread count at
//! first use):
//! - `before`: the session-6 loop: every step reads and decodes each scan, augments the metric cloud, runs the
//!   whole preprocessing (crop, normalisation, voxel, RANSAC ground removal) and quantises; candle's default
//!   element-wise thread pool and its `gelu_erf`.
//! - `after`: the clouds are preprocessed once per run ([`CloudCache`], its cost printed separately and
//!   amortised over the epochs), each step only augments and quantises; candle's element-wise ops on the
//!   calling thread (as `mcl-dlf` runs them) and the fused GELU ([`mcl_dlf::net::gelu`]).
//!
//! `cargo bench --bench train_step [-- --steps N]`. Timings never go into pass/fail tests.

use mcl_dlf::net::MinkConfig;
use mcl_dlf::net::bench::{dense_gemm_gflops, gflop_per_pass};
use mcl_dlf::net::minkunext::{MinkUNeXt, Mode, SparseInput};
use mcl_dlf::net::preprocess::GlobalPreprocess;
use mcl_dlf::sim::{self, SimOptions, WorldPreset};
use mcl_dlf::train::augment::{AugmentParams, augment};
use mcl_dlf::train::cache::{CloudCache, Heading};
use mcl_dlf::train::loss::{SmoothApParams, truncated_smooth_ap};
use mcl_dlf::train::optim::{AdamW, AdamWParams};
use mcl_dlf::train::sampler::pair_batches;
use mcl_dlf::train::trainer::{ScanSet, batch_input};
use mcl_dlf::train::tuples::{TrainingTuples, TupleRadii};
use rand::SeedableRng;
use rayon::prelude::*;
use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

#[derive(Debug, Default, Clone, Copy, serde::Serialize, serde::Deserialize)]
struct Split {
    batch: usize,
    steps: usize,
    read: f64,
    preprocess: f64,
    augment: f64,
    voxelize: f64,
    forward: f64,
    backward: f64,
    step: f64,
    cache_per_scan: f64,
    gflop_per_step: f64,
    dense_gflops: f64,
}

impl Split {
    fn total(&self) -> f64 {
        self.read
            + self.preprocess
            + self.augment
            + self.voxelize
            + self.forward
            + self.backward
            + self.step
    }
    fn scans_per_s(&self) -> f64 {
        (self.batch * self.steps) as f64 / self.total()
    }
}

fn world() -> (PathBuf, Vec<String>) {
    let dir = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/target/bench-train-step"
    ));
    let names = ["2025-01-15", "2025-02-04"];
    if !names.iter().all(|n| dir.join(n).exists()) {
        let opts = SimOptions {
            scan_spacing: 2.0,
            max_drives: Some(2),
            replace: true,
            ..SimOptions::default()
        };
        if let Err(e) = sim::generate(WorldPreset::Tiny, 3, &opts, &dir) {
            eprintln!("error: simulating the tiny world: {e}");
            std::process::exit(1);
        }
    }
    (dir, names.iter().map(|s| s.to_string()).collect())
}

fn secs(t: Instant) -> f64 {
    t.elapsed().as_secs_f64()
}

/// One pipeline at one batch size, `steps` optimiser steps after one warm-up step.
fn run_variant(cached: bool, batch: usize, steps: usize) -> Split {
    let (dir, names) = world();
    let sessions: Vec<_> = names
        .iter()
        .map(|n| mcl_dlf::dataset::open(&dir.join(n)).expect("simulated session"))
        .collect();
    let set = ScanSet::along(&sessions, 2.0);
    let tuples = TrainingTuples::build(&set.xy, TupleRadii::default());
    let pre = GlobalPreprocess::default();
    let aug = AugmentParams::default();
    let model = MinkUNeXt::init(MinkConfig::Tiny, 1).expect("init");
    let vars = {
        let data = model.varmap().data().lock().expect("var map");
        let mut v: Vec<_> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let mut opt = AdamW::new(vars, AdamWParams::default()).expect("optimiser");
    let mut s = Split {
        batch,
        ..Split::default()
    };
    let cache = if cached {
        let t = Instant::now();
        let c = CloudCache::build(&pre, &sessions, &set, Heading::Sensor, &|| {}).expect("cache");
        s.cache_per_scan = secs(t) / set.len() as f64;
        Some(c)
    } else {
        None
    };
    let mut batches = pair_batches(&tuples, &set.drive, batch, 7);
    while batches.len() < steps + 1 {
        let more = pair_batches(&tuples, &set.drive, batch, batches.len() as u64);
        batches.extend(more);
    }
    for (k, b) in batches.iter().take(steps + 1).enumerate() {
        let mut part = Split::default();
        let input = match &cache {
            Some(c) => {
                let t = Instant::now();
                let input = batch_input(&pre, c, b, &aug, k as u64).expect("batch");
                part.augment = secs(t);
                input
            }
            None => {
                let t = Instant::now();
                let raw: Vec<_> = b
                    .par_iter()
                    .map(|&i| {
                        sessions[set.items[i].0]
                            .read_scan(set.items[i].1)
                            .expect("scan")
                    })
                    .collect();
                part.read = secs(t);
                let t = Instant::now();
                let augmented: Vec<_> = raw
                    .par_iter()
                    .enumerate()
                    .map(|(j, c)| {
                        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64((k * 1000 + j) as u64);
                        augment(c, &aug, &mut rng)
                    })
                    .collect();
                part.augment = secs(t);
                let t = Instant::now();
                let filtered: Vec<_> = augmented
                    .par_iter()
                    .map(|c| pre.filtered(c).expect("preprocess"))
                    .collect();
                part.preprocess = secs(t);
                let t = Instant::now();
                let coords: Vec<_> = filtered
                    .par_iter()
                    .map(|c| pre.quantize_turned(c, 0.0).expect("quantise"))
                    .collect();
                let input = SparseInput::from_clouds(&coords).expect("input");
                part.voxelize = secs(t);
                input
            }
        };
        let gflop = 3.0 * gflop_per_pass(&model, &input);
        let t = Instant::now();
        let emb = model.forward(&input, Mode::Train).expect("forward");
        part.forward = secs(t);
        let t = Instant::now();
        let (pos, neg) = tuples.batch_masks(b);
        let loss = truncated_smooth_ap(&emb, &pos, &neg, &SmoothApParams::default()).expect("loss");
        let grads = loss.backward().expect("backward");
        part.backward = secs(t);
        let t = Instant::now();
        opt.step(&grads, 1e-3).expect("step");
        part.step = secs(t);
        if k == 0 {
            continue; // warm-up
        }
        s.steps += 1;
        s.read += part.read;
        s.preprocess += part.preprocess;
        s.augment += part.augment;
        s.voxelize += part.voxelize;
        s.forward += part.forward;
        s.backward += part.backward;
        s.step += part.step;
        s.gflop_per_step += gflop / steps as f64;
    }
    s.dense_gflops = dense_gemm_gflops(2048, 64, 64, 5).unwrap_or(f64::NAN);
    s
}

fn child(variant: &str, batch: usize, steps: usize) -> Option<Split> {
    let exe = std::env::current_exe().ok()?;
    let mut cmd = Command::new(exe);
    cmd.env("TRAIN_STEP_CHILD", format!("{variant}:{batch}:{steps}"));
    match variant {
        "after" => cmd.env("CANDLE_NUM_THREADS", "1"),
        _ => cmd.env_remove("CANDLE_NUM_THREADS"),
    };
    let out = cmd.output().ok()?;
    if !out.status.success() {
        eprintln!(
            "{variant} b{batch}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        return None;
    }
    serde_json::from_slice(&out.stdout).ok()
}

fn main() {
    if let Ok(spec) = std::env::var("TRAIN_STEP_CHILD") {
        let p: Vec<&str> = spec.split(':').collect();
        let (batch, steps) = (
            p.get(1).and_then(|v| v.parse().ok()).unwrap_or(16),
            p.get(2).and_then(|v| v.parse().ok()).unwrap_or(4),
        );
        let after = p.first() == Some(&"after");
        mcl_dlf::net::gelu::use_reference_gelu(!after);
        let s = run_variant(after, batch, steps);
        println!("{}", serde_json::to_string(&s).unwrap_or_default());
        return;
    }
    let args: Vec<String> = std::env::args().collect();
    let steps = args
        .iter()
        .position(|a| a == "--steps")
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(4usize);
    world();
    println!(
        "train_step: tiny MinkUNeXt, simulated tiny world (seed 3), {steps} steps after one warm-up, {} rayon threads",
        rayon::current_num_threads()
    );
    println!(
        "| pipeline | batch | read | preprocess | augment | voxelize | forward | backward | step | ms/scan | scans/s | GFLOP/s (train) | dense GEMM GFLOP/s | speed-up |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for batch in [16usize, 64] {
        let mut before_rate = None;
        for variant in ["before", "after"] {
            let Some(s) = child(variant, batch, steps) else {
                continue;
            };
            let per = |v: f64| v * 1e3 / (s.batch * s.steps) as f64;
            let rate = s.scans_per_s();
            let speedup =
                before_rate.map_or("1.00".to_string(), |b: f64| format!("{:.2}", rate / b));
            if variant == "before" {
                before_rate = Some(rate);
            }
            println!(
                "| {variant} | {batch} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2} | {:.1} | {:.1} | {speedup} |",
                per(s.read),
                per(s.preprocess),
                per(s.augment),
                per(s.voxelize),
                per(s.forward),
                per(s.backward),
                per(s.step),
                per(s.total()),
                rate,
                s.gflop_per_step * s.steps as f64 / s.total(),
                s.dense_gflops
            );
            if variant == "after" {
                println!(
                    "|  | | cache build: {:.1} ms per scan, once per run | | | | | | | | | | | |",
                    s.cache_per_scan * 1e3
                );
            }
        }
    }
    println!(
        "(ms per scan per stage; GFLOP/s counts forward + backward as 3 x the forward's convolution FLOPs)"
    );
}
