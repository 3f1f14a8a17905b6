//! The fine stage of the localizer: registers a query scan against the map node nearest to the coarse estimate
//! and composes the result into a full 6-DoF map pose, `T_map_query = T_map_node · T_node_query`.
//!
//! [`FineConfig`] holds every setting (each defaulted, read from `[localizer.fine]`); [`FineStage`] is shared by
//! every robot (`Arc`, `Send + Sync`) and keeps a bounded cache of the per-node registration targets (ICP
//! normals and k-d trees, FPFH and network local features), because a robot revisits the same few nodes.
//! It only composes `register/` and the map's node clouds: no particle filter, no I/O beyond the mapped map, no
//! per-robot state (the caller supplies the initial guess), and it never feeds the fine pose back anywhere.

use crate::cloud::PointCloud;
use crate::cloud::filters::try_voxel_downsample;
use crate::cloud::normals::{NormalParams, estimate_normals};
use crate::geometry::{Pose, pose_from_xyz_rpy, wrap_angle, yaw_of};
use crate::map::Map;
use crate::map::builder::preprocess_cloud;
use crate::map::descriptor::beam_pattern_of;
use crate::net::MinkUNeXtDescriptor;
use crate::net::scancontext::BeamPattern;
use crate::register::pipeline::fpfh_features;
use crate::register::{
    FailureReason, Features, IcpSource, IcpTargets, Method, PipelineConfig, Polish, Registration,
    RegistrationError, register_features, register_icp,
};
use std::collections::HashMap;
use std::fmt;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Instant;

mod config;

pub use config::*;

/// Errors building a [`FineStage`].
#[derive(Debug, thiserror::Error)]
pub enum FineError {
    /// `dlf` / `dlf+icp` without a local-feature network.
    #[error("fine method {method} needs the MinkUNeXt network for local features (give --weights)")]
    NeedsNetwork {
        /// The method.
        method: &'static str,
    },
    /// A setting is out of range.
    #[error("invalid [localizer.fine] {name}: {reason}")]
    InvalidConfig {
        /// The setting.
        name: &'static str,
        /// What is wrong.
        reason: String,
    },
}

/// Why a fine result was not used (the fix stays coarse).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub enum FineRejection {
    /// The registration ran on valid input but found no transform.
    Failed(FailureReason),
    /// The registration or the network refused the input (message).
    Error(String),
    /// The last ICP stage matched too few source points.
    LowFitness {
        /// Fitness reached.
        got: f64,
        /// Fitness required.
        need: f64,
    },
    /// The last stage had too few inliers.
    TooFewInliers {
        /// Inliers found.
        got: usize,
        /// Inliers required.
        need: usize,
    },
    /// The fine pose is implausibly far from the coarse one.
    TooFarFromCoarse {
        /// Planar distance between the two, metres.
        distance_m: f64,
        /// The limit, metres.
        max_m: f64,
    },
}

impl FineRejection {
    /// A short name (`failed`, `error`, `low_fitness`, `too_few_inliers`, `too_far`).
    pub fn name(&self) -> &'static str {
        match self {
            Self::Failed(_) => "failed",
            Self::Error(_) => "error",
            Self::LowFitness { .. } => "low_fitness",
            Self::TooFewInliers { .. } => "too_few_inliers",
            Self::TooFarFromCoarse { .. } => "too_far",
        }
    }
}

impl fmt::Display for FineRejection {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Failed(r) => write!(f, "registration failed: {r}"),
            Self::Error(e) => f.write_str(e),
            Self::LowFitness { got, need } => write!(f, "ICP fitness {got:.3} below {need:.3}"),
            Self::TooFewInliers { got, need } => write!(f, "{got} inliers, at least {need} needed"),
            Self::TooFarFromCoarse { distance_m, max_m } => write!(
                f,
                "fine pose {distance_m:.2} m from the coarse one (limit {max_m:.2} m)"
            ),
        }
    }
}

impl From<RegistrationError> for FineRejection {
    fn from(e: RegistrationError) -> Self {
        match e {
            RegistrationError::Failed { reason } => Self::Failed(reason),
            other => Self::Error(other.to_string()),
        }
    }
}

