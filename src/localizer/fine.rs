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
use std::str::FromStr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Instant;

/// Which registration refines the coarse estimate (`none` keeps it coarse).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum FineMethod {
    /// No fine stage.
    None,
    /// A registration variant.
    Register(Method),
}

impl FineMethod {
    /// The registration variant, `None` for `none`.
    pub fn method(self) -> Option<Method> {
        match self {
            Self::None => None,
            Self::Register(m) => Some(m),
        }
    }

    /// The config / CLI name.
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Register(m) => m.name(),
        }
    }
}

impl fmt::Display for FineMethod {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for FineMethod {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s.trim().eq_ignore_ascii_case("none") {
            return Ok(Self::None);
        }
        s.parse::<Method>().map(Self::Register).map_err(|_| {
            format!("unknown fine method {s:?}; expected none, icp, dlf, dlf+icp, fpfh or fpfh+icp")
        })
    }
}

impl TryFrom<String> for FineMethod {
    type Error = String;
    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

impl From<FineMethod> for String {
    fn from(m: FineMethod) -> Self {
        m.name().to_string()
    }
}

/// Where the `icp` variant's initial yaw comes from (x and y are always the coarse estimate's).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InitialGuess {
    /// The paper: the heading between the previous and the current coarse position (corrected by the odometry's
    /// direction of travel); the particles' yaw when the robot did not move enough to tell.
    Heading,
    /// The particle filter's yaw.
    Particles,
}

/// A network layer whose output serves as local features, checked against the network's layer names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(into = "String")]
pub struct LocalLayer(&'static str);

impl<'de> serde::Deserialize<'de> for LocalLayer {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

impl LocalLayer {
    /// The layer name.
    pub fn name(self) -> &'static str {
        self.0
    }
}

impl Default for LocalLayer {
    /// `convtr5p8s2`, the layer the MCL-DLF reference hooks.
    fn default() -> Self {
        Self("convtr5p8s2")
    }
}

impl FromStr for LocalLayer {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        crate::net::minkunext::LAYERS
            .iter()
            .find(|(n, _)| *n == s.trim())
            .map(|(n, _)| Self(n))
            .filter(|l| !matches!(l.0, "descriptor" | "gem_input"))
            .ok_or_else(|| {
                format!(
                    "unknown local-feature layer {s:?} (a MinkUNeXt layer before the GeM pooling)"
                )
            })
    }
}

impl From<LocalLayer> for String {
    fn from(l: LocalLayer) -> Self {
        l.0.to_string()
    }
}

/// ICP fitness accepted when neither the config nor the map sets one. On the simulator's HDL-32E scans a true
/// place scores 0.61–0.74 and a wrong one 30–90 m away 0.27–0.49; a sparser sensor scores lower at its true
/// place, which is why maps calibrate their own (`map::acceptance`).
pub const DEFAULT_MIN_FITNESS: f64 = 0.5;
/// Fewest last-stage inliers accepted when neither the config nor the map sets more.
pub const DEFAULT_MIN_INLIERS: usize = 20;
/// ICP fitness accepted from a tracked robot's predicted pose, within the track gate, when neither the config
/// nor the map sets one (scan tracking's default).
pub const DEFAULT_TRACK_MIN_FITNESS: f64 = 0.3;

/// Where a fine acceptance threshold came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ThresholdSource {
    /// `[localizer.fine]` set it.
    Config,
    /// The map's calibration for the method.
    Map,
    /// Neither: the built-in default.
    Default,
}

/// The acceptance thresholds one method runs with.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Acceptance {
    /// Least last-stage ICP fitness (methods ending with ICP).
    pub min_fitness: f64,
    /// Where `min_fitness` came from.
    pub fitness_source: ThresholdSource,
    /// Fewest last-stage inliers.
    pub min_inliers: usize,
    /// Where `min_inliers` came from.
    pub inliers_source: ThresholdSource,
    /// Least ICP fitness of a registration from a tracked robot's predicted pose that stays within the track
    /// gate (at most `min_fitness`).
    pub track_min_fitness: f64,
    /// Where `track_min_fitness` came from.
    pub track_source: ThresholdSource,
}

impl Acceptance {
    /// The thresholds of `method`: the config's where set, else the map's calibration, else the defaults.
    pub fn resolve(
        method: Method,
        config: &FineConfig,
        calibration: Option<&crate::map::acceptance::FineCalibration>,
    ) -> Self {
        let cal = calibration.and_then(|c| c.method(method.name()));
        let (min_fitness, fitness_source) =
            match (config.min_fitness, cal.and_then(|c| c.min_fitness)) {
                (Some(f), _) => (f, ThresholdSource::Config),
                (None, Some(f)) if method.uses_icp() => (f, ThresholdSource::Map),
                _ => (DEFAULT_MIN_FITNESS, ThresholdSource::Default),
            };
        let (min_inliers, inliers_source) =
            match (config.min_inliers, cal.and_then(|c| c.min_inliers)) {
                (Some(n), _) => (n, ThresholdSource::Config),
                (None, Some(n)) if !method.uses_icp() => {
                    (n.max(DEFAULT_MIN_INLIERS), ThresholdSource::Map)
                }
                _ => (DEFAULT_MIN_INLIERS, ThresholdSource::Default),
            };
        let wrong_quantile = cal
            .filter(|_| method.uses_icp())
            .and_then(|c| c.track_min_fitness());
        let (track, track_source) = match (config.track_min_fitness, wrong_quantile) {
            (Some(f), _) => (f, ThresholdSource::Config),
            (None, Some(f)) => (f, ThresholdSource::Map),
            _ => (DEFAULT_TRACK_MIN_FITNESS, ThresholdSource::Default),
        };
        Self {
            min_fitness,
            fitness_source,
            min_inliers,
            inliers_source,
            track_min_fitness: track.min(min_fitness),
            track_source,
        }
    }

