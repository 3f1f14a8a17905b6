//! Measures a map's fine-stage acceptance thresholds on its own mapping drives (see [`crate::map::acceptance`]).
//!
//! For up to [`CalibrationOptions::samples`] map nodes (evenly spread), the node's raw mapping scan is registered
//! by every calibrated method twice, from a coarse-like initial guess (the truth, or the look-alike node's
//! position, offset by [`CalibrationOptions::guess_offset_m`] in a seeded direction and by
//! [`CalibrationOptions::guess_yaw_deg`] of yaw):
//! - against the nearest node of *another* drive (a true pair): right when the fine pose lands within
//!   [`CalibrationOptions::correct_within_m`] of the ground truth, wrong otherwise;
//! - against the [`CalibrationOptions::lookalikes`] nodes beyond 25 m whose descriptors match best, each 10 m
//!   from the others (false pairs, the places a misplaced coarse estimate proposes): always wrong. More than
//!   one per node, so that a 1 % rate can be resolved on a small map: with 70 false pairs, the rule could only
//!   refuse every one of them, and a single outlier look-alike set the threshold.
//!
//! Registrations that produce no pose, or one farther from the guess than `max_correction_m`, are refused by
//! the fine stage anyway and are not scored. The map then stores, per method, the right and wrong scores and
//! the threshold that lets at most [`CalibrationOptions::false_accept`] of the wrong ones through.

use super::fine::FineGuess;
use super::fine::FineStage;
use crate::dataset::{self, DatasetError, Session};
use crate::geometry::{Pose, pose_from_xyz_rpy, yaw_of};
use crate::map::acceptance::{Criterion, FineCalibration, MethodCalibration, PairScore};
use crate::mcl::calibration::{PairSample, sample_pairs};
use crate::register::Method;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// How a map is calibrated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibrationOptions {
    /// Map nodes sampled (each gives at most one true pair and `lookalikes` false ones).
    pub samples: usize,
    /// False pairs per sampled node: its best look-alikes beyond 25 m, at least 10 m apart.
    pub lookalikes: usize,
    /// Share of the wrong registrations a threshold may let through.
    pub false_accept: f64,
    /// A registration within this planar distance of the ground truth is right, metres.
    pub correct_within_m: f64,
    /// Planar offset of each initial guess, metres.
    pub guess_offset_m: f64,
    /// Yaw offset of each initial guess, degrees (its sign drawn per pair).
    pub guess_yaw_deg: f64,
    /// Seed of the offsets' directions.
    pub seed: u64,
}

impl Default for CalibrationOptions {
    fn default() -> Self {
        Self {
            samples: 100,
            lookalikes: 3,
            false_accept: 0.01,
            correct_within_m: 1.0,
            guess_offset_m: 1.0,
            guess_yaw_deg: 5.0,
            seed: 0,
        }
    }
}

/// Errors of a calibration run.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    /// A mapping drive of the map cannot be opened under the dataset root.
    #[error("mapping drive {session}: cannot open it under {}", dataset.display())]
    Drive {
        /// The drive (as the map names it).
        session: String,
        /// The dataset root given.
        dataset: PathBuf,
        /// Cause.
        #[source]
        source: DatasetError,
    },
    /// No scan of the drive has the node's stamp (the dataset is not the one the map was built from).
    #[error(
        "map node {node}: drive {session} has no scan stamped {stamp_ns} ns (is this the dataset the map was built from?)"
    )]
    NoScan {
        /// The node.
        node: usize,
        /// Its drive.
        session: String,
        /// Its stamp.
        stamp_ns: i64,
    },
    /// The node's scan cannot be read.
    #[error("map node {node}: reading its mapping scan")]
    Read {
        /// The node.
        node: usize,
        /// Cause.
        #[source]
        source: DatasetError,
    },
    /// The calibration's copy of the fine stage could not be built.
    #[error("building the fine stage to calibrate")]
    Stage(#[source] super::fine::FineError),
    /// A setting is out of range.
    #[error("invalid calibration option {name}: {reason}")]
    InvalidOption {
        /// The option.
        name: &'static str,
        /// What is wrong.
        reason: String,
    },
}

