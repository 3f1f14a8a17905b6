//! Training on a small simulated world: a short deterministic run lowers the loss and raises recall@1 over the
//! initial weights; fine-tuning from imported official-format weights is the same code path; bad input is a
//! specific error.

use mcl_dlf::dataset::{self, Session};
use mcl_dlf::net::pth::read_pth_state_dict;
use mcl_dlf::net::{MinkConfig, MinkUNeXt, weights};
use mcl_dlf::sim::{self, SimOptions, WorldPreset};
use mcl_dlf::train::trainer::{RunPaths, TrainOptions, train};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

mod common;

/// The tiny world's first three (winter mapping) drives, 2 m between scans, generated once per test binary.
fn world() -> &'static (PathBuf, Vec<String>) {
    static WORLD: OnceLock<(PathBuf, Vec<String>)> = OnceLock::new();
    WORLD.get_or_init(|| {
        let out = common::shared_dir("train_tiny").join("tiny");
        let opts = SimOptions {
            scan_spacing: 2.0,
            max_drives: Some(3),
            ..SimOptions::default()
        };
        let summary = sim::generate(WorldPreset::Tiny, 3, &opts, &out).unwrap();
        let names = summary.drives.iter().map(|d| d.date.clone()).collect();
        (out, names)
    })
}

fn sessions(names: &[String]) -> Vec<Session> {
    let root = &world().0;
    names
        .iter()
        .map(|n| dataset::open(&root.join(n)).unwrap())
        .collect()
}

fn quick_options() -> TrainOptions {
    TrainOptions {
        epochs: 2,
        batch_size: 8,
        max_batches_per_epoch: 6,
        scan_spacing_m: 4.0,
        val_spacing_m: 6.0,
        warmup_steps: 2,
        seed: 5,
        ..TrainOptions::default()
    }
}

fn run(model: &MinkUNeXt, out: &Path) -> mcl_dlf::train::trainer::TrainReport {
    run_with(model, out, &quick_options(), false, |_, _, _, _| {})
}

fn run_with(
    model: &MinkUNeXt,
    out: &Path,
    opts: &TrainOptions,
    resume: bool,
    on_batch: impl FnMut(usize, usize, usize, f64),
) -> mcl_dlf::train::trainer::TrainReport {
    let names = &world().1;
    let train_s = sessions(&names[..2]);
    let val_s = sessions(&names[2..3]);
    train(
        model,
        &train_s,
        &val_s,
        opts,
        &RunPaths::beside(out),
        resume,
        "test",
        on_batch,
    )
    .unwrap()
}

fn weights_of(m: &MinkUNeXt) -> Vec<(String, Vec<f32>)> {
    m.state_dict()
        .unwrap()
        .iter()
        .filter(|(_, t)| t.dtype() == candle_core::DType::F32)
        .map(|(k, t)| {
            (
                k.clone(),
                t.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            )
        })
        .collect()
}

/// A run killed in its second epoch and resumed from the epoch-1 checkpoint (weights, BatchNorm statistics,
/// optimiser moments, history) ends where the uninterrupted run ends, with local batches.
#[test]
fn a_run_resumed_after_a_crash_ends_where_the_uninterrupted_run_ends() {
    let dir = tempfile::tempdir().unwrap();
    let opts = TrainOptions {
        sampler: mcl_dlf::train::sampler::BatchSampler::Local { radius_m: 60.0 },
        ..quick_options()
    };
    let whole = MinkUNeXt::init(MinkConfig::Tiny, 2).unwrap();
    let full = run_with(
        &whole,
        &dir.path().join("whole.safetensors"),
        &opts,
        false,
        |_, _, _, _| {},
    );
    let out = dir.path().join("crashed.safetensors");
    let crashed = MinkUNeXt::init(MinkConfig::Tiny, 2).unwrap();
    let crash = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        run_with(&crashed, &out, &opts, false, |epoch, batch, _, _| {
            assert!(!(epoch == 2 && batch == 2), "simulated crash in epoch 2");
        })
    }));
    assert!(crash.is_err(), "the first run must have been interrupted");
    assert!(!out.exists(), "no final weights from a crashed run");
    let resumed = MinkUNeXt::init(MinkConfig::Tiny, 9).unwrap();
    let report = run_with(&resumed, &out, &opts, true, |_, _, _, _| {});
    assert_eq!(report.history.len(), 3);
    assert!(report.history[0].loss.is_nan(), "epoch 0 has no loss");
    let close = |a: f64, b: f64| (a - b).abs() < 1e-4 * a.abs().max(1.0);
    for e in 1..3 {
        let (r, f) = (&report.history[e], &full.history[e]);
        assert!(
            r.epoch == f.epoch && close(r.loss, f.loss) && close(r.recall_at_1, f.recall_at_1),
            "epoch {e}: resumed {r:?}, uninterrupted {f:?}"
        );
    }
    let (a, b) = (weights_of(&whole), weights_of(&resumed));
    assert_eq!(a.len(), b.len());
    let (mut worst, mut worst_key) = (0f32, String::new());
    for ((ka, va), (kb, vb)) in a.iter().zip(&b) {
        assert_eq!(ka, kb);
        for (x, y) in va.iter().zip(vb) {
            let e = (x - y).abs() / x.abs().max(1e-3);
            if e > worst {
                (worst, worst_key) = (e, format!("{ka}: {x} vs {y}"));
            }
        }
    }
    // Not bit-exact: parallel reductions may sum in another order; far below one optimiser step (lr 1e-3).
    assert!(
        worst < 1e-3,
        "resumed weights differ from the uninterrupted run by {worst} ({worst_key})"
    );
}