    /// The source of the threshold that decides for `method` (fitness with ICP, inliers without).
    pub fn deciding_source(&self, method: Method) -> ThresholdSource {
        if method.uses_icp() {
            self.fitness_source
        } else {
            self.inliers_source
        }
    }
}

/// Most ICP yaw hypotheses per update ([`FineConfig::icp_yaw_hypotheses`]).
pub const MAX_YAW_HYPOTHESES: usize = 16;

/// Yaws closer than this to an earlier start are not tried again, radians (2°).
const SAME_YAW_RAD: f64 = 0.035;

/// Fine-stage settings (`[localizer.fine]`); every field has a default.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FineConfig {
    /// `none`, `icp`, `dlf`, `dlf+icp`, `fpfh` or `fpfh+icp`.
    pub method: FineMethod,
    /// ICP voxel size, metres (features use 1.5 × this).
    pub voxel: f32,
    /// ICP maximum correspondence distance of the fine stage, metres.
    pub icp_max_correspondence_m: f64,
    /// RANSAC inlier threshold, metres; unset: 1.5 × the feature voxel.
    pub ransac_threshold_m: Option<f64>,
    /// RANSAC hypothesis limit (adaptive stopping usually ends far earlier).
    pub ransac_iterations: usize,
    /// RANSAC seed.
    pub ransac_seed: u64,
    /// Initial yaw of the `icp` variant.
    pub initial_guess: InitialGuess,
    /// Further ICP starts tried when the first one is rejected (`icp` only): the other yaw source (particles or
    /// heading) where it differs, then the first yaw turned by ±1, ±2, … × `icp_yaw_step_deg`, this many in all.
    /// The first start that passes acceptance wins, else the fittest. 0: the first start only.
    pub icp_yaw_hypotheses: usize,
    /// Step between the yaw hypotheses, degrees.
    pub icp_yaw_step_deg: f64,
    /// Network layer of the deep local features (`dlf`, `dlf+icp`).
    pub layer: LocalLayer,
    /// Fewest ICP inliers / source points accepted (methods ending with ICP). Unset (the default): the map's
    /// calibrated threshold for the method (`map info` prints it), else [`DEFAULT_MIN_FITNESS`] with a warning.
    /// Setting it overrides the map.
    pub min_fitness: Option<f64>,
    /// Fewest inliers of the last stage accepted. Unset: the map's calibrated count for the feature methods
    /// without ICP (`dlf`, `fpfh`), else [`DEFAULT_MIN_INLIERS`]; never below that default.
    pub min_inliers: Option<usize>,
    /// A fine pose farther than this from the coarse one is rejected, metres.
    pub max_correction_m: f64,
    /// Least ICP fitness of a registration from a tracked robot's predicted pose (its last accepted fix moved
    /// by odometry, or its scan-tracked pose) that lands within `track_gate_m` and `track_gate_deg` of it.
    /// Unset (the default): the 90 % quantile of the map's wrong ICP registrations, else 0.3; never above the
    /// place threshold `min_fitness`. A changed season scores lower at the right place than the map's own drives
    /// (June scans against a winter map: 0.35-0.45 where the map's threshold is 0.56), and the track is the
    /// evidence that the place threshold, measured on look-alikes with nothing known, cannot use.
    pub track_min_fitness: Option<f64>,
    /// The track gate's distance: how far such a registration may move the predicted pose, metres.
    pub track_gate_m: f64,
    /// The track gate's yaw: how far such a registration may turn the predicted pose, degrees.
    pub track_gate_deg: f64,
    /// The global method (no initial guess: `fpfh`, `fpfh+icp`, `dlf`, `dlf+icp`) that also verifies a
    /// relocalization candidate of a robot without a track when the configured method is local (`icp`) and ICP
    /// from the candidate node's pose was rejected; `none`: ICP only. Place recognition finds the right place to
    /// within its radius (10 m), from where ICP does not converge.
    pub search_method: FineMethod,
    /// How far from the candidate node the search method's pose may lie, metres: place recognition's radius (a
    /// match within 10 m is the right place), where `max_correction_m` bounds a correction of the estimate.
    pub search_max_correction_m: f64,
    /// Refine only updates whose status is `tracking` (default: every update after initialisation).
    pub only_when_tracking: bool,
    /// Map nodes whose prepared targets are cached.
    pub cache_nodes: usize,
    /// Feature matching uses at most this many points of the scan, spread evenly, against every point of the
    /// node (0 = all). The product grows with scan × node points × dim (what the 192-d `paper` features need),
    /// but fewer matches mean fewer RANSAC inliers: 2500 halved the `dlf` acceptance on the demo world
    /// (26 → 13 %) and cost `dlf+icp` 5 points (59 → 54 %), so the default matches everything.
    pub max_match_points: usize,
}

impl Default for FineConfig {
    fn default() -> Self {
        let p = PipelineConfig::default();
        Self {
            method: FineMethod::Register(Method::DlfIcp),
            voxel: p.icp_voxel,
            icp_max_correspondence_m: p.icp.max_correspondence_distance,
            ransac_threshold_m: None,
            ransac_iterations: p.ransac.max_iterations,
            ransac_seed: 0,
            initial_guess: InitialGuess::Heading,
            icp_yaw_hypotheses: 4,
            icp_yaw_step_deg: 20.0,
            layer: LocalLayer::default(),
            min_fitness: None,
            min_inliers: None,
            max_correction_m: 5.0,
            track_min_fitness: None,
            track_gate_m: 0.3,
            track_gate_deg: 3.0,
            search_method: FineMethod::Register(Method::FpfhIcp),
            search_max_correction_m: 10.0,
            only_when_tracking: false,
            cache_nodes: 64,
            max_match_points: 0,
        }
    }
}