/// Wall time of the fine stage's parts, milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct FineTiming {
    /// Query preprocessing (map preprocessing, downsampling) plus target preparation on a cache miss.
    pub preprocess_ms: f64,
    /// Query features (FPFH or network) plus target features on a cache miss.
    pub features_ms: f64,
    /// Feature matching.
    pub matching_ms: f64,
    /// RANSAC.
    pub ransac_ms: f64,
    /// ICP.
    pub icp_ms: f64,
    /// The whole refinement of this method (shared query preparation counted in the first method that used it).
    pub total_ms: f64,
}

/// The result of refining one update with one method.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FineOutcome {
    /// The registration variant.
    pub method: Method,
    /// The map node registered against.
    pub node: usize,
    /// `T_node_query` from the registration, when it produced one.
    pub t_node_query: Option<Pose>,
    /// The fine map pose `T_map_node · T_node_query`, when it produced one (also when rejected).
    pub pose: Option<Pose>,
    /// Fitness of the last stage.
    pub fitness: f64,
    /// RMSE of the last stage, metres.
    pub rmse: f64,
    /// Inliers of the last stage.
    pub inliers: usize,
    /// Feature correspondences fed to RANSAC (0 for `icp`).
    pub correspondences: usize,
    /// ICP starts tried (`icp`: 1 plus the yaw hypotheses used; 0 for the feature methods).
    pub icp_starts: usize,
    /// Why the result was not used; `None` when accepted.
    pub rejection: Option<FineRejection>,
    /// Timings.
    pub timing: FineTiming,
}

impl FineOutcome {
    /// True when the fine pose replaces the coarse one.
    pub fn accepted(&self) -> bool {
        self.rejection.is_none() && self.pose.is_some()
    }
}

/// What the caller knows about the update being refined.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FineGuess {
    /// The coarse map pose (x, y and the particles' yaw).
    pub coarse: Pose,
    /// The yaw of the heading between consecutive coarse positions, when the robot moved enough to tell.
    pub heading_yaw: Option<f64>,
    /// The map node to register against (nearest to the coarse estimate).
    pub node: usize,
}

/// Cache counters of a [`FineStage`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct CacheStats {
    /// Prepared targets found in the cache.
    pub hits: u64,
    /// Prepared targets computed.
    pub misses: u64,
    /// Nodes dropped to respect the bound.
    pub evictions: u64,
    /// Nodes held now.
    pub nodes: usize,
}

type Prepared<T> = OnceLock<Result<Arc<T>, FineRejection>>;

/// The prepared registration targets of one node, each computed on first use.
#[derive(Default)]
struct NodeTargets {
    icp: Prepared<IcpTargets>,
    fpfh: Prepared<Features>,
    dlf: Prepared<Features>,
    track: Prepared<TrackCloud>,
}

/// A node's cloud as scan tracking's local map takes it (node frame): one point per `voxel`, with normals.
#[derive(Debug)]
pub struct TrackCloud {
    /// The voxel it was made with, metres.
    pub voxel: f32,
    /// Points.
    pub points: Vec<nalgebra::Point3<f32>>,
    /// Their unit normals (zero where none was found).
    pub normals: Vec<nalgebra::Vector3<f32>>,
}

impl TrackCloud {
    fn new(cloud: &PointCloud, voxel: f32, normals: &NormalParams) -> Result<Self, FineRejection> {
        let cloud =
            try_voxel_downsample(cloud, voxel).map_err(|e| FineRejection::Error(e.to_string()))?;
        let est = estimate_normals(&cloud, normals);
        Ok(Self {
            voxel,
            points: cloud.points,
            normals: est.normals,
        })
    }
}

struct Cache {
    nodes: HashMap<usize, (Arc<NodeTargets>, u64)>,
    clock: u64,
}

/// The query side, prepared lazily once per update and shared by every method refining it.
struct Query<'a> {
    scan: &'a PointCloud,
    cloud: Option<PointCloud>,
    icp: Option<Result<IcpSource, FineRejection>>,
    fpfh: Option<Result<Features, FineRejection>>,
    dlf: Option<Result<Features, FineRejection>>,
}