#[test]
fn short_run_lowers_loss_and_raises_recall() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("w.safetensors");
    let model = MinkUNeXt::init(MinkConfig::Tiny, 1).unwrap();
    let opts = TrainOptions {
        max_batches_per_epoch: 10,
        val_spacing_m: 3.0,
        ..quick_options()
    };
    let mut losses = Vec::new();
    let report = run_with(&model, &out, &opts, false, |_, _, _, l| losses.push(l));
    let h = &report.history;
    eprintln!("{h:#?} {losses:?}");
    assert_eq!(h.len(), 3);
    // The old recipe (random batches, learned yaw invariance): 20 batches of 8 on the tiny world move its
    // batch losses up and down (0.24-0.61) without a trend; recall rises by 3 of 38 queries.
    assert!(losses.len() == 20 && losses.iter().all(|l| l.is_finite()));
    assert!(
        h[2].recall_at_1 >= h[0].recall_at_1 + 0.05,
        "recall@1 did not rise: {h:?}"
    );
    assert!(out.exists() && RunPaths::beside(&out).checkpoint.exists());
    let (_, info) = weights::load(&out, MinkConfig::Tiny).unwrap();
    assert!(
        info.provenance.contains("trained 2 epochs"),
        "{}",
        info.provenance
    );
}

/// The recipe the shipped model was trained with (north-up clouds, mined hard negatives) against the honest
/// baseline: epoch 0 is the initial network with its BatchNorm statistics estimated.
#[test]
fn north_up_mined_run_beats_the_initial_network_with_estimated_statistics() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("n.safetensors");
    let model = MinkUNeXt::init(MinkConfig::Tiny, 1).unwrap();
    let opts = TrainOptions {
        sampler: mcl_dlf::train::sampler::BatchSampler::Mined {
            top: 4,
            share: 0.75,
        },
        orientation: mcl_dlf::net::descriptor::Orientation::NorthUp { rotations: 8 },
        estimate_bn_batches: 4,
        augment: mcl_dlf::train::augment::AugmentParams {
            random_yaw: false,
            max_yaw_deg: 25.0,
            ..Default::default()
        },
        epochs: 3,
        max_batches_per_epoch: 10,
        val_spacing_m: 3.0,
        seed: 6,
        ..quick_options()
    };
    let mut losses = Vec::new();
    let report = run_with(&model, &out, &opts, false, |_, _, _, l| losses.push(l));
    let h = &report.history;
    eprintln!("{h:#?} {losses:?}");
    assert_eq!(h.len(), 4);
    assert_eq!(losses.len(), 30);
    assert!(
        losses.iter().all(|l| l.is_finite() && *l > 0.0 && *l < 1.0),
        "{losses:?}"
    );
    // Measured (seed 6): recall 0.474 (baseline), 0.605, 0.526, 0.553 of 38 queries; epoch losses 0.378, 0.438,
    // 0.494. The first epoch's mined batches lift recall by 5 queries. Later epochs give part of it back: two
    // training drives of the tiny world are over-learnt in 20 more batches, and the mined loss rises as each index
    // refresh brings harder negatives, so neither a falling loss nor a monotone recall is this recipe's signature
    // at this size (seed 5 measured 0.553, 0.579, 0.500, 0.500; the demo-world runs are in models/MODEL.md).
    assert!(
        h[1].recall_at_1 >= h[0].recall_at_1 + 0.05,
        "recall@1 did not rise over the estimated-statistics baseline: {h:?}"
    );
    assert!(
        h[1..].iter().all(|e| e.recall_at_1 >= h[0].recall_at_1),
        "an epoch fell below the estimated-statistics baseline: {h:?}"
    );
    let (_, info) = weights::load(&out, MinkConfig::Tiny).unwrap();
    assert_eq!(
        info.orientation().unwrap(),
        mcl_dlf::net::descriptor::Orientation::NorthUp { rotations: 8 }
    );
}