impl FineConfig {
    /// The registration pipeline these settings describe.
    pub fn pipeline(&self) -> PipelineConfig {
        let mut p = PipelineConfig::for_voxel(self.voxel);
        p.icp.max_correspondence_distance = self.icp_max_correspondence_m;
        if let Some(t) = self.ransac_threshold_m {
            p.ransac.inlier_threshold = t;
        }
        p.ransac.max_iterations = self.ransac_iterations;
        p.ransac.seed = self.ransac_seed;
        p.matching.max_points = self.max_match_points;
        p
    }

    /// The search method these settings run with, given whether a network is available (see
    /// [`FineStage::search_method`]).
    fn search_with(&self, has_network: bool) -> Option<Method> {
        let configured = self.method.method()?;
        self.search_method
            .method()
            .filter(|m| !configured.is_global() && (!m.needs_network() || has_network))
    }

    /// Checks the ranges of the settings; the error names the key.
    pub fn validate(&self) -> Result<(), FineError> {
        let bad =
            |name: &'static str, reason: String| Err(FineError::InvalidConfig { name, reason });
        if !(self.voxel.is_finite() && self.voxel > 0.0) {
            return bad("voxel", format!("{} is not a positive size", self.voxel));
        }
        if !(self.icp_max_correspondence_m.is_finite() && self.icp_max_correspondence_m > 0.0) {
            return bad(
                "icp_max_correspondence_m",
                format!(
                    "{} is not a positive distance",
                    self.icp_max_correspondence_m
                ),
            );
        }
        if let Some(t) = self.ransac_threshold_m
            && !(t.is_finite() && t > 0.0)
        {
            return bad(
                "ransac_threshold_m",
                format!("{t} is not a positive distance"),
            );
        }
        if self.ransac_iterations == 0 {
            return bad("ransac_iterations", "must be at least 1".into());
        }
        if let Some(f) = self.min_fitness
            && !(0.0..=1.0).contains(&f)
        {
            return bad("min_fitness", format!("{f} is not in [0, 1]"));
        }
        if let Some(f) = self.track_min_fitness
            && !(0.0..=1.0).contains(&f)
        {
            return bad("track_min_fitness", format!("{f} is not in [0, 1]"));
        }
        if !(self.track_gate_m.is_finite() && self.track_gate_m >= 0.0) {
            return bad(
                "track_gate_m",
                format!("{} is not a distance ≥ 0", self.track_gate_m),
            );
        }
        if !(0.0..=180.0).contains(&self.track_gate_deg) {
            return bad(
                "track_gate_deg",
                format!("{} is not in [0, 180]", self.track_gate_deg),
            );
        }
        if self.search_method.method().is_some_and(|m| !m.is_global()) {
            return bad(
                "search_method",
                format!(
                    "{} needs an initial guess; give fpfh, fpfh+icp, dlf, dlf+icp or none",
                    self.search_method
                ),
            );
        }
        if self.search_max_correction_m.is_nan() || self.search_max_correction_m <= 0.0 {
            return bad(
                "search_max_correction_m",
                format!("{} is not positive", self.search_max_correction_m),
            );
        }
        if self.max_correction_m.is_nan() || self.max_correction_m <= 0.0 {
            return bad(
                "max_correction_m",
                format!("{} is not positive", self.max_correction_m),
            );
        }
        if self.cache_nodes == 0 {
            return bad("cache_nodes", "must be at least 1".into());
        }
        if self.icp_yaw_hypotheses > MAX_YAW_HYPOTHESES {
            return bad(
                "icp_yaw_hypotheses",
                format!(
                    "{} is more than {MAX_YAW_HYPOTHESES}",
                    self.icp_yaw_hypotheses
                ),
            );
        }
        if !(self.icp_yaw_step_deg > 0.0 && self.icp_yaw_step_deg <= 90.0) {
            return bad(
                "icp_yaw_step_deg",
                format!("{} is not in (0, 90]", self.icp_yaw_step_deg),
            );
        }
        Ok(())
    }
}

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
mod tests {
    use super::*;
    use crate::map::format::write_map;
    use crate::map::{MapData, MapMeta, MapNode, Preprocess, encode_cloud};
    use crate::net::descriptor::DescriptorKind;
    use nalgebra::Point3;

    /// A structured scene seen from the origin: a 30 m × 20 m room (walls 4 m high), pillars and boxes.
    pub(crate) fn scene() -> PointCloud {
        let mut pts = Vec::new();
        let mut add = |x: f64, y: f64, z: f64| pts.push(Point3::new(x as f32, y as f32, z as f32));
        for i in 0..=150 {
            let t = i as f64 * 0.2;
            for k in 0..=10 {
                let z = k as f64 * 0.4 - 1.0;
                add(t - 12.0, -8.0, z);
                add(t - 12.0, 12.0, z);
            }
        }
        for i in 0..=100 {
            let t = i as f64 * 0.2;
            for k in 0..=10 {
                let z = k as f64 * 0.4 - 1.0;
                add(-12.0, t - 8.0, z);
                add(18.0, t - 8.0, z);
            }
        }
        for (cx, cy, r) in [
            (4.0, 3.0, 0.5),
            (-6.0, -3.0, 0.8),
            (10.0, -5.0, 0.3),
            (-3.0, 7.0, 0.6),
        ] {
            for a in 0..40 {
                let a = a as f64 * std::f64::consts::TAU / 40.0;
                for k in 0..15 {
                    add(cx + r * a.cos(), cy + r * a.sin(), k as f64 * 0.25 - 1.0);
                }
            }
        }
        // A box 2 × 1 × 1.5 m with its faces sampled.
        for i in 0..=20 {
            for j in 0..=15 {
                let (u, v) = (i as f64 * 0.1, j as f64 * 0.1);
                add(7.0 + u, 6.0, v - 1.0);
                add(7.0 + u, 7.0, v - 1.0);
                add(7.0, 6.0 + (u / 2.0), v - 1.0);
                add(9.0, 6.0 + (u / 2.0), v - 1.0);
            }
        }
        PointCloud::from_points(pts)
    }

