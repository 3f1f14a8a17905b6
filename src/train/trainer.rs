//! The training loop: MinkUNeXt on the scans of mapping drives with positives/negatives from ground truth,
//! validated after every epoch by place-recognition recall on a held-out drive; checkpoints every epoch and
//! resumes exactly (weights + optimiser moments + epoch counter).

use super::TrainError;
use super::augment::{AugmentParams, augment};
use super::cache::{CloudCache, Heading};
use super::optim::AdamWParams;
use super::run::Run;
use super::sampler::BatchSampler;
use super::tuples::{TrainingTuples, TupleRadii};
use crate::dataset::Session;
use crate::net::config::MinkConfig;
use crate::net::descriptor::Orientation;
use crate::net::infer::FastNet;
use crate::net::minkunext::{MinkUNeXt, SparseInput};
use crate::net::preprocess::GlobalPreprocess;
use crate::net::weights;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// The metric-learning loss.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LossKind {
    /// Truncated Smooth AP (MinkUNeXt's loss).
    SmoothAp {
        tau: f64,
        positives_per_query: usize,
    },
    /// Batch-hard triplet loss.
    Triplet { margin: f64 },
    /// Proxy-NCA against a learned embedding per place ([`super::proxies`]): places `spacing_m` apart,
    /// softmax temperature, and the proxies' learning rate as a multiple of the network's.
    Proxy {
        temperature: f64,
        spacing_m: f64,
        lr_mult: f64,
    },
}

/// Everything that defines a training run; every field has a default.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct TrainOptions {
    /// Epochs to train (in total, counting resumed ones).
    pub epochs: usize,
    /// Scans per batch (pairs of positives).
    pub batch_size: usize,
    /// Optimiser.
    pub adam: AdamWParams,
    /// Linear warm-up steps before the cosine decay.
    pub warmup_steps: usize,
    /// Loss.
    pub loss: LossKind,
    /// Positive / negative radii.
    pub radii: TupleRadii,
    /// Augmentation.
    pub augment: AugmentParams,
    /// Training scans are taken at least this far apart along each drive, metres.
    pub scan_spacing_m: f64,
    /// Validation (database and query) scans at least this far apart, metres.
    pub val_spacing_m: f64,
    /// Stop an epoch after this many batches (0 = no limit).
    pub max_batches_per_epoch: usize,
    /// Seed of sampling and augmentation.
    pub seed: u64,
    /// Cross-batch memory: embeddings of this many recent training scans join each batch's ranking as
    /// constants (0 = off, the reference's in-batch loss).
    pub memory: usize,
    /// How the anchors of a batch are chosen.
    pub sampler: BatchSampler,
    /// Heading of the training clouds: `Learned` turns nothing (yaw invariance learned from augmentation);
    /// `NorthUp` turns every training scan by its ground-truth yaw and saves the weights as north-up.
    #[serde(with = "orientation_serde")]
    pub orientation: Orientation,
    /// Refresh the hard-negative index every this many optimiser steps (and at every epoch start); 0 = only
    /// at epoch starts. Used by the `Mined` sampler.
    pub mine_every: usize,
    /// Validate each epoch on at most this many evenly spaced queries of the validation drive (0 = all).
    pub val_max_queries: usize,
    /// Before the epoch-0 validation of a fresh run, estimate the BatchNorm running statistics with this many
    /// forward passes in training mode (no weight changes), so that epoch 0 is the honest baseline: the
    /// initial network with its statistics estimated, not an un-normalised one (0 = off).
    #[serde(default)]
    pub estimate_bn_batches: usize,
    /// Multi-staged backpropagation ([`super::multistage`]) in chunks of this many scans, so that the loss
    /// ranks a whole large batch exactly with the memory of one chunk's graph (0 = one graph per batch).
    /// BatchNorm sees one chunk at a time, as in the reference.
    pub stage_chunk: usize,
    /// Share of the non-validation scans whose index rows are recomputed at each epoch's end, (0, 1]; the
    /// validation database is always recomputed, and mined batches overwrite their own rows at every step.
    pub refresh_share: f64,
}

