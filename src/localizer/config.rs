//! The localizer's settings (`[localizer]`, `[localizer.mcl]`, `[localizer.fine]` of the daemon's config file, or
//! the top level of an `eval --config` file): strict parsing (an unknown key anywhere is an error that names it)
//! and range checks whose errors name the key and the allowed range. Pure: no files are read here.

use super::fine::{FineConfig, FineError};
use super::gate::OdometryLimits;
use crate::mcl::MclParams;
use serde::{Deserialize, Deserializer, de::Error as _};

/// A setting out of its allowed range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// A numeric value outside its range.
    #[error("{key} = {got} is out of range: allowed {allowed}")]
    OutOfRange {
        /// The key, with its section (`localizer.mcl.b_closest`).
        key: String,
        /// The value given.
        got: String,
        /// The allowed range.
        allowed: &'static str,
    },
    /// A fine-stage setting refused by the fine stage's own check.
    #[error("localizer.fine: {0}")]
    Fine(#[source] FineErrorText),
}

/// The text of a [`FineError`] (which is not `Clone`), kept as a source.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct FineErrorText(pub String);

impl From<FineError> for ConfigError {
    fn from(e: FineError) -> Self {
        Self::Fine(FineErrorText(e.to_string()))
    }
}

/// Localizer settings; every field has a default.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LocalizerConfig {
    /// Odometry travel between MCL updates, metres (the paper: 1 m).
    pub update_distance: f64,
    /// Scans with fewer finite points are skipped.
    pub min_scan_points: usize,
    /// Odometry messages further apart than this are a gap: the increment is not applied, seconds.
    pub max_odometry_gap_s: f64,
    /// An increment faster than this is a jump: not applied, m/s.
    pub max_speed: f64,
    /// An increment turning faster than this is a jump: not applied, rad/s.
    pub max_yaw_rate: f64,
    /// Consecutive non-converged updates after which a tracking robot counts as lost.
    pub lost_after_updates: usize,
    /// Consecutive tracking updates without support after which the robot counts as lost (a kidnapped robot's
    /// particles stay converged around the old place, so convergence alone cannot tell); 0 disables. Support is
    /// an accepted fine registration, or a map node among the query's `support_candidates` best descriptor
    /// matches within `support_radius_m` of the estimate.
    pub lost_after_unsupported: usize,
    /// See `lost_after_unsupported`, metres.
    pub support_radius_m: f64,
    /// How many of the best descriptor matches count for support (the best one by default: the B matches
    /// of the observation model spread over similar-looking places, and on a small map some always fall near
    /// a kidnapped robot's old estimate).
    pub support_candidates: usize,
    /// A place-recognition match supports the estimate only when its descriptor distance is at most this
    /// (descriptor units). Unset: calibrated from the map, as the distance that `support_false_accept` of the
    /// map's look-alike pairs (a node against its best match ≥ 25 m away) stay under, so that a scan off the
    /// map, whose best match is a look-alike, rarely counts as recognised (`map info` prints the calibration).
    pub support_max_distance: Option<f64>,
    /// See `support_max_distance`: the share of the map's look-alikes that may pass, (0, 1].
    pub support_false_accept: f64,
    /// Re-initialise globally when the robot becomes lost.
    pub reinit_when_lost: bool,
    /// Consecutive accepted fine registrations, each agreeing with the previous one moved by odometry, that
    /// count as convergence even while the particle cloud is still wide (0: only the particle spread decides).
    /// The registration checks the hypothesis geometrically, which the spread of a cloud shaped by motion
    /// noise cannot, so a re-localized robot reports `tracking` a few metres after its first correct fix.
    pub confirm_tracking_after: usize,
    /// While tracking without support, or not yet tracking, and the fine registration at the estimate failed,
    /// also register the scan against the best place-recognition candidate away from the estimate (any fine
    /// method; ICP starts from the candidate node's pose, with its yaw and the reverse, and the yaw hypotheses
    /// around them). After `relocalize_after` such registrations, accepted
    /// and agreeing with each other through odometry, the particles of a tracked robot are re-seeded at the
    /// verified place (it reports `lost` for that fix: its old track is dropped); a robot without a track is
    /// re-seeded at its first (see `candidate_places`). A kidnapped robot is found again
    /// within a few updates instead of waiting out `lost_after_unsupported` and a global search that an
    /// aliased map can send to the wrong place.
    pub relocalize_after: usize,
    /// Distinct places among the `mcl.b_closest` best descriptor matches that a robot without a track verifies
    /// at an update (each at least `support_radius_m` from the estimate and from one another, best match first;
    /// the first accepted one counts). A tracked robot verifies the best one only. At a drive's start the right
    /// place is often not the best match but among the next few (a look-alike stretch of road ranks first), and
    /// a robot without a track has no pose to lose: its first verified candidate re-seeds the particles, which
    /// `relocalize_after` asks of a tracked robot's consistent votes only.
    pub candidate_places: usize,
    /// Re-initialise globally after this many consecutive updates in which the robot was not tracked and the
    /// fine registration at the estimate ran and was rejected (0: never). A particle cloud that converged on a
    /// look-alike place (after a re-initialisation off the map, say) is otherwise never left: the observation
    /// model keeps it there, and only the fine stage sees that it is wrong. With a correct hypothesis the first
    /// accepted registration confirms it, so a run of rejections is evidence against it.
    pub reinit_after_rejections: usize,
    /// Updates for which the last accepted fine fix, moved by the odometry since, stays the track's reference
    /// (0: only the previous update's fix; ICP then always starts from the coarse estimate). While it is
    /// remembered, a later fix that agrees with it continues its streak of confirmations (a track survives a
    /// stretch off the map); a tracked robot's fix away from it is a jump, a relocalization vote (after
    /// `relocalize_after` consistent ones the robot reports `lost` and is re-seeded there); and `icp` starts
    /// there first, from the coarse estimate only when that start is rejected: off the map the particles follow
    /// look-alike places, odometry over metres does not.
    pub fix_memory_updates: usize,
    /// Spread of the particles re-seeded at a verified place: position (m) and yaw (rad) standard deviations.
    pub relocalize_sigma_xy: f64,
    /// See `relocalize_sigma_xy`, radians.
    pub relocalize_sigma_yaw: f64,
    /// The particle filter (`[localizer.mcl]`; unknown keys there are refused as well).
    #[serde(deserialize_with = "strict_mcl")]
    pub mcl: MclParams,
    /// The fine stage (`[localizer.fine]`); used when a [`FineStage`](super::FineStage) is attached with
    /// [`Localizer::with_fine`](super::Localizer::with_fine).
    pub fine: FineConfig,
    /// Scan-rate tracking between updates (`[localizer.scan_tracking]`; needs a fine stage).
    pub scan_tracking: super::ScanTrackingConfig,
}