    /// A one-node map whose node sits at `node_pose` and stores `cloud`; no ground removal.
    pub(crate) fn one_node_map(
        dir: &std::path::Path,
        node: MapNode,
        cloud: &PointCloud,
    ) -> Arc<Map> {
        nodes_map(dir, &[(node, cloud.clone())])
    }

    /// A map of these nodes, each with its cloud (in its own frame), one drive.
    fn nodes_map(dir: &std::path::Path, nodes: &[(MapNode, PointCloud)]) -> Arc<Map> {
        let mut cloud_points = Vec::new();
        let mut cloud_offsets = vec![0];
        for (_, cloud) in nodes {
            let (cm, _) = encode_cloud(cloud);
            cloud_points.extend(cm);
            cloud_offsets.push((cloud_points.len() / 3) as u64);
        }
        let data = MapData {
            meta: MapMeta {
                weights_id: "test".into(),
                descriptor_kind: DescriptorKind::Scancontext,
                spacing: 1.0,
                preprocess: Preprocess {
                    ground_threshold: 0.0,
                    ..Preprocess::default()
                },
                drives: vec!["d".into()],
                fine_calibration: None,
            },
            nodes: nodes.iter().map(|(n, _)| *n).collect(),
            descriptor_dim: 2,
            descriptors: nodes.iter().flat_map(|_| [0.0, 1.0]).collect(),
            cloud_offsets,
            cloud_points,
        };
        let path = dir.join("nodes.map.safetensors");
        write_map(&path, &data).expect("write map");
        Arc::new(Map::open(&path).expect("open map"))
    }

    fn node() -> MapNode {
        MapNode {
            x: 40.0,
            y: -15.0,
            z: 0.5,
            yaw: 0.6,
            roll: 0.0,
            pitch: 0.0,
            drive: 0,
            stamp_ns: 0,
        }
    }

    #[test]
    fn fine_pose_is_map_node_times_node_query() {
        let dir = tempfile::tempdir().expect("tmp");
        let node = node();
        let map = one_node_map(dir.path(), node, &scene());
        // The query robot stands 1.2 m ahead and 0.7 m left of the node, turned by 12°, slightly tilted.
        let t_node_query = pose_from_xyz_rpy(1.2, 0.7, 0.05, 0.01, -0.005, 12f64.to_radians());
        let query = scene().transformed(&t_node_query.inverse());
        let truth = node.pose() * t_node_query;
        // Coarse: 1 m off and 8° off in yaw.
        let coarse = pose_from_xyz_rpy(
            truth.translation.x + 0.8,
            truth.translation.y - 0.6,
            0.0,
            0.0,
            0.0,
            yaw_of(&truth) - 8f64.to_radians(),
        );
        for method in [Method::Icp, Method::FpfhIcp, Method::Fpfh] {
            let cfg = FineConfig {
                method: FineMethod::Register(method),
                initial_guess: InitialGuess::Particles,
                ..FineConfig::default()
            };
            let stage = FineStage::new(map.clone(), None, cfg).expect("stage");
            let guess = FineGuess {
                coarse,
                heading_yaw: None,
                node: 0,
            };
            let o = stage.refine(&query, &guess).expect("a method");
            assert!(o.accepted(), "{method}: {:?}", o.rejection);
            let pose = o.pose.expect("pose");
            let e = pose.inverse() * truth;
            let (tol_m, tol_deg) = if method == Method::Fpfh {
                (0.2, 2.0)
            } else {
                (0.02, 0.2)
            };
            assert!(
                e.translation.vector.norm() < tol_m && e.rotation.angle().to_degrees() < tol_deg,
                "{method}: {} m / {}°",
                e.translation.vector.norm(),
                e.rotation.angle().to_degrees()
            );
            // T_node_query is what registration returned; composing it with the node's pose gives the fix.
            let tnq = o.t_node_query.expect("t_node_query");
            assert!(
                ((node.pose() * tnq).translation.vector - pose.translation.vector).norm() < 1e-9
            );
            // A second call hits the cache.
            let before = stage.cache_stats();
            stage.refine(&query, &guess).expect("again");
            let after = stage.cache_stats();
            assert!(
                after.hits > before.hits && after.misses == before.misses,
                "{after:?}"
            );
        }
    }

    #[test]
    fn icp_start_yaws_list_the_other_source_then_a_fan_without_repeats() {
        let deg = f64::to_radians;
        let cfg = FineConfig::default(); // heading first, 4 hypotheses 20° apart
        let yaws = icp_start_yaws(&cfg, deg(10.0), Some(deg(40.0)));
        let want = [40.0, 10.0, 60.0, 20.0, 80.0];
        assert_eq!(yaws.len(), want.len(), "{yaws:?}");
        for (y, w) in yaws.iter().zip(want) {
            assert!((y.to_degrees() - w).abs() < 1e-9, "{yaws:?}");
        }
        // The particles' yaw equal to the heading (within 2°) is not tried twice; the fan fills in.
        let yaws = icp_start_yaws(&cfg, deg(41.0), Some(deg(40.0)));
        let got: Vec<f64> = yaws.iter().map(|y| y.to_degrees().round()).collect();
        assert_eq!(got, [40.0, 60.0, 20.0, 80.0, 0.0]);
        // Particles first; no heading: the fan around the particles' yaw. Zero hypotheses: one start.
        let p = FineConfig {
            initial_guess: InitialGuess::Particles,
            icp_yaw_hypotheses: 2,
            icp_yaw_step_deg: 30.0,
            ..cfg
        };
        let got: Vec<f64> = icp_start_yaws(&p, deg(-170.0), None)
            .iter()
            .map(|y| wrap_angle(*y).to_degrees().round())
            .collect();
        assert_eq!(got, [-170.0, -140.0, 160.0]);
        let one = FineConfig {
            icp_yaw_hypotheses: 0,
            ..cfg
        };
        assert_eq!(icp_start_yaws(&one, 0.3, Some(1.0)), [1.0]);
    }