/// One query scan of a [`FineStage`], refined against one or more nodes (see [`FineStage::query`]).
pub struct FineQuery<'a> {
    stage: &'a FineStage,
    q: Query<'a>,
}

impl FineQuery<'_> {
    /// Refines with the stage's configured method; `None` when the method is `none`.
    pub fn refine(&mut self, guess: &FineGuess) -> Option<FineOutcome> {
        let m = self.stage.config.method.method()?;
        Some(self.refine_with(m, guess))
    }

    /// Refines with `m`.
    pub fn refine_with(&mut self, m: Method, guess: &FineGuess) -> FineOutcome {
        self.stage.refine_one(m, &mut self.q, guess, Start::Place)
    }

    /// Refines with `m` from a tracked robot's predicted pose (`guess.coarse`): ICP from that pose only (no yaw
    /// hypotheses: its yaw is right to a fraction of a degree), accepted also at the track threshold
    /// ([`Acceptance::track_min_fitness`]) when it lands within the track gate of the start.
    pub fn refine_track(&mut self, m: Method, guess: &FineGuess) -> FineOutcome {
        self.stage.refine_one(m, &mut self.q, guess, Start::Track)
    }

    /// Refines with the global method `m` (no initial guess) against a place-recognition candidate node, which
    /// may lie up to [`FineConfig::search_max_correction_m`] from the robot. A rejected pose is checked again
    /// at the map node nearest to it, when that is another node within 5 m: ICP from the pose only, judged as a
    /// place. The candidate node may lie metres from the robot and its cloud overlap the scan only in part (the
    /// right pose 8 m from the node scored 0.56 against `fpfh+icp`'s 0.635 on `s12-vlp16-d1`); the nearest
    /// node is what ICP's calibration measured (guesses a metre off, against the nearest node), so a wrong pose
    /// passes there no more often than a wrong place does.
    pub fn refine_search(&mut self, m: Method, guess: &FineGuess) -> FineOutcome {
        let found = self.stage.refine_one(m, &mut self.q, guess, Start::Search);
        let Some(pose) = found.pose.filter(|_| !found.accepted()) else {
            return found;
        };
        let map = &self.stage.map;
        let (x, y) = (pose.translation.x, pose.translation.y);
        let node = map.nearest_node(x, y);
        let near = map
            .nodes()
            .get(node)
            .is_some_and(|n| (n.x - x).hypot(n.y - y) <= RECHECK_NODE_M);
        if node == found.node || !near {
            return found;
        }
        let at_nearest = FineGuess {
            coarse: pose,
            heading_yaw: None,
            node,
        };
        let recheck = self.refine_from(Method::Icp, &at_nearest);
        if recheck.accepted() { recheck } else { found }
    }

    /// Refines with `m`, ICP from the guess's own pose only (no yaw hypotheses), judged as a place is: for a
    /// start known to be right in yaw whose node is too far for the track gate (off the map).
    pub fn refine_from(&mut self, m: Method, guess: &FineGuess) -> FineOutcome {
        self.stage.refine_one(m, &mut self.q, guess, Start::Pose)
    }
}

/// How far a rejected search's pose may lie from the node nearest to it for the re-check there, metres (the
/// tracker's off-map distance: farther, no node's cloud covers the scan).
const RECHECK_NODE_M: f64 = super::tracker::OFF_MAP_M;

/// What a registration's guess is, which decides the ICP starts and the acceptance.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Start {
    /// A place with nothing else known (a coarse estimate, a candidate): the guess's yaw, then
    /// `icp_yaw_hypotheses` more ([`icp_start_yaws`]), judged by the place thresholds.
    Place,
    /// A tracked robot's predicted pose: its yaw only, and the track threshold within the track gate.
    Track,
    /// A pose right in yaw, not a track's: its yaw only, judged by the place thresholds.
    Pose,
    /// A place-recognition candidate for a global method: judged by the place thresholds, with
    /// `search_max_correction_m` as the distance bound.
    Search,
}