impl LocalizerConfig {
    /// The rules of the status machine with the fine method `fine` (`None`: no fine stage).
    pub(crate) fn tracker_rules(
        &self,
        fine: Option<crate::register::Method>,
    ) -> super::TrackerRules {
        super::TrackerRules {
            lost_after_updates: self.lost_after_updates,
            lost_after_unsupported: self.lost_after_unsupported,
            confirm_tracking_after: self.confirm_tracking_after,
            relocalize_after: self.relocalize_after,
            reinit_when_lost: self.reinit_when_lost,
            reinit_after_rejections: self.reinit_after_rejections,
            fine_runs: fine.is_some(),
            fix_memory_updates: self.fix_memory_updates,
        }
    }

    /// The support threshold on this node set: `support_max_distance`, else the map's calibration at
    /// `support_false_accept`, else none (infinite).
    pub(crate) fn support_distance(&self, nodes: &crate::mcl::MapNodes) -> f32 {
        match self.support_max_distance {
            Some(d) => d as f32,
            None => nodes
                .calibration()
                .and_then(|c| c.threshold(self.support_false_accept))
                .unwrap_or(f32::INFINITY),
        }
    }

    /// The limits of the odometry gate.
    pub(crate) fn odometry_limits(&self) -> OdometryLimits {
        OdometryLimits {
            max_gap_s: self.max_odometry_gap_s,
            max_speed: self.max_speed,
            max_yaw_rate: self.max_yaw_rate,
        }
    }
}