    #[test]
    fn icp_from_a_bad_yaw_is_rescued_by_the_yaw_hypotheses() {
        let dir = tempfile::tempdir().expect("tmp");
        let node = node();
        let map = one_node_map(dir.path(), node, &scene());
        let t_node_query = pose_from_xyz_rpy(1.0, -0.5, 0.0, 0.0, 0.0, 5f64.to_radians());
        let query = scene().transformed(&t_node_query.inverse());
        let truth = node.pose() * t_node_query;
        // The coarse yaw is 45° off; the position is 0.5 m off.
        let coarse = pose_from_xyz_rpy(
            truth.translation.x + 0.4,
            truth.translation.y + 0.3,
            0.0,
            0.0,
            0.0,
            yaw_of(&truth) + 45f64.to_radians(),
        );
        let guess = FineGuess {
            coarse,
            heading_yaw: None,
            node: 0,
        };
        let stage = |hypotheses: usize| {
            let cfg = FineConfig {
                method: FineMethod::Register(Method::Icp),
                initial_guess: InitialGuess::Particles,
                icp_yaw_hypotheses: hypotheses,
                ..FineConfig::default()
            };
            FineStage::new(map.clone(), None, cfg).expect("stage")
        };
        let error = |o: &FineOutcome| {
            let e = o.pose.expect("pose").inverse() * truth;
            (e.translation.vector.norm(), e.rotation.angle().to_degrees())
        };
        // One start: ICP falls into a wrong minimum, which acceptance must not pass as a right pose.
        // (ICP may also give up: no pose.)
        let single = stage(0).refine(&query, &guess).expect("icp");
        assert_eq!(single.icp_starts, 1);
        assert!(
            !single.accepted(),
            "accepted from 45° off: {:?}",
            single.pose.map(|_| error(&single))
        );
        if single.pose.is_some() {
            let (m, d) = error(&single);
            assert!(m > 0.3 || d > 3.0, "one start converged: {m} m / {d}°");
        }
        // The default hypotheses (±20°, ±40°): the −40° start lies 5° from the truth and wins.
        let multi = stage(4).refine(&query, &guess).expect("icp");
        assert!(multi.accepted(), "{:?}", multi.rejection);
        assert!(
            multi.icp_starts > 1 && multi.icp_starts <= 5,
            "{}",
            multi.icp_starts
        );
        let (m, d) = error(&multi);
        assert!(m < 0.02 && d < 0.2, "{m} m / {d}°");
    }

    /// The scene as the map saw it before it changed: its half with y > 2 m (a wall, a pillar and the box) was
    /// not there, so that a query of the whole scene finds correspondences for about half its points.
    fn scene_before_the_change() -> PointCloud {
        PointCloud::from_points(scene().points.into_iter().filter(|p| p.y < 2.0).collect())
    }

    #[test]
    fn a_track_accepts_a_changed_scene_within_its_gate_that_a_place_refuses() {
        let dir = tempfile::tempdir().expect("tmp");
        let node = node();
        let map = one_node_map(dir.path(), node, &scene_before_the_change());
        let t_node_query = pose_from_xyz_rpy(0.6, -0.4, 0.0, 0.0, 0.0, 5f64.to_radians());
        let query = scene().transformed(&t_node_query.inverse());
        let truth = node.pose() * t_node_query;
        let off = |dx: f64, dyaw_deg: f64| FineGuess {
            coarse: pose_from_xyz_rpy(
                truth.translation.x + dx,
                truth.translation.y,
                0.0,
                0.0,
                0.0,
                yaw_of(&truth) + dyaw_deg.to_radians(),
            ),
            heading_yaw: None,
            node: 0,
        };
        let error_m = |o: &FineOutcome| {
            (o.pose.expect("pose").inverse() * truth)
                .translation
                .vector
                .norm()
        };
        // The fitness at the right pose, measured: the changed half of the scene has no correspondence.
        let probe = FineStage::new(
            map.clone(),
            None,
            FineConfig {
                method: FineMethod::Register(Method::Icp),
                min_fitness: Some(0.0),
                ..FineConfig::default()
            },
        )
        .expect("stage");
        let f = probe
            .query(&query)
            .refine_track(Method::Icp, &off(0.1, 1.0))
            .fitness;
        assert!((0.3..0.7).contains(&f), "fitness at the right pose {f}");
        // A place threshold above it, a track threshold below it.
        let cfg = FineConfig {
            method: FineMethod::Register(Method::Icp),
            min_fitness: Some(f + 0.1),
            track_min_fitness: Some(f - 0.1),
            ..FineConfig::default()
        };
        let stage = FineStage::new(map.clone(), None, cfg).expect("stage");
        let mut q = stage.query(&query);
        let place = q.refine_with(Method::Icp, &off(0.1, 1.0));
        assert!(
            matches!(place.rejection, Some(FineRejection::LowFitness { .. })),
            "{:?}",
            place.rejection
        );
        let track = q.refine_track(Method::Icp, &off(0.1, 1.0));
        assert!(track.accepted(), "{:?}", track.rejection);
        assert_eq!(track.icp_starts, 1);
        assert!(error_m(&track) < 0.02, "{} m", error_m(&track));
        // A prediction 0.8 m off: ICP converges to the same right pose, but moves it beyond the 0.3 m gate, so
        // the place threshold decides, and refuses it.
        let far = q.refine_track(Method::Icp, &off(0.8, 0.0));
        assert!(error_m(&far) < 0.05, "{} m", error_m(&far));
        assert!(
            matches!(far.rejection, Some(FineRejection::LowFitness { need, .. }) if need > f),
            "{:?}",
            far.rejection
        );
        // And a prediction turned 6°, beyond the 3° gate: ICP turns it back to the right pose, and the place
        // threshold refuses it.
        let turned = q.refine_track(Method::Icp, &off(0.0, 6.0));
        assert!(error_m(&turned) < 0.05, "{} m", error_m(&turned));
        assert!(!turned.accepted(), "turned 6° back, accepted as a track");
    }