/// The fine stage, shared by every robot of a map.
pub struct FineStage {
    map: Arc<Map>,
    local: Option<Arc<MinkUNeXtDescriptor>>,
    config: FineConfig,
    pipeline: PipelineConfig,
    /// The map's beam pattern ([`beam_pattern_of`]): only a query's points on these beams are registered.
    beams: Option<BeamPattern>,
    /// The thresholds of each method, in [`Method::ALL`] order.
    acceptance: [Acceptance; 5],
    /// Shared by the stages [`FineStage::with_method`] makes: the prepared targets depend on the map, the
    /// network and the preprocessing, not on the method that asks for them.
    cache: Arc<NodeCache>,
}

/// The bounded cache of prepared node targets and its counters.
struct NodeCache {
    nodes: Mutex<Cache>,
    hits: AtomicU64,
    misses: AtomicU64,
    evictions: AtomicU64,
}

impl fmt::Debug for FineStage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("FineStage")
            .field("map", &self.map)
            .field("network", &self.local.is_some())
            .field("config", &self.config)
            .finish()
    }
}

/// Yaws closer than this to an earlier start are not tried again, radians (2°).
const SAME_YAW_RAD: f64 = 0.035;

/// The yaws ICP starts from, in order: the configured source (the heading where [`InitialGuess::Heading`] has
/// one, else the particles' yaw), the other source, then the first yaw turned by +1, −1, +2, −2, … ×
/// `icp_yaw_step_deg`, until `icp_yaw_hypotheses` further starts are listed. Yaws within 2° of an earlier one are
/// skipped.
pub fn icp_start_yaws(
    config: &FineConfig,
    particle_yaw: f64,
    heading_yaw: Option<f64>,
) -> Vec<f64> {
    let first = match (config.initial_guess, heading_yaw) {
        (InitialGuess::Heading, Some(h)) => h,
        _ => particle_yaw,
    };
    let other = match (config.initial_guess, heading_yaw) {
        (InitialGuess::Heading, _) => particle_yaw,
        (InitialGuess::Particles, h) => h.unwrap_or(particle_yaw),
    };
    let step = config.icp_yaw_step_deg.to_radians();
    let want = 1 + config.icp_yaw_hypotheses.min(MAX_YAW_HYPOTHESES);
    let fan = (1..=MAX_YAW_HYPOTHESES).flat_map(|k| {
        let d = step * k as f64;
        [first + d, first - d]
    });
    let mut yaws: Vec<f64> = Vec::with_capacity(want);
    for yaw in std::iter::once(first)
        .chain(std::iter::once(other))
        .chain(fan)
    {
        if yaws.len() == want {
            break;
        }
        let seen = yaws
            .iter()
            .any(|&y| wrap_angle(y - yaw).abs() < SAME_YAW_RAD);
        if !seen {
            yaws.push(yaw);
        }
    }
    yaws
}

fn method_index(m: Method) -> usize {
    Method::ALL.iter().position(|&x| x == m).unwrap_or(0)
}