mod orientation_serde {
    use crate::net::descriptor::Orientation;
    pub fn serialize<S: serde::Serializer>(o: &Orientation, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&o.label())
    }
    pub fn deserialize<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Orientation, D::Error> {
        let text = <String as serde::Deserialize>::deserialize(d)?;
        Orientation::parse(&text).map_err(serde::de::Error::custom)
    }
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self {
            epochs: 10,
            batch_size: 16,
            adam: AdamWParams::default(),
            warmup_steps: 20,
            loss: LossKind::SmoothAp {
                tau: 0.01,
                positives_per_query: 4,
            },
            radii: TupleRadii::default(),
            augment: AugmentParams::default(),
            scan_spacing_m: 2.0,
            val_spacing_m: 2.0,
            max_batches_per_epoch: 0,
            seed: 0,
            memory: 0,
            sampler: BatchSampler::Random,
            orientation: Orientation::Learned,
            mine_every: 0,
            val_max_queries: 0,
            estimate_bn_batches: 0,
            stage_chunk: 0,
            refresh_share: 1.0,
        }
    }
}

/// Shift between the position frames of two training sites, metres (far beyond any negative radius).
pub const SITE_OFFSET_M: f64 = 1.0e7;

/// Scans chosen from several sessions, with their planar ground-truth positions and drive ids.
#[derive(Debug, Clone, Default)]
pub struct ScanSet {
    /// (session index, scan index) of each chosen scan.
    pub items: Vec<(usize, usize)>,
    /// Planar ground-truth position of each chosen scan.
    pub xy: Vec<[f64; 2]>,
    /// Drive (session index) of each chosen scan.
    pub drive: Vec<usize>,
}

impl ScanSet {
    /// Scans of `sessions` at least `spacing` metres apart along each drive's ground truth.
    pub fn along(sessions: &[Session], spacing: f64) -> Self {
        Self::along_sites(sessions, &vec![0; sessions.len()], spacing)
    }

    /// As [`ScanSet::along`] for sessions recorded at several sites (`site_of_session[i]` = site of session
    /// `i`). Each site's ground-truth frame is its own, so positions of site `k` are shifted by
    /// `k ·` [`SITE_OFFSET_M`]: scans of different sites are never positives and always negatives of each other.
    /// Sessions without a site entry are left out ([`train_sites`] refuses mismatched lengths first).
    pub fn along_sites(sessions: &[Session], site_of_session: &[usize], spacing: f64) -> Self {
        let mut set = Self::default();
        for (si, (s, &site)) in sessions.iter().zip(site_of_session).enumerate() {
            let shift = site as f64 * SITE_OFFSET_M;
            let mut last: Option<[f64; 2]> = None;
            for (i, p) in s.ground_truth.iter().enumerate() {
                let xy = [p.translation.x, p.translation.y];
                if last.is_none_or(|l| (l[0] - xy[0]).hypot(l[1] - xy[1]) >= spacing) {
                    set.items.push((si, i));
                    set.xy.push([xy[0] + shift, xy[1]]);
                    set.drive.push(si);
                    last = Some(xy);
                }
            }
        }
        set
    }

    /// The scans whose session satisfies `keep`.
    pub fn filter_sessions(&self, keep: impl Fn(usize) -> bool) -> Self {
        let mut out = Self::default();
        for k in 0..self.len() {
            if keep(self.items[k].0) {
                out.items.push(self.items[k]);
                out.xy.push(self.xy[k]);
                out.drive.push(self.drive[k]);
            }
        }
        out
    }

    /// Number of scans.
    pub fn len(&self) -> usize {
        self.items.len()
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }
}

/// Reads a number that may be `null` (a NaN written by serde_json) as NaN, so that `--resume` reads back the
/// history it wrote.
fn nan_from_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    use serde::Deserialize;
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// One epoch's figures.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpochRecord {
    /// Epoch number (1-based; 0 = before training).
    pub epoch: usize,
    /// Mean training loss (NaN before training; written as JSON `null`, which serde_json makes of NaN).
    #[serde(deserialize_with = "nan_from_null")]
    pub loss: f64,
    /// Validation recall@1.
    pub recall_at_1: f64,
    /// Validation recall@1%.
    pub recall_at_1pct: f64,
    /// Learning rate at the end of the epoch.
    pub lr: f64,
    /// Wall time of the epoch, seconds.
    pub seconds: f64,
    /// Where the epoch's time went, seconds.
    #[serde(default)]
    pub time: StepTimes,
}

/// Wall time per stage of training, seconds (summed over an epoch or a bench run).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StepTimes {
    /// Augmentation and quantisation of the cached clouds, and building the sparse input (kernel maps).
    pub augment_voxelize: f64,
    /// Forward pass with the graph.
    pub forward: f64,
    /// Loss and backward pass.
    pub backward: f64,
    /// Optimiser step.
    pub step: f64,
    /// Refreshing the hard-negative index (forward passes with no graph).
    pub mine: f64,
    /// Validation.
    pub validate: f64,
    /// Training samples (scans) processed.
    pub samples: usize,
}

