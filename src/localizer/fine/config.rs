//! The fine stage's settings (`[localizer.fine]`): the method, the registration parameters, and the acceptance
//! thresholds with where each comes from (config, the map's calibration, or the defaults).

use super::FineError;
use crate::register::{Method, PipelineConfig};
use std::fmt;
use std::str::FromStr;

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
    /// [`FineStage::search_method`](super::FineStage::search_method)).
    pub(super) fn search_with(&self, has_network: bool) -> Option<Method> {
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