impl Default for LocalizerConfig {
    fn default() -> Self {
        Self {
            update_distance: 1.0,
            min_scan_points: 200,
            max_odometry_gap_s: 2.0,
            max_speed: 10.0,
            max_yaw_rate: 4.0,
            lost_after_updates: 5,
            lost_after_unsupported: 3,
            support_radius_m: 10.0,
            support_candidates: 1,
            support_max_distance: None,
            support_false_accept: 0.2,
            reinit_when_lost: true,
            confirm_tracking_after: 2,
            relocalize_after: 2,
            candidate_places: 3,
            reinit_after_rejections: 6,
            fix_memory_updates: 30,
            relocalize_sigma_xy: 1.0,
            relocalize_sigma_yaw: 0.15,
            mcl: MclParams::default(),
            fine: FineConfig::default(),
            scan_tracking: super::ScanTrackingConfig::default(),
        }
    }
}

/// Deserializes `[localizer.mcl]` refusing unknown keys at any depth (`MclParams` itself is lenient): the table is
/// compared key by key with the serialized defaults first, then laid over them.
fn strict_mcl<'de, D: Deserializer<'de>>(d: D) -> Result<MclParams, D::Error> {
    let given = serde_json::Value::deserialize(d)?;
    let known = serde_json::to_value(MclParams::default()).map_err(D::Error::custom)?;
    if let Some((key, expected)) = unknown_key(&given, &known, "localizer.mcl") {
        return Err(D::Error::custom(format!(
            "unknown key `{key}`, expected one of {expected}"
        )));
    }
    // Keys not given keep their defaults at every depth (`[localizer.mcl.motion_noise]` may set one field).
    let mut merged = known;
    merge(&mut merged, given);
    serde_json::from_value(merged).map_err(D::Error::custom)
}

/// Overwrites `into` with `from`, table by table.
fn merge(into: &mut serde_json::Value, from: serde_json::Value) {
    match (into, from) {
        (serde_json::Value::Object(a), serde_json::Value::Object(b)) => {
            for (k, v) in b {
                match a.get_mut(&k) {
                    Some(slot) => merge(slot, v),
                    None => {
                        a.insert(k, v);
                    }
                }
            }
        }
        (slot, v) => *slot = v,
    }
}

/// The first key of `given` (with its dotted path) that `known` lacks, and the keys `known` has there.
fn unknown_key(
    given: &serde_json::Value,
    known: &serde_json::Value,
    path: &str,
) -> Option<(String, String)> {
    let (serde_json::Value::Object(g), serde_json::Value::Object(k)) = (given, known) else {
        return None;
    };
    for (name, value) in g {
        let key = format!("{path}.{name}");
        match k.get(name) {
            None => {
                let names: Vec<String> = k.keys().map(|n| format!("`{n}`")).collect();
                return Some((key, names.join(", ")));
            }
            Some(default) => {
                if let Some(found) = unknown_key(value, default, &key) {
                    return Some(found);
                }
            }
        }
    }
    None
}

/// One range check: `ok` says whether `got` is allowed.
fn check(
    key: &str,
    got: impl ToString,
    ok: bool,
    allowed: &'static str,
) -> Result<(), ConfigError> {
    if ok {
        Ok(())
    } else {
        Err(ConfigError::OutOfRange {
            key: key.to_string(),
            got: got.to_string(),
            allowed,
        })
    }
}

const POSITIVE: &str = "a finite number > 0";
const NON_NEGATIVE: &str = "a finite number >= 0";
const SHARE: &str = "0 to 1";

fn positive(key: &str, v: f64) -> Result<(), ConfigError> {
    check(key, v, v.is_finite() && v > 0.0, POSITIVE)
}

fn non_negative(key: &str, v: f64) -> Result<(), ConfigError> {
    check(key, v, v.is_finite() && v >= 0.0, NON_NEGATIVE)
}