/// Says once, at stage creation, which thresholds the configured method runs with; a warning when the map has
/// no calibration for it and nothing in the config replaces it.
fn log_acceptance(map: &Map, m: Method, a: &Acceptance) {
    match a.deciding_source(m) {
        ThresholdSource::Default => tracing::warn!(
            map = %map.path().display(),
            method = m.name(),
            min_fitness = a.min_fitness,
            min_inliers = a.min_inliers,
            "the map has no fine-stage calibration for this method (built before map format 2, or \
             without it); using the built-in thresholds. `mcl-dlf map calibrate` measures them for this map"
        ),
        source => tracing::info!(
            method = m.name(),
            min_fitness = a.min_fitness,
            min_inliers = a.min_inliers,
            track_min_fitness = a.track_min_fitness,
            ?source,
            "fine-stage acceptance thresholds"
        ),
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

fn net_features(
    net: &MinkUNeXtDescriptor,
    cloud: &PointCloud,
    layer: LocalLayer,
    what: &'static str,
) -> Result<Features, FineRejection> {
    let lf = net
        .local_features(cloud, layer.name())
        .map_err(|e| FineRejection::Error(format!("{what}: {e}")))?;
    Ok(Features::new(what, lf.coords_m, lf.features, lf.dim)?)
}

impl FineStage {
    /// A fine stage over `map`; `local` is the network for `dlf` / `dlf+icp` (refused without it).
    pub fn new(
        map: Arc<Map>,
        local: Option<Arc<MinkUNeXtDescriptor>>,
        config: FineConfig,
    ) -> Result<Self, FineError> {
        config.validate()?;
        if let Some(m) = config.method.method()
            && m.needs_network()
            && local.is_none()
        {
            return Err(FineError::NeedsNetwork { method: m.name() });
        }
        let calibration = map.meta().fine_calibration.as_ref();
        let acceptance = Method::ALL.map(|m| Acceptance::resolve(m, &config, calibration));
        let beams = beam_pattern_of(map.meta().descriptor_kind, &map.meta().weights_id);
        if let Some(b) = beams {
            tracing::info!(
                lower_deg = b.lower_deg,
                upper_deg = b.upper_deg,
                beams = b.count,
                "fine stage: the map was built for a beam pattern; queries register their points on it only"
            );
        }
        if let Some(m) = config.method.method() {
            log_acceptance(&map, m, &acceptance[method_index(m)]);
            if let Some(s) = config.search_with(local.is_some()) {
                log_acceptance(&map, s, &acceptance[method_index(s)]);
            }
        }
        Ok(Self {
            map,
            local,
            pipeline: config.pipeline(),
            beams,
            acceptance,
            config,
            cache: Arc::new(NodeCache {
                nodes: Mutex::new(Cache {
                    nodes: HashMap::new(),
                    clock: 0,
                }),
                hits: AtomicU64::new(0),
                misses: AtomicU64::new(0),
                evictions: AtomicU64::new(0),
            }),
        })
    }

    /// A stage on the same map and network with another method, sharing this one's cache of prepared targets
    /// (its counters count both): what an evaluation of several methods gives each method's localizer, so that
    /// a node's ICP targets and local features are computed once for all of them.
    pub fn with_method(&self, method: FineMethod) -> Result<Self, FineError> {
        let config = FineConfig {
            method,
            ..self.config
        };
        let mut stage = Self::new(self.map.clone(), self.local.clone(), config)?;
        stage.cache = self.cache.clone();
        Ok(stage)
    }

    /// A stage on the same map and network that accepts no ICP result, so that `icp` tries every yaw start and
    /// returns the fittest: what calibration scores (the best that any start reaches, which is what a threshold
    /// must separate).
    pub fn exhaustive(&self) -> Result<Self, FineError> {
        let config = FineConfig {
            min_fitness: Some(1.0),
            ..self.config
        };
        Self::new(self.map.clone(), self.local.clone(), config)
    }

    /// The settings.
    pub fn config(&self) -> &FineConfig {
        &self.config
    }

    /// The global method that verifies candidates after a local method's rejection
    /// ([`FineConfig::search_method`]): `None` when the configured method is global itself, when none is set,
    /// or when it needs a network the stage lacks.
    pub fn search_method(&self) -> Option<Method> {
        self.config.search_with(self.has_network())
    }

    /// The acceptance thresholds `m` runs with (config, else the map's calibration, else the defaults).
    pub fn acceptance(&self, m: Method) -> Acceptance {
        self.acceptance[method_index(m)]
    }

    /// The map.
    pub fn map(&self) -> &Map {
        &self.map
    }

    /// True when a local-feature network is available (`dlf` variants can run).
    pub fn has_network(&self) -> bool {
        self.local.is_some()
    }

    /// The cache counters.
    pub fn cache_stats(&self) -> CacheStats {
        let c = &self.cache;
        let nodes = c.nodes.lock().map_or(0, |c| c.nodes.len());
        CacheStats {
            hits: c.hits.load(Ordering::Relaxed),
            misses: c.misses.load(Ordering::Relaxed),
            evictions: c.evictions.load(Ordering::Relaxed),
            nodes,
        }
    }

    /// Refines one update with the configured method; `None` when the method is `none`.
    pub fn refine(&self, scan: &PointCloud, guess: &FineGuess) -> Option<FineOutcome> {
        let m = self.config.method.method()?;
        self.refine_many(&[m], scan, guess).pop()
    }

    /// Refines one update with each of `methods` (the query is preprocessed once), in order.
    pub fn refine_many(
        &self,
        methods: &[Method],
        scan: &PointCloud,
        guess: &FineGuess,
    ) -> Vec<FineOutcome> {
        let mut q = self.query(scan);
        methods.iter().map(|&m| q.refine_with(m, guess)).collect()
    }

    /// A query scan prepared lazily (preprocessing, normals, features) and kept across refinements, so one
    /// update can be registered against several nodes (the estimate's, then a relocalization candidate's)
    /// while computing the query side once.
    pub fn query<'a>(&'a self, scan: &'a PointCloud) -> FineQuery<'a> {
        FineQuery {
            stage: self,
            q: Query {
                scan,
                cloud: None,
                icp: None,
                fpfh: None,
                dlf: None,
            },
        }
    }

    fn refine_one(
        &self,
        m: Method,
        q: &mut Query<'_>,
        guess: &FineGuess,
        start: Start,
    ) -> FineOutcome {
        let t0 = Instant::now();
        let mut timing = FineTiming::default();
        let mut out = FineOutcome {
            method: m,
            node: guess.node,
            t_node_query: None,
            pose: None,
            fitness: 0.0,
            rmse: 0.0,
            inliers: 0,
            correspondences: 0,
            icp_starts: 0,
            rejection: None,
            timing,
        };
        match self.register(m, q, guess, start, &mut timing, &mut out.icp_starts) {
            Ok(r) => self.judge(&mut out, &r, guess, start),
            Err(e) => out.rejection = Some(e),
        }
        timing.total_ms = ms(t0);
        out.timing = timing;
        out
    }

    /// Node `node`'s cloud for scan tracking (downsampled to `voxel`, normals with `normals`), shared by every robot
    /// of the map through the stage's node cache: robots driving the same road prepare each node once. A request
    /// with another voxel than the cached one is computed and not kept.
    pub fn tracking_cloud(
        &self,
        node: usize,
        voxel: f32,
        normals: &NormalParams,
    ) -> Result<Arc<TrackCloud>, FineRejection> {
        let entry = self.entry(node)?;
        let cached = self.prepared(&entry.track, node, |c| TrackCloud::new(c, voxel, normals))?;
        if cached.voxel == voxel {
            return Ok(cached);
        }
        let cloud = self
            .map
            .node_cloud(node)
            .map_err(|e| FineRejection::Error(e.to_string()))?;
        TrackCloud::new(&cloud, voxel, normals).map(Arc::new)
    }

    /// The map pose of a node (identity for an index outside the map).
    pub fn node_pose(&self, node: usize) -> Pose {
        self.map
            .nodes()
            .get(node)
            .map_or_else(Pose::identity, |n| n.pose())
    }

    /// Accepts or rejects a registration and fills the outcome.
    fn judge(&self, out: &mut FineOutcome, r: &Registration, guess: &FineGuess, start: Start) {
        let node_pose = self.node_pose(guess.node);
        let pose = node_pose * r.transform;
        out.t_node_query = Some(r.transform);
        out.pose = Some(pose);
        out.fitness = r.fitness;
        out.rmse = r.rmse;
        out.inliers = r.inliers;
        out.correspondences = r.correspondences;
        out.rejection = self.rejection(out.method, r, guess, start);
    }

    /// Why a registration would not be accepted; `None` when it would.
    fn rejection(
        &self,
        m: Method,
        r: &Registration,
        guess: &FineGuess,
        start: Start,
    ) -> Option<FineRejection> {
        let pose = self.node_pose(guess.node) * r.transform;
        let c = &self.config;
        let a = self.acceptance(m);
        let dist = (pose.translation.vector - guess.coarse.translation.vector)
            .xy()
            .norm();
        let turn = wrap_angle(yaw_of(&pose) - yaw_of(&guess.coarse)).abs();
        let in_gate = start == Start::Track
            && dist <= c.track_gate_m
            && turn <= c.track_gate_deg.to_radians();
        let need = if in_gate {
            a.track_min_fitness
        } else {
            a.min_fitness
        };
        let max_m = if start == Start::Search {
            c.search_max_correction_m
        } else {
            c.max_correction_m
        };
        if m.uses_icp() && r.fitness < need {
            Some(FineRejection::LowFitness {
                got: r.fitness,
                need,
            })
        } else if r.inliers < a.min_inliers {
            Some(FineRejection::TooFewInliers {
                got: r.inliers,
                need: a.min_inliers,
            })
        } else if dist > max_m {
            Some(FineRejection::TooFarFromCoarse {
                distance_m: dist,
                max_m,
            })
        } else {
            None
        }
    }

    /// The initial `T_node_query`s of the `icp` variant, the configured one first
    /// ([`icp_start_yaws`] for the order).
    fn icp_starts(&self, guess: &FineGuess) -> Vec<Pose> {
        let c = &guess.coarse;
        let node = self.node_pose(guess.node);
        icp_start_yaws(&self.config, yaw_of(c), guess.heading_yaw)
            .into_iter()
            .map(|yaw| {
                let map_query = pose_from_xyz_rpy(
                    c.translation.x,
                    c.translation.y,
                    node.translation.z,
                    0.0,
                    0.0,
                    yaw,
                );
                node.inverse() * map_query
            })
            .collect()
    }

    /// ICP from each start in turn until one passes acceptance; else the fittest. `tried` counts the starts.
    fn register_icp_starts(
        &self,
        polish: &Polish<'_>,
        guess: &FineGuess,
        start: Start,
        timing: &mut FineTiming,
        tried: &mut usize,
    ) -> Result<Registration, FineRejection> {
        let mut best: Option<((bool, f64), Registration)> = None;
        let mut first_error = None;
        let mut starts = self.icp_starts(guess);
        if matches!(start, Start::Track | Start::Pose) {
            starts.truncate(1);
        }
        for t_node_query in starts {
            *tried += 1;
            let r = match register_icp(polish, &t_node_query) {
                Ok(r) => r,
                Err(e) => {
                    first_error.get_or_insert(e);
                    continue;
                }
            };
            timing.icp_ms += r.timings.icp_ms;
            let plausible = match self.rejection(Method::Icp, &r, guess, start) {
                None => return Ok(r),
                Some(FineRejection::LowFitness { .. }) => true,
                Some(_) => false,
            };
            // The fittest start, one that only lacks fitness before any that is implausible for another reason.
            let key = (plausible, r.fitness);
            if best.as_ref().is_none_or(|(k, _)| key > *k) {
                best = Some((key, r));
            }
        }
        match (best, first_error) {
            (Some((_, r)), _) => Ok(r),
            (None, Some(e)) => Err(e.into()),
            (None, None) => Err(FineRejection::Error("no ICP start".into())),
        }
    }

    fn register(
        &self,
        m: Method,
        q: &mut Query<'_>,
        guess: &FineGuess,
        start: Start,
        timing: &mut FineTiming,
        icp_starts: &mut usize,
    ) -> Result<Registration, FineRejection> {
        if m.needs_network() && self.local.is_none() {
            return Err(FineRejection::Error(format!(
                "{m} needs the local-feature network"
            )));
        }
        if q.cloud.is_none() {
            let t = Instant::now();
            let preprocess = &self.map.meta().preprocess;
            q.cloud = Some(match &self.beams {
                Some(b) => preprocess_cloud(&b.select(q.scan), preprocess),
                None => preprocess_cloud(q.scan, preprocess),
            });
            timing.preprocess_ms += ms(t);
        }
        let cloud = q
            .cloud
            .as_ref()
            .ok_or_else(|| FineRejection::Error("no query".into()))?;
        let entry = self.entry(guess.node)?;
        let icp = if m.uses_icp() {
            if q.icp.is_none() {
                let t = Instant::now();
                q.icp = Some(IcpSource::new(cloud, &self.pipeline).map_err(FineRejection::from));
                timing.preprocess_ms += ms(t);
            }
            let t = Instant::now();
            let tgt = self.prepared(&entry.icp, guess.node, |c| {
                Ok(IcpTargets::new(c, &self.pipeline)?)
            })?;
            timing.preprocess_ms += ms(t);
            Some(tgt)
        } else {
            None
        };
        let src = match (&q.icp, m.uses_icp()) {
            (Some(Ok(s)), true) => Some(s),
            (Some(Err(e)), true) => return Err(e.clone()),
            _ => None,
        };
        let polish = match (src, &icp) {
            (Some(s), Some(t)) => Some(Polish::prepared(s, t, &self.pipeline)),
            _ => None,
        };
        let (slot, target_slot) = match m {
            Method::Icp => {
                let p = polish.ok_or_else(|| FineRejection::Error("no ICP inputs".into()))?;
                return self.register_icp_starts(&p, guess, start, timing, icp_starts);
            }
            Method::Fpfh | Method::FpfhIcp => (&mut q.fpfh, &entry.fpfh),
            Method::Dlf | Method::DlfIcp => (&mut q.dlf, &entry.dlf),
        };
        let t = Instant::now();
        let dlf = m.needs_network();
        let compute = |c: &PointCloud, what: &'static str| -> Result<Features, FineRejection> {
            match (&self.local, dlf) {
                (Some(net), true) => net_features(net, c, self.config.layer, what),
                _ => Ok(fpfh_features(c, &self.pipeline)?),
            }
        };
        if slot.is_none() {
            *slot = Some(compute(cloud, "query features"));
        }
        let target = self.prepared(target_slot, guess.node, |c| compute(c, "node features"))?;
        timing.features_ms += ms(t);
        let source = match slot {
            Some(Ok(f)) => &*f,
            Some(Err(e)) => return Err(e.clone()),
            None => return Err(FineRejection::Error("no query features".into())),
        };
        let r = register_features(
            source,
            &target,
            &self.pipeline.matching,
            &self.pipeline.ransac,
            polish,
        )?;
        timing.matching_ms += r.timings.matching_ms;
        timing.ransac_ms += r.timings.ransac_ms;
        timing.icp_ms += r.timings.icp_ms;
        Ok(r)
    }

    /// The cache entry of a node (created, and the least recently used one evicted, as needed).
    fn entry(&self, node: usize) -> Result<Arc<NodeTargets>, FineRejection> {
        if node >= self.map.len() {
            return Err(FineRejection::Error(format!(
                "node {node} is not in the map ({} nodes)",
                self.map.len()
            )));
        }
        let mut c = self
            .cache
            .nodes
            .lock()
            .map_err(|_| FineRejection::Error("fine cache poisoned".into()))?;
        c.clock += 1;
        let now = c.clock;
        if let Some((e, used)) = c.nodes.get_mut(&node) {
            *used = now;
            return Ok(e.clone());
        }
        while c.nodes.len() >= self.config.cache_nodes {
            let Some(oldest) = c.nodes.iter().min_by_key(|(_, (_, u))| *u).map(|(k, _)| *k) else {
                break;
            };
            c.nodes.remove(&oldest);
            self.cache.evictions.fetch_add(1, Ordering::Relaxed);
        }
        let e = Arc::new(NodeTargets::default());
        c.nodes.insert(node, (e.clone(), now));
        Ok(e)
    }

    /// A prepared target from its slot, computing it from the node's cloud on first use.
    fn prepared<T>(
        &self,
        slot: &Prepared<T>,
        node: usize,
        make: impl FnOnce(&PointCloud) -> Result<T, FineRejection>,
    ) -> Result<Arc<T>, FineRejection> {
        if let Some(r) = slot.get() {
            self.cache.hits.fetch_add(1, Ordering::Relaxed);
            return r.clone();
        }
        self.cache.misses.fetch_add(1, Ordering::Relaxed);
        // Computed outside the slot's lock: robots run on a rayon pool and `make` runs rayon work (the network),
        // so blocking in `get_or_init` while another worker initialises the same node would deadlock the pool
        // (the waiting thread cannot run the jobs the initialising one waits for). Two robots may compute the same
        // node once each; the first value stored wins.
        let computed = self
            .map
            .node_cloud(node)
            .map_err(|e| FineRejection::Error(e.to_string()))
            .and_then(|cloud| make(&cloud).map(Arc::new));
        slot.get_or_init(|| computed).clone()
    }
}

#[cfg(test)]
mod tests;