    #[test]
    fn the_track_threshold_comes_from_the_maps_wrong_registrations_and_never_exceeds_the_place_one()
    {
        let right = [0.8, 0.85, 0.9, 0.7];
        let wrong: Vec<f32> = (0..100).map(|i| 0.1 + i as f32 * 0.004).collect();
        let cal = crate::map::acceptance::icp_example(&right, &wrong);
        let icp = FineConfig {
            method: FineMethod::Register(Method::Icp),
            ..FineConfig::default()
        };
        let a = Acceptance::resolve(Method::Icp, &icp, Some(&cal));
        assert_eq!(a.track_source, ThresholdSource::Map);
        // The 90 % quantile of 0.100, 0.104, … 0.496 (nearest rank: the 90th of 100).
        assert!(
            (a.track_min_fitness - 0.456).abs() < 1e-3,
            "{}",
            a.track_min_fitness
        );
        assert!(a.min_fitness > 0.49 && a.track_min_fitness < a.min_fitness);
        // No calibration: the default; a config value wins; never above the place threshold.
        let none = Acceptance::resolve(Method::Icp, &icp, None);
        assert_eq!(
            (none.track_min_fitness, none.track_source),
            (DEFAULT_TRACK_MIN_FITNESS, ThresholdSource::Default)
        );
        let set = FineConfig {
            track_min_fitness: Some(0.2),
            ..icp
        };
        let a = Acceptance::resolve(Method::Icp, &set, Some(&cal));
        assert_eq!(
            (a.track_min_fitness, a.track_source),
            (0.2, ThresholdSource::Config)
        );
        let low_place = FineConfig {
            min_fitness: Some(0.25),
            ..icp
        };
        assert_eq!(
            Acceptance::resolve(Method::Icp, &low_place, Some(&cal)).track_min_fitness,
            0.25
        );
        for (bad, key) in [
            (
                FineConfig {
                    track_min_fitness: Some(1.5),
                    ..icp
                },
                "track_min_fitness",
            ),
            (
                FineConfig {
                    track_gate_m: -1.0,
                    ..icp
                },
                "track_gate_m",
            ),
            (
                FineConfig {
                    track_gate_deg: f64::NAN,
                    ..icp
                },
                "track_gate_deg",
            ),
        ] {
            assert!(
                matches!(bad.validate(), Err(FineError::InvalidConfig { name, .. }) if name == key),
                "{key}"
            );
        }
    }

    #[test]
    fn a_search_pose_that_its_candidate_node_only_partly_covers_is_accepted_at_the_node_nearest_to_it()
     {
        // Two nodes of a drive 6 m apart: the second keeps the whole room, the first only its part with y < 3
        // (what a scan 6 m back sees of it). The robot stands 0.4 m from the second; place recognition's
        // candidate is the first.
        let dir = tempfile::tempdir().expect("tmp");
        let shift = |x: f64| pose_from_xyz_rpy(x, 0.0, 0.0, 0.0, 0.0, 0.0);
        let room = scene();
        let near_end: Vec<usize> = (0..room.points.len())
            .filter(|&i| room.points[i].y < 3.0)
            .collect();
        let at = |x: f64| MapNode {
            x,
            y: 0.0,
            z: 0.0,
            yaw: 0.0,
            ..node()
        };
        let map = nodes_map(
            dir.path(),
            &[
                (at(-6.0), room.select(&near_end).transformed(&shift(6.0))),
                (at(0.0), room.clone()),
            ],
        );
        let t_map_query = pose_from_xyz_rpy(0.3, 0.25, 0.0, 0.0, 0.0, 4f64.to_radians());
        let query = room.transformed(&t_map_query.inverse());
        let guess = FineGuess {
            coarse: at(-6.0).pose(),
            heading_yaw: None,
            node: 0,
        };
        let stage_with = |min_fitness| {
            let cfg = FineConfig {
                method: FineMethod::Register(Method::Icp),
                min_fitness: Some(min_fitness),
                ..FineConfig::default()
            };
            FineStage::new(map.clone(), None, cfg).expect("stage")
        };
        let off = |o: &FineOutcome| {
            o.pose.map_or(f64::INFINITY, |p| {
                (p.inverse() * t_map_query).translation.vector.norm()
            })
        };
        // The fitness the search reaches against the candidate node (accepted at any), and ICP's from its pose
        // at the nearest node.
        let probe = stage_with(0.0);
        let mut q = probe.query(&query);
        let at_candidate = q.refine_search(Method::FpfhIcp, &guess);
        assert_eq!(at_candidate.node, 0, "{:?}", at_candidate.rejection);
        assert!(
            off(&at_candidate) < 0.1,
            "the search finds the pose: {} m",
            off(&at_candidate)
        );
        let from_pose = FineGuess {
            coarse: at_candidate.pose.expect("a pose"),
            heading_yaw: None,
            node: 1,
        };
        let at_nearest = q.refine_from(Method::Icp, &from_pose);
        assert!(
            at_nearest.fitness > at_candidate.fitness + 0.15,
            "the nearest node covers the scan better: {} against {}",
            at_nearest.fitness,
            at_candidate.fitness
        );
        // With a threshold between the two the search is refused at its candidate, and accepted at the nearest
        // node by the re-check, to centimetres.
        let stage = stage_with((at_candidate.fitness + at_nearest.fitness) / 2.0);
        let searched = stage.query(&query).refine_search(Method::FpfhIcp, &guess);
        assert!(searched.accepted(), "{:?}", searched.rejection);
        assert_eq!((searched.method, searched.node), (Method::Icp, 1));
        assert!(off(&searched) < 0.05, "{} m", off(&searched));
        // A search accepted at its candidate is the outcome itself: the node nearest to the robot's pose.
        let direct = stage.query(&query).refine_search(
            Method::FpfhIcp,
            &FineGuess {
                node: 1,
                coarse: at(0.0).pose(),
                ..guess
            },
        );
        assert!(direct.accepted(), "{:?}", direct.rejection);
        assert_eq!((direct.method, direct.node), (Method::FpfhIcp, 1));
    }