impl std::ops::AddAssign for StepTimes {
    fn add_assign(&mut self, o: Self) {
        self.augment_voxelize += o.augment_voxelize;
        self.forward += o.forward;
        self.backward += o.backward;
        self.step += o.step;
        self.mine += o.mine;
        self.validate += o.validate;
        self.samples += o.samples;
    }
}

/// Result of a run.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct TrainReport {
    /// Per-epoch history, epoch 0 = the initial weights.
    pub history: Vec<EpochRecord>,
    /// Training scans used (all sites).
    pub train_scans: usize,
    /// Training scans from extra sites (pretraining data), included in `train_scans`.
    pub extra_site_scans: usize,
    /// Training scans without any positive (never anchors), counted.
    pub scans_without_positive: usize,
    /// Validation queries evaluated / skipped for lack of a database scan within the radius.
    pub val_queries: usize,
    /// Skipped validation queries.
    pub val_skipped: usize,
    /// The options used.
    pub options: TrainOptions,
}

/// Paths of a run's files next to the output weights `W`: `W` (final weights), `W.ckpt.safetensors`,
/// `W.opt.safetensors`, `W.history.json`.
pub struct RunPaths {
    /// Final weights.
    pub weights: PathBuf,
    /// Latest checkpoint weights.
    pub checkpoint: PathBuf,
    /// Optimiser state of the checkpoint.
    pub optimizer: PathBuf,
    /// History of the checkpoint (JSON).
    pub history: PathBuf,
    /// Place proxies of the checkpoint (proxy loss only).
    pub proxies: PathBuf,
    /// Optimiser state of the place proxies.
    pub proxy_optimizer: PathBuf,
}

impl RunPaths {
    /// Paths beside `out`.
    pub fn beside(out: &Path) -> Self {
        let s = out.to_string_lossy();
        Self {
            weights: out.to_path_buf(),
            checkpoint: PathBuf::from(format!("{s}.ckpt.safetensors")),
            optimizer: PathBuf::from(format!("{s}.opt.safetensors")),
            history: PathBuf::from(format!("{s}.history.json")),
            proxies: PathBuf::from(format!("{s}.proxies.safetensors")),
            proxy_optimizer: PathBuf::from(format!("{s}.proxies-opt.safetensors")),
        }
    }
}

/// Trains `model` in place on the drives of one site. `on_batch(epoch, batch, batches, loss)` reports progress;
/// returns the report.
#[allow(clippy::too_many_arguments)]
pub fn train(
    model: &MinkUNeXt,
    train_sessions: &[Session],
    val_sessions: &[Session],
    opts: &TrainOptions,
    paths: &RunPaths,
    resume: bool,
    name: &str,
    on_batch: impl FnMut(usize, usize, usize, f64),
) -> Result<TrainReport, TrainError> {
    let sites = vec![0; train_sessions.len()];
    train_sites(
        model,
        train_sessions,
        &sites,
        val_sessions,
        opts,
        paths,
        resume,
        name,
        on_batch,
    )
}

/// Scale of the unit-ball normalisation, metres, used to express metric augmentation (jitter) in the
/// normalised units of the cached clouds (the crop radius; the true scale of a scan is within ~20 % of it).
const NORMALISED_UNIT_M: f32 = 50.0;

/// Everything a run prepares once: the scan set, its tuples, the cached clouds, the validation queries.
pub(crate) struct Prepared {
    pub(crate) set: ScanSet,
    pub(crate) tuples: TrainingTuples,
    pub(crate) cache: CloudCache,
    /// Indices into `set` of the target site's scans (the validation database).
    pub(crate) db: Vec<usize>,
    /// The validation queries and their cached clouds (as the sensor saw them).
    pub(crate) queries: ScanSet,
    pub(crate) query_cache: CloudCache,
    pub(crate) extra_site_scans: usize,
    pub(crate) scans_without_positive: usize,
}