impl CalibrationOptions {
    /// Checks the ranges.
    pub fn validate(&self) -> Result<(), CalibrationError> {
        let bad = |name, reason: String| Err(CalibrationError::InvalidOption { name, reason });
        if self.samples == 0 {
            return bad("samples", "must be at least 1".into());
        }
        if self.lookalikes == 0 {
            return bad("lookalikes", "must be at least 1".into());
        }
        if !(self.false_accept >= 0.0 && self.false_accept < 1.0) {
            return bad(
                "false_accept",
                format!("{} is not in [0, 1)", self.false_accept),
            );
        }
        for (name, v) in [
            ("correct_within_m", self.correct_within_m),
            ("guess_offset_m", self.guess_offset_m),
            ("guess_yaw_deg", self.guess_yaw_deg),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(name, format!("{v} is not a finite value ≥ 0"));
            }
        }
        if self.correct_within_m == 0.0 {
            return bad("correct_within_m", "must be positive".into());
        }
        Ok(())
    }
}

/// How one registration of a pair ended.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Scored {
    Right(PairScore),
    Wrong(PairScore),
    /// No pose, or one the stage refuses by distance: never accepted, so not scored.
    Refused,
}

/// The mapping drives of a map, with each scan's index by stamp.
struct Drives {
    sessions: Vec<Session>,
    by_stamp: Vec<HashMap<i64, usize>>,
}

impl Drives {
    fn open(dataset: &Path, names: &[String]) -> Result<Self, CalibrationError> {
        let mut sessions = Vec::new();
        let mut by_stamp = Vec::new();
        for name in names {
            let s = dataset::open(&dataset.join(name)).map_err(|e| CalibrationError::Drive {
                session: name.clone(),
                dataset: dataset.to_path_buf(),
                source: e,
            })?;
            by_stamp.push(
                s.scans
                    .iter()
                    .enumerate()
                    .map(|(i, r)| (r.stamp_ns, i))
                    .collect(),
            );
            sessions.push(s);
        }
        Ok(Self { sessions, by_stamp })
    }

    /// The raw scan and ground-truth pose of map node `node`.
    fn scan_of(
        &self,
        stage: &FineStage,
        node: usize,
    ) -> Result<(crate::cloud::PointCloud, Pose), CalibrationError> {
        let n = &stage.map().nodes()[node];
        let d = n.drive as usize;
        let name = || {
            stage
                .map()
                .meta()
                .drives
                .get(d)
                .cloned()
                .unwrap_or_default()
        };
        let no_scan = || CalibrationError::NoScan {
            node,
            session: name(),
            stamp_ns: n.stamp_ns,
        };
        let (s, idx) = self
            .sessions
            .get(d)
            .zip(self.by_stamp.get(d))
            .ok_or_else(no_scan)?;
        let i = *idx.get(&n.stamp_ns).ok_or_else(no_scan)?;
        let truth = *s.ground_truth.get(i).ok_or_else(no_scan)?;
        let scan = s
            .read_scan(i)
            .map_err(|e| CalibrationError::Read { node, source: e })?;
        Ok((scan, truth))
    }
}

/// A coarse-like guess: `(x, y)` and `yaw` offset by the options' amounts in a direction drawn from `rng`.
fn offset_guess(
    x: f64,
    y: f64,
    z: f64,
    yaw: f64,
    node: usize,
    o: &CalibrationOptions,
    rng: &mut ChaCha8Rng,
) -> FineGuess {
    let dir: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
    let coarse = pose_from_xyz_rpy(
        x + o.guess_offset_m * dir.cos(),
        y + o.guess_offset_m * dir.sin(),
        z,
        0.0,
        0.0,
        yaw + sign * o.guess_yaw_deg.to_radians(),
    );
    FineGuess {
        coarse,
        heading_yaw: None,
        node,
    }
}

fn planar(a: &Pose, b: &Pose) -> f64 {
    (a.translation.vector - b.translation.vector).xy().norm()
}

/// Scores one registration: `truth` is `Some` for a true pair.
fn score(
    stage: &FineStage,
    out: &super::fine::FineOutcome,
    guess: &FineGuess,
    truth: Option<&Pose>,
    o: &CalibrationOptions,
) -> Scored {
    let Some(pose) = out.pose else {
        return Scored::Refused;
    };
    if planar(&pose, &guess.coarse) > stage.config().max_correction_m {
        return Scored::Refused;
    }
    let s = PairScore {
        fitness: out.fitness as f32,
        rmse: out.rmse as f32,
        inliers: out.inliers as u32,
    };
    match truth {
        Some(t) if planar(&pose, t) <= o.correct_within_m => Scored::Right(s),
        _ => Scored::Wrong(s),
    }
}