fn share(key: &str, v: f64) -> Result<(), ConfigError> {
    check(key, v, (0.0..=1.0).contains(&v), SHARE)
}

impl LocalizerConfig {
    /// Checks every value's range; the error names the key (under `section`, e.g. `localizer`) and the range.
    pub fn validate(&self, section: &str) -> Result<(), ConfigError> {
        let k = |name: &str| format!("{section}.{name}");
        non_negative(&k("update_distance"), self.update_distance)?;
        positive(&k("max_odometry_gap_s"), self.max_odometry_gap_s)?;
        positive(&k("max_speed"), self.max_speed)?;
        positive(&k("max_yaw_rate"), self.max_yaw_rate)?;
        let n = self.lost_after_updates;
        check(&k("lost_after_updates"), n, n >= 1, "an integer >= 1")?;
        non_negative(&k("support_radius_m"), self.support_radius_m)?;
        let n = self.support_candidates;
        check(&k("support_candidates"), n, n >= 1, "an integer >= 1")?;
        let n = self.candidate_places;
        check(&k("candidate_places"), n, n >= 1, "an integer >= 1")?;
        if let Some(d) = self.support_max_distance {
            positive(&k("support_max_distance"), d)?;
        }
        let a = self.support_false_accept;
        check(
            &k("support_false_accept"),
            a,
            a > 0.0 && a <= 1.0,
            "above 0, at most 1",
        )?;
        positive(&k("relocalize_sigma_xy"), self.relocalize_sigma_xy)?;
        positive(&k("relocalize_sigma_yaw"), self.relocalize_sigma_yaw)?;
        validate_mcl(&self.mcl, &k("mcl"))?;
        self.fine.validate()?;
        validate_scan_tracking(&self.scan_tracking, &k("scan_tracking"))?;
        Ok(())
    }
}

/// The ranges of `[localizer.scan_tracking]`.
fn validate_scan_tracking(t: &super::ScanTrackingConfig, section: &str) -> Result<(), ConfigError> {
    let k = |name: &str| format!("{section}.{name}");
    positive(&k("scan_voxel"), t.scan_voxel as f64)?;
    positive(&k("map_voxel"), t.map_voxel as f64)?;
    positive(&k("max_correspondence_m"), t.max_correspondence_m)?;
    let (v, c) = (t.map_voxel as f64, t.max_correspondence_m);
    check(&k("map_voxel"), v, v <= c, "at most max_correspondence_m")?;
    check(&k("nodes"), t.nodes, (1..=64).contains(&t.nodes), "1 to 64")?;
    non_negative(&k("refresh_m"), t.refresh_m)?;
    positive(&k("huber_m"), t.huber_m)?;
    let n = t.max_iterations;
    check(
        &k("max_iterations"),
        n,
        (1..=1000).contains(&n),
        "1 to 1000",
    )?;
    share(&k("min_fitness"), t.min_fitness)?;
    positive(&k("max_correction_m"), t.max_correction_m)?;
    let n = t.max_failures;
    check(&k("max_failures"), n, n >= 1, "an integer >= 1")?;
    positive(&k("max_disagreement_m"), t.max_disagreement_m)?;
    let n = t.keyframes;
    check(&k("keyframes"), n, n <= 1000, "0 to 1000")?;
    positive(&k("keyframe_m"), t.keyframe_m)?;
    share(&k("odometry_min_fitness"), t.odometry_min_fitness)?;
    non_negative(&k("drift_per_m"), t.drift_per_m)?;
    positive(&k("max_odometry_m"), t.max_odometry_m)?;
    Ok(())
}