fn prepare(
    pre: &GlobalPreprocess,
    train_sessions: &[Session],
    site_of_session: &[usize],
    val_sessions: &[Session],
    opts: &TrainOptions,
) -> Result<Prepared, TrainError> {
    if site_of_session.len() != train_sessions.len() {
        return Err(TrainError::Data(format!(
            "{} sites for {} training sessions",
            site_of_session.len(),
            train_sessions.len()
        )));
    }
    if !site_of_session.contains(&0) {
        return Err(TrainError::Data(
            "no training session of the target site (site 0)".into(),
        ));
    }
    if opts.radii.pos_radius <= 0.0 || opts.radii.neg_radius < opts.radii.pos_radius {
        return Err(TrainError::Data(
            "need 0 < positive radius <= negative radius".into(),
        ));
    }
    let set = ScanSet::along_sites(train_sessions, site_of_session, opts.scan_spacing_m);
    if set.len() < opts.batch_size.max(4) {
        return Err(TrainError::Data(format!(
            "only {} training scans",
            set.len()
        )));
    }
    let tuples = TrainingTuples::build(&set.xy, opts.radii);
    let scans_without_positive = tuples.positives.iter().filter(|p| p.is_empty()).count();
    let db: Vec<usize> = (0..set.len())
        .filter(|&k| site_of_session[set.items[k].0] == 0)
        .collect();
    let mut queries = ScanSet::along(val_sessions, opts.val_spacing_m);
    if opts.val_max_queries > 0 && queries.len() > opts.val_max_queries {
        let n = queries.len();
        let keep: Vec<usize> = (0..opts.val_max_queries)
            .map(|k| k * n / opts.val_max_queries)
            .collect();
        queries = ScanSet {
            items: keep.iter().map(|&k| queries.items[k]).collect(),
            xy: keep.iter().map(|&k| queries.xy[k]).collect(),
            drive: keep.iter().map(|&k| queries.drive[k]).collect(),
        };
    }
    let heading = match opts.orientation {
        Orientation::Learned => Heading::Sensor,
        Orientation::NorthUp { .. } => Heading::Map,
    };
    let cache = CloudCache::build(pre, train_sessions, &set, heading, &|| {})?;
    let query_cache = CloudCache::build(pre, val_sessions, &queries, Heading::Sensor, &|| {})?;
    tracing::info!(
        scans = set.len(),
        points = cache.points(),
        queries = queries.len(),
        "training clouds cached"
    );
    Ok(Prepared {
        extra_site_scans: set.len() - db.len(),
        set,
        tuples,
        cache,
        db,
        queries,
        query_cache,
        scans_without_positive,
    })
}

/// Descriptors (row-major) of cached clouds, each turned by every yaw of `yaws` (one row per cloud of
/// `yaws.len()` vectors), with the inference snapshot `net`, 32 clouds per forward.
pub fn describe_cached(
    net: &FastNet,
    pre: &GlobalPreprocess,
    cache: &CloudCache,
    indices: &[usize],
    yaws: &[f64],
) -> Result<Vec<f32>, TrainError> {
    let jobs: Vec<(usize, f64)> = indices
        .iter()
        .flat_map(|&i| yaws.iter().map(move |&y| (i, y)))
        .collect();
    let mut out = Vec::new();
    for chunk in jobs.chunks(32) {
        let coords = chunk
            .par_iter()
            .map(|&(i, y)| {
                pre.quantize_turned(cache.get(i), y)
                    .map_err(|e| TrainError::Data(e.to_string()))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let input =
            SparseInput::from_clouds(&coords).map_err(|e| TrainError::Data(e.to_string()))?;
        for d in net
            .descriptors(&input)
            .map_err(|e| TrainError::Data(e.to_string()))?
        {
            out.extend(d);
        }
    }
    Ok(out)
}

/// The network input of one training batch: each cached cloud augmented (metric jitter expressed in normalised
/// units; the rigid part is a rotation, since the unit-ball normalisation removes translations) and quantised.
pub fn batch_input(
    pre: &GlobalPreprocess,
    cache: &CloudCache,
    batch: &[usize],
    augment_params: &AugmentParams,
    seed: u64,
) -> Result<SparseInput, TrainError> {
    let params = AugmentParams {
        jitter_sigma: augment_params.jitter_sigma / NORMALISED_UNIT_M,
        jitter_clip: augment_params.jitter_clip / NORMALISED_UNIT_M,
        translation_sigma: 0.0,
        ..*augment_params
    };
    let coords = batch
        .par_iter()
        .enumerate()
        .map(|(k, &i)| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ k as u64);
            let a = augment(cache.get(i), &params, &mut rng);
            pre.quantize_turned(&a, 0.0)
                .map_err(|e| TrainError::Data(e.to_string()))
        })
        .collect::<Result<Vec<_>, _>>()?;
    SparseInput::from_clouds(&coords).map_err(|e| TrainError::Data(e.to_string()))
}