    #[test]
    fn a_candidate_metres_from_its_node_is_verified_by_the_search_method_where_icp_fails() {
        let dir = tempfile::tempdir().expect("tmp");
        let node = node();
        let map = one_node_map(dir.path(), node, &scene());
        // The robot stands 7 m along the room from the node, turned by 30°: what place recognition's best match
        // is from the truth at a drive's start.
        let t_node_query = pose_from_xyz_rpy(7.0, 1.5, 0.0, 0.0, 0.0, 30f64.to_radians());
        let query = scene().transformed(&t_node_query.inverse());
        let truth = node.pose() * t_node_query;
        let guess = FineGuess {
            coarse: node.pose(),
            heading_yaw: None,
            node: 0,
        };
        let icp = FineConfig {
            method: FineMethod::Register(Method::Icp),
            min_fitness: Some(0.5),
            ..FineConfig::default()
        };
        let stage = FineStage::new(map.clone(), None, icp).expect("stage");
        assert_eq!(stage.search_method(), Some(Method::FpfhIcp));
        let mut q = stage.query(&query);
        let local = q.refine(&guess).expect("icp");
        let off = |o: &FineOutcome| {
            o.pose.map_or(f64::INFINITY, |p| {
                (p.inverse() * truth).translation.vector.norm()
            })
        };
        assert!(
            !local.accepted(),
            "ICP accepted from 7 m off ({} m from the truth): the test proves nothing",
            off(&local)
        );
        // As a correction of an estimate, 7 m is beyond max_correction_m (5 m); as a search, within 10 m.
        let as_estimate = q.refine_with(Method::FpfhIcp, &guess);
        assert!(
            matches!(
                as_estimate.rejection,
                Some(FineRejection::TooFarFromCoarse { .. })
            ),
            "{:?}",
            as_estimate.rejection
        );
        let global = q.refine_search(Method::FpfhIcp, &guess);
        assert!(global.accepted(), "{:?}", global.rejection);
        assert!(off(&global) < 0.05, "{} m", off(&global));
        // Not for a global configured method, not with `none`, and a local search method is refused.
        let dlf = FineStage::new(
            map.clone(),
            None,
            FineConfig {
                method: FineMethod::Register(Method::Fpfh),
                ..icp
            },
        )
        .expect("stage");
        assert_eq!(dlf.search_method(), None);
        let none = FineStage::new(
            map.clone(),
            None,
            FineConfig {
                search_method: FineMethod::None,
                ..icp
            },
        )
        .expect("stage");
        assert_eq!(none.search_method(), None);
        let needs_net = FineStage::new(
            map,
            None,
            FineConfig {
                search_method: FineMethod::Register(Method::DlfIcp),
                ..icp
            },
        )
        .expect("stage");
        assert_eq!(needs_net.search_method(), None, "no network: no dlf search");
        assert!(matches!(
            FineConfig {
                search_method: FineMethod::Register(Method::Icp),
                ..icp
            }
            .validate(),
            Err(FineError::InvalidConfig {
                name: "search_method",
                ..
            })
        ));
    }

    #[test]
    fn rejections_and_config_errors() {
        let dir = tempfile::tempdir().expect("tmp");
        let map = one_node_map(dir.path(), node(), &scene());
        assert!(matches!(
            FineStage::new(map.clone(), None, FineConfig::default()),
            Err(FineError::NeedsNetwork { method: "dlf+icp" })
        ));
        assert!(matches!(
            FineStage::new(
                map.clone(),
                None,
                FineConfig {
                    voxel: -1.0,
                    method: FineMethod::Register(Method::Icp),
                    ..FineConfig::default()
                }
            ),
            Err(FineError::InvalidConfig { name: "voxel", .. })
        ));
        let icp = FineConfig {
            method: FineMethod::Register(Method::Icp),
            initial_guess: InitialGuess::Particles,
            max_correction_m: 0.5,
            ..FineConfig::default()
        };
        let stage = FineStage::new(map.clone(), None, icp).expect("stage");
        let truth = node().pose();
        // The coarse estimate is 0.8 m off: ICP recovers the truth, which is farther than 0.5 m from it.
        let coarse = pose_from_xyz_rpy(
            truth.translation.x + 0.8,
            truth.translation.y,
            0.0,
            0.0,
            0.0,
            yaw_of(&truth),
        );
        let g = FineGuess {
            coarse,
            heading_yaw: None,
            node: 0,
        };
        let o = stage.refine(&scene(), &g).expect("outcome");
        assert!(
            matches!(o.rejection, Some(FineRejection::TooFarFromCoarse { .. })),
            "{:?}",
            o.rejection
        );
        assert!(!o.accepted() && o.pose.is_some());
        // A scan of a few collinear points registers to nothing: a specific reason, no pose.
        let line = PointCloud::from_points(
            (0..300)
                .map(|i| Point3::new(2.0 + i as f32 * 0.05, 0.0, 0.0))
                .collect(),
        );
        for m in [Method::Icp, Method::Fpfh, Method::FpfhIcp] {
            let o = stage.refine_many(&[m], &line, &g).pop().expect("outcome");
            assert!(!o.accepted(), "{m}: {o:?}");
            assert!(o.rejection.is_some());
        }
        // A node index outside the map.
        let bad = FineGuess { node: 7, ..g };
        let o = stage.refine(&scene(), &bad).expect("outcome");
        assert!(matches!(o.rejection, Some(FineRejection::Error(_))));
        // dlf without a network in refine_many is a rejection, not a panic.
        let o = stage
            .refine_many(&[Method::Dlf], &scene(), &g)
            .pop()
            .expect("outcome");
        assert!(matches!(o.rejection, Some(FineRejection::Error(_))));
    }