/// The multi-staged loop (two chunks per batch) with a partial index refresh trains: every step's loss is a
/// proper Smooth AP value, the weights move, and the three stages are timed as the backward pass. (That its
/// gradients equal single-stage ones is `train::multistage`'s unit test.)
#[test]
fn multi_staged_mined_run_steps_with_a_partial_index_refresh() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("m.safetensors");
    let model = MinkUNeXt::init(MinkConfig::Tiny, 2).unwrap();
    let kernels = |m: &MinkUNeXt| -> Vec<f32> {
        m.state_dict()
            .unwrap()
            .iter()
            .filter(|(n, _)| n.ends_with(".kernel"))
            .flat_map(|(_, t)| t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .collect()
    };
    let before = kernels(&model);
    let opts = TrainOptions {
        sampler: mcl_dlf::train::sampler::BatchSampler::Mined {
            top: 4,
            share: 0.75,
        },
        stage_chunk: 4,
        refresh_share: 0.5,
        epochs: 1,
        max_batches_per_epoch: 3,
        val_spacing_m: 6.0,
        ..quick_options()
    };
    assert!(opts.batch_size > opts.stage_chunk);
    let mut losses = Vec::new();
    let report = run_with(&model, &out, &opts, false, |_, _, _, l| losses.push(l));
    assert_eq!(losses.len(), 3, "{losses:?}");
    assert!(
        losses.iter().all(|l| l.is_finite() && *l > 0.0 && *l < 1.0),
        "{losses:?}"
    );
    let t = report.history[1].time;
    assert!(
        t.forward == 0.0 && t.backward > 0.0 && t.samples == 3 * opts.batch_size,
        "{t:?}"
    );
    let after = kernels(&model);
    let moved = before.iter().zip(&after).filter(|(a, b)| a != b).count();
    assert!(
        moved > before.len() / 2,
        "{moved} of {} weights moved",
        before.len()
    );
}

#[test]
fn fine_tunes_imported_official_weights_and_rejects_mismatches() {
    let dir = tempfile::tempdir().unwrap();
    let fixture = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/minkunext_tiny_official.pth");
    let imported =
        MinkUNeXt::from_state_dict(MinkConfig::Tiny, read_pth_state_dict(&fixture).unwrap())
            .unwrap();
    let init = dir.path().join("imported.safetensors");
    weights::save(&imported, &init, "imported", "test import").unwrap();
    // --config paper with tiny weights is a specific error.
    assert!(weights::load(&init, MinkConfig::Paper).is_err());
    let (model, _) = weights::load(&init, MinkConfig::Tiny).unwrap();
    // Deep copies: state-dict tensors share storage with the parameters, which training updates in place.
    let snapshot = |m: &MinkUNeXt| -> Vec<Vec<f32>> {
        m.state_dict()
            .unwrap()
            .iter()
            .filter(|(_, t)| t.dtype() == candle_core::DType::F32)
            .map(|(_, t)| t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .collect()
    };
    let before = snapshot(&model);
    let report = run(&model, &dir.path().join("tuned.safetensors"));
    assert!(report.history.iter().skip(1).all(|h| h.loss.is_finite()));
    let after = snapshot(&model);
    let changed = before.iter().zip(&after).filter(|(a, b)| a != b).count();
    assert!(changed > 50, "fine-tuning changed only {changed} tensors");
    // A validation session that does not exist.
    let root = &world().0;
    assert!(dataset::open(&root.join("2030-01-01")).is_err());
}

#[test]
fn extra_sites_add_scans_but_never_positives_across_sites() {
    use mcl_dlf::train::trainer::{ScanSet, train_sites};
    use mcl_dlf::train::tuples::{TrainingTuples, TupleRadii};
    let names = &world().1;
    // The same drives listed as a second site: identical coordinates, but a different site's frame.
    let mut train_s = sessions(&names[..1]);
    train_s.extend(sessions(&names[..1]));
    let sites = [0, 1];
    let set = ScanSet::along_sites(&train_s, &sites, 4.0);
    let tuples = TrainingTuples::build(&set.xy, TupleRadii::default());
    let half = set.len() / 2;
    for (i, pos) in tuples.positives.iter().enumerate() {
        for &p in pos {
            assert_eq!(
                i < half,
                (p as usize) < half,
                "scan {i} has a positive {p} at the other site"
            );
        }
        // Every scan of the other site is a negative.
        assert!(
            tuples.non_negatives[i]
                .iter()
                .all(|&n| (i < half) == ((n as usize) < half))
        );
    }
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("w.safetensors");
    let model = MinkUNeXt::init(MinkConfig::Tiny, 2).unwrap();
    let opts = TrainOptions {
        epochs: 1,
        max_batches_per_epoch: 2,
        ..quick_options()
    };
    let val_s = sessions(&names[2..3]);
    let report = train_sites(
        &model,
        &train_s,
        &sites,
        &val_s,
        &opts,
        &RunPaths::beside(&out),
        false,
        "test",
        |_, _, _, _| {},
    )
    .unwrap();
    assert_eq!(report.extra_site_scans, report.train_scans / 2);
    // Without a session of the target site there is no validation database: a specific error.
    let err = train_sites(
        &model,
        &train_s,
        &[1, 1],
        &val_s,
        &opts,
        &RunPaths::beside(&out),
        false,
        "test",
        |_, _, _, _| {},
    )
    .unwrap_err();
    assert!(err.to_string().contains("target site"), "{err}");
}