/// Trains `model` in place on drives of several sites: `site_of_session[i]` is the site of
/// `train_sessions[i]`; site 0 is the target site, whose drives are the validation database (the validation
/// session is recorded there too). Drives of other sites add places and conditions (pretraining data).
///
/// The clouds are preprocessed once ([`CloudCache`]); the epochs run in [`Run`]: every epoch ends by refreshing
/// the hard-negative index (which also gives the validation database), and the `Mined` sampler refreshes it
/// every `mine_every` steps.
#[allow(clippy::too_many_arguments)]
pub fn train_sites(
    model: &MinkUNeXt,
    train_sessions: &[Session],
    site_of_session: &[usize],
    val_sessions: &[Session],
    opts: &TrainOptions,
    paths: &RunPaths,
    resume: bool,
    name: &str,
    mut on_batch: impl FnMut(usize, usize, usize, f64),
) -> Result<TrainReport, TrainError> {
    let pre = GlobalPreprocess::default();
    let prep = prepare(&pre, train_sessions, site_of_session, val_sessions, opts)?;
    let mut run = Run::new(model, &pre, &prep, opts)?;
    let mut history = if resume && paths.checkpoint.exists() {
        run.resume(paths)?
    } else {
        Vec::new()
    };
    if history.is_empty() {
        history.push(run.baseline()?);
    }
    let first_epoch = history.last().map_or(1, |h| h.epoch + 1);
    for epoch in first_epoch..=opts.epochs {
        history.push(run.epoch(epoch, &mut on_batch)?);
        run.save_checkpoint(paths, &history, name)?;
    }
    let provenance = format!(
        "trained {} epochs ({name}); options {}",
        opts.epochs,
        serde_json::to_string(opts).unwrap_or_default()
    );
    weights::save_oriented(model, &paths.weights, name, &provenance, opts.orientation)
        .map_err(|e| TrainError::Data(e.to_string()))?;
    Ok(TrainReport {
        history,
        train_scans: prep.set.len(),
        extra_site_scans: prep.extra_site_scans,
        scans_without_positive: prep.scans_without_positive,
        val_queries: run.last_val.queries,
        val_skipped: run.last_val.skipped_no_positive,
        options: opts.clone(),
    })
}

/// The configuration a weights file declares, checked against the requested one.
pub fn check_init_config(path: &Path, requested: MinkConfig) -> Result<MinkUNeXt, TrainError> {
    weights::load(path, requested)
        .map(|(m, _)| m)
        .map_err(|e| TrainError::Data(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_files_sit_beside_the_output_weights() {
        let p = RunPaths::beside(Path::new("runs/r1/model.safetensors"));
        assert_eq!(p.weights, PathBuf::from("runs/r1/model.safetensors"));
        assert_eq!(
            p.checkpoint,
            PathBuf::from("runs/r1/model.safetensors.ckpt.safetensors")
        );
        assert_eq!(
            p.optimizer,
            PathBuf::from("runs/r1/model.safetensors.opt.safetensors")
        );
        assert_eq!(
            p.history,
            PathBuf::from("runs/r1/model.safetensors.history.json")
        );
    }

    #[test]
    fn the_baseline_epoch_without_a_loss_survives_the_history_file() {
        let h = vec![EpochRecord {
            epoch: 0,
            loss: f64::NAN,
            recall_at_1: 0.25,
            recall_at_1pct: 0.5,
            lr: 0.0,
            seconds: 1.5,
            time: StepTimes::default(),
        }];
        let text = serde_json::to_string(&h).unwrap();
        assert!(text.contains("\"loss\":null"), "{text}");
        let back: Vec<EpochRecord> = serde_json::from_str(&text).unwrap();
        assert!(back[0].loss.is_nan());
        assert_eq!(back[0].recall_at_1, 0.25);
        // A history written before the stage times existed still reads.
        let old = r#"[{"epoch":1,"loss":0.5,"recall_at_1":0.1,"recall_at_1pct":0.2,"lr":0.001,"seconds":3.0}]"#;
        let back: Vec<EpochRecord> = serde_json::from_str(old).unwrap();
        assert_eq!(back[0].time, StepTimes::default());
    }

    #[test]
    fn filtering_sessions_keeps_items_positions_and_drives_together() {
        let set = ScanSet {
            items: vec![(0, 0), (1, 0), (0, 5), (2, 1)],
            xy: vec![[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]],
            drive: vec![0, 1, 0, 2],
        };
        let kept = set.filter_sessions(|s| s != 1);
        assert_eq!(kept.items, vec![(0, 0), (0, 5), (2, 1)]);
        assert_eq!(kept.xy, vec![[0.0, 0.0], [2.0, 0.0], [3.0, 0.0]]);
        assert_eq!(kept.drive, vec![0, 0, 2]);
        assert!(set.filter_sessions(|_| false).is_empty());
    }
}