/// The scored registrations of one sampled node: per method, `(true pair, false pairs)`.
type NodeScores = Vec<(Option<Scored>, Vec<Scored>)>;

fn register_sample(
    stage: &FineStage,
    drives: &Drives,
    p: &PairSample,
    methods: &[Method],
    o: &CalibrationOptions,
) -> Result<NodeScores, CalibrationError> {
    let (scan, truth) = drives.scan_of(stage, p.query)?;
    let mut rng = ChaCha8Rng::seed_from_u64(o.seed ^ (p.query as u64).wrapping_mul(0x9E37_79B9));
    let (x, y, z, yaw) = (
        truth.translation.x,
        truth.translation.y,
        truth.translation.z,
        yaw_of(&truth),
    );
    let true_guess = p
        .revisit
        .map(|(j, _)| offset_guess(x, y, z, yaw, j, o, &mut rng));
    let false_guesses: Vec<FineGuess> = p
        .lookalikes
        .iter()
        .map(|&(k, _)| {
            let n = &stage.map().nodes()[k];
            offset_guess(n.x, n.y, n.z, yaw, k, o, &mut rng)
        })
        .collect();
    let mut q = stage.query(&scan);
    Ok(methods
        .iter()
        .map(|&m| {
            let t = true_guess.map(|g| score(stage, &q.refine_with(m, &g), &g, Some(&truth), o));
            let f = false_guesses
                .iter()
                .map(|g| score(stage, &q.refine_with(m, g), g, None, o))
                .collect();
            (t, f)
        })
        .collect())
}

/// Calibrates `methods` on `stage`'s map, reading the mapping scans from `dataset` (the root the map was built
/// from). Methods that need the network are skipped when the stage has none. `tick` is called once per sampled
/// node.
pub fn calibrate_map(
    stage: &FineStage,
    dataset: &Path,
    methods: &[Method],
    o: &CalibrationOptions,
    tick: &(dyn Fn() + Sync),
) -> Result<FineCalibration, CalibrationError> {
    o.validate()?;
    let stage = &stage.exhaustive().map_err(CalibrationError::Stage)?;
    let map = stage.map();
    let methods: Vec<Method> = methods
        .iter()
        .copied()
        .filter(|m| stage.has_network() || !m.needs_network())
        .collect();
    let drives = Drives::open(dataset, &map.meta().drives)?;
    let xy: Vec<[f64; 2]> = map.nodes().iter().map(|n| [n.x, n.y]).collect();
    let drive: Vec<u32> = map.nodes().iter().map(|n| n.drive).collect();
    let pairs = sample_pairs(
        &xy,
        &drive,
        &map.descriptor_matrix(),
        o.samples,
        o.lookalikes,
    );
    let per_node: Vec<NodeScores> = pairs
        .par_iter()
        .map(|p| {
            let r = register_sample(stage, &drives, p, &methods, o);
            tick();
            r
        })
        .collect::<Result<_, _>>()?;
    let calibrated = methods
        .iter()
        .enumerate()
        .map(|(k, &m)| {
            let (mut right, mut wrong) = (Vec::new(), Vec::new());
            let (mut n_true, mut n_false) = (0, 0);
            for node in &per_node {
                let (t, f) = &node[k];
                n_true += usize::from(t.is_some());
                n_false += f.len();
                for &s in t.iter().chain(f) {
                    match s {
                        Scored::Right(v) => right.push(v),
                        Scored::Wrong(v) => wrong.push(v),
                        Scored::Refused => {}
                    }
                }
            }
            let criterion = if m.uses_icp() {
                Criterion::Fitness
            } else {
                Criterion::Inliers
            };
            MethodCalibration::from_scores(
                m.name(),
                criterion,
                o.false_accept,
                (n_true, n_false),
                right,
                wrong,
            )
        })
        .collect();
    Ok(FineCalibration {
        correct_within_m: o.correct_within_m,
        guess_offset_m: o.guess_offset_m,
        guess_yaw_deg: o.guess_yaw_deg,
        methods: calibrated,
    })
}