/// The ranges of `[localizer.mcl]` (checked here: the filter's own module trusts its parameters).
fn validate_mcl(m: &MclParams, section: &str) -> Result<(), ConfigError> {
    let k = |name: &str| format!("{section}.{name}");
    let n = m.particles_per_node;
    check(
        &k("particles_per_node"),
        n,
        (1..=1000).contains(&n),
        "1 to 1000",
    )?;
    let n = m.b_closest;
    check(&k("b_closest"), n, (1..=10_000).contains(&n), "1 to 10000")?;
    positive(&k("sigma_position"), m.sigma_position)?;
    positive(&k("sigma_descriptor"), m.sigma_descriptor)?;
    share(&k("resample_threshold"), m.resample_threshold)?;
    positive(&k("max_node_distance"), m.max_node_distance)?;
    share(&k("off_map_weight"), m.off_map_weight)?;
    positive(&k("cluster_radius"), m.cluster_radius)?;
    positive(&k("converged_spread"), m.converged_spread)?;
    share(&k("converged_weight"), m.converged_weight)?;
    share(&k("likelihood_floor"), m.likelihood_floor)?;
    let noise = &m.motion_noise;
    non_negative(&k("motion_noise.translation_frac"), noise.translation_frac)?;
    non_negative(&k("motion_noise.rotation_frac"), noise.rotation_frac)?;
    non_negative(
        &k("motion_noise.rotation_deg_per_m"),
        noise.rotation_deg_per_m,
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<LocalizerConfig, String> {
        toml::from_str::<LocalizerConfig>(text).map_err(|e| e.to_string())
    }

    #[test]
    fn unknown_keys_are_refused_at_every_depth() {
        let e = parse("update_distanse = 1.0\n").unwrap_err();
        assert!(e.contains("update_distanse"), "{e}");
        let e = parse("[mcl]\nparticles_per_nod = 4\n").unwrap_err();
        assert!(e.contains("localizer.mcl.particles_per_nod"), "{e}");
        assert!(
            e.contains("particles_per_node"),
            "lists the known keys: {e}"
        );
        let e = parse("[mcl.motion_noise]\ntranslation = 0.1\n").unwrap_err();
        assert!(e.contains("localizer.mcl.motion_noise.translation"), "{e}");
        let e = parse("[fine]\nmethd = \"icp\"\n").unwrap_err();
        assert!(e.contains("methd"), "{e}");
        let e = parse("[scan_tracking]\nenable = true\n").unwrap_err();
        assert!(e.contains("enable"), "{e}");
        // Known keys still parse, integers where floats are expected included.
        let c = parse("[mcl]\nparticles_per_node = 2\nsigma_position = 3\n[mcl.motion_noise]\nrotation_frac = 0.2\n")
            .unwrap();
        assert_eq!(c.mcl.particles_per_node, 2);
        assert_eq!(c.mcl.sigma_position, 3.0);
        assert_eq!(c.mcl.motion_noise.rotation_frac, 0.2);
        assert_eq!(c.mcl.b_closest, MclParams::default().b_closest);
    }

    #[test]
    fn out_of_range_values_name_the_key_and_the_range() {
        assert_eq!(LocalizerConfig::default().validate("localizer"), Ok(()));
        let cases: [(&str, &str); 8] = [
            ("max_speed = -1.0\n", "localizer.max_speed"),
            ("lost_after_updates = 0\n", "localizer.lost_after_updates"),
            ("candidate_places = 0\n", "localizer.candidate_places"),
            ("[mcl]\nb_closest = 0\n", "localizer.mcl.b_closest"),
            (
                "[mcl]\nconverged_weight = 1.5\n",
                "localizer.mcl.converged_weight",
            ),
            (
                "[mcl.motion_noise]\nrotation_frac = -0.1\n",
                "localizer.mcl.motion_noise.rotation_frac",
            ),
            ("[fine]\nvoxel = 0.0\n", "voxel"),
            (
                "[scan_tracking]\nmap_voxel = 0.6\n",
                "localizer.scan_tracking.map_voxel",
            ),
        ];
        for (text, key) in cases {
            let e = parse(text).unwrap().validate("localizer").unwrap_err();
            let msg = e.to_string();
            assert!(msg.contains(key), "{text:?}: {msg}");
            if let ConfigError::OutOfRange { allowed, .. } = e {
                assert!(msg.contains(allowed), "{msg}");
            }
        }
    }
}