    #[test]
    fn tracking_clouds_are_prepared_once_per_node_for_every_robot() {
        let dir = tempfile::tempdir().expect("tmp");
        let cloud = scene();
        let map = one_node_map(dir.path(), node(), &cloud);
        let cfg = FineConfig {
            method: FineMethod::Register(Method::Icp),
            ..FineConfig::default()
        };
        let stage = FineStage::new(map, None, cfg).expect("stage");
        let normals = NormalParams {
            k: 20,
            radius: Some(1.0),
            viewpoint: nalgebra::Point3::origin(),
        };
        let a = stage.tracking_cloud(0, 0.5, &normals).expect("cloud");
        let before = stage.cache_stats();
        let b = stage.tracking_cloud(0, 0.5, &normals).expect("cloud");
        assert!(
            Arc::ptr_eq(&a, &b),
            "a second robot gets the same prepared cloud"
        );
        assert_eq!(stage.cache_stats().hits, before.hits + 1);
        // One point per 0.5 m voxel, each with a normal; fewer than the scene's points.
        assert_eq!(a.points.len(), a.normals.len());
        assert!(
            a.points.len() < cloud.len() && a.points.len() > 100,
            "{}",
            a.points.len()
        );
        assert!(
            a.normals
                .iter()
                .filter(|n| (n.norm() - 1.0).abs() < 1e-3)
                .count()
                > a.points.len() * 9 / 10
        );
        // Another voxel: computed for the asker, not cached in place of the first.
        let c = stage.tracking_cloud(0, 0.25, &normals).expect("cloud");
        assert_eq!(c.voxel, 0.25);
        assert!(c.points.len() > a.points.len());
        assert!(Arc::ptr_eq(
            &a,
            &stage.tracking_cloud(0, 0.5, &normals).expect("cloud")
        ));
        assert!(stage.tracking_cloud(7, 0.5, &normals).is_err(), "no node 7");
    }

    #[test]
    fn a_stage_for_another_method_uses_the_targets_this_one_prepared() {
        let dir = tempfile::tempdir().expect("tmp");
        let cloud = scene();
        let map = one_node_map(dir.path(), node(), &cloud);
        let cfg = FineConfig {
            method: FineMethod::Register(Method::Icp),
            ..FineConfig::default()
        };
        let icp = FineStage::new(map, None, cfg).expect("stage");
        // The robot stands on the node.
        let guess = FineGuess {
            coarse: node().pose(),
            heading_yaw: None,
            node: 0,
        };
        assert!(icp.refine(&cloud, &guess).is_some_and(|o| o.accepted()));
        let prepared = icp.cache_stats();
        assert_eq!((prepared.hits, prepared.misses), (0, 1), "{prepared:?}");
        // fpfh+icp refines with ICP last: its stage finds node 0's ICP targets prepared.
        let both = icp
            .with_method(FineMethod::Register(Method::FpfhIcp))
            .expect("stage");
        assert!(both.refine(&cloud, &guess).is_some_and(|o| o.accepted()));
        let after = icp.cache_stats();
        assert_eq!(after, both.cache_stats(), "one cache, one set of counters");
        assert!(after.hits >= 1, "{after:?}");
        assert_eq!(after.nodes, 1, "{after:?}");
        // Its FPFH features were new: one more miss, and no ICP target computed twice.
        assert_eq!(after.misses, prepared.misses + 1, "{after:?}");
    }
    #[test]
    fn the_stage_is_shareable_between_robots() {
        fn shareable<T: Send + Sync>() {}
        shareable::<FineStage>();
        shareable::<Arc<FineStage>>();
    }

    #[test]
    fn config_parses_from_toml_with_defaults() {
        let c: FineConfig = toml::from_str(
            "method = \"fpfh+icp\"\nlayer = \"bntr5\"\ninitial_guess = \"particles\"",
        )
        .expect("toml");
        assert_eq!(c.method, FineMethod::Register(Method::FpfhIcp));
        assert_eq!(c.layer.name(), "bntr5");
        assert_eq!(c.initial_guess, InitialGuess::Particles);
        assert_eq!(c.max_correction_m, FineConfig::default().max_correction_m);
        assert!(toml::from_str::<FineConfig>("layer = \"nope\"").is_err());
        assert!(toml::from_str::<FineConfig>("method = \"gicp\"").is_err());
        let none: FineConfig = toml::from_str("method = \"none\"").expect("toml");
        assert_eq!(none.method.method(), None);
        let text = toml::to_string(&FineConfig::default()).expect("serialise");
        assert_eq!(
            toml::from_str::<FineConfig>(&text).expect("round trip"),
            FineConfig::default()
        );
    }
}
