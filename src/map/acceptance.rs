//! The fine stage's acceptance thresholds, measured on the map's own mapping drives and stored in the map file
//! (metadata key `fine_calibration`, map format 2).
//!
//! At `map build` every calibrated registration method registers sampled mapping scans twice: against the
//! nearest node of another drive (a true pair, ground-truth relative pose known) and against the look-alike
//! node far away that the descriptor matches best (a false pair), each from a coarse-like initial guess. A
//! registration is *right* when it lands within [`FineCalibration::correct_within_m`] of the ground truth, and
//! *wrong* otherwise (every registration of a false pair is wrong). The threshold is the lowest one that lets at
//! most `false_accept` of the wrong registrations through: a number measured for this map, its sensor and its
//! world, instead of one tuned to a simulator.
//!
//! This module is the pure part: the stored scores and the threshold rule. The registrations run in
//! `localizer::calibrate`, a layer above the map.

/// The quantile of a map's wrong ICP registrations that a registration from a tracked robot's prediction,
/// within the track gate, must reach: at most a tenth of the look-alike registrations pass it on fitness alone,
/// so a wrong track (one false accept, at most 1 % of updates) is refused again within an update or two.
pub const TRACK_WRONG_QUANTILE: f64 = 0.9;

/// One registration's scores.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PairScore {
    /// Fitness of the last stage (ICP inliers / source points for methods ending with ICP; RANSAC inliers /
    /// correspondences otherwise).
    pub fitness: f32,
    /// RMSE of the last stage's inliers, metres.
    pub rmse: f32,
    /// Inliers of the last stage.
    pub inliers: u32,
}

/// What a fine threshold is applied to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Criterion {
    /// The last stage's fitness (methods ending with ICP).
    Fitness,
    /// The last stage's inlier count (feature methods without ICP).
    Inliers,
}

/// The calibration of one registration method on one map.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MethodCalibration {
    /// The method's config name (`icp`, `dlf+icp`, …).
    pub method: String,
    /// What the threshold applies to.
    pub criterion: Criterion,
    /// The false-accept rate the threshold was chosen for.
    pub false_accept: f64,
    /// The least fitness accepted (criterion `fitness`).
    pub min_fitness: Option<f64>,
    /// The fewest inliers accepted (criterion `inliers`).
    pub min_inliers: Option<usize>,
    /// Share of the true pairs registered right *and* accepted by the threshold.
    pub true_accept: f64,
    /// Share of the wrong registrations the threshold lets through (at most `false_accept`).
    pub wrong_accepted: f64,
    /// True pairs attempted.
    pub true_pairs: usize,
    /// False pairs attempted.
    pub false_pairs: usize,
    /// Registrations that landed right (true pairs only).
    pub right: Vec<PairScore>,
    /// Registrations that landed wrong (false pairs, and true pairs more than `correct_within_m` off).
    pub wrong: Vec<PairScore>,
}

/// The map's fine-stage calibration: one entry per calibrated method.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FineCalibration {
    /// A registration within this distance of the ground truth is right, metres.
    pub correct_within_m: f64,
    /// Planar offset of the initial guesses from the truth, metres (what a coarse estimate is off by).
    pub guess_offset_m: f64,
    /// Yaw offset of the initial guesses, degrees.
    pub guess_yaw_deg: f64,
    /// The calibrated methods.
    pub methods: Vec<MethodCalibration>,
}

impl FineCalibration {
    /// The calibration of `method` (its config name), if measured.
    pub fn method(&self, method: &str) -> Option<&MethodCalibration> {
        self.methods.iter().find(|m| m.method == method)
    }
}

/// Lowest threshold such that at most `false_accept` of the `wrong` values are ≥ it: the value just above the
/// wrong values' `⌊false_accept · n⌋`-th largest (so with no wrong values, or a rate that lets them all pass,
/// the smallest finite value of either side). `None` when both sides are empty.
pub fn threshold_for(right: &[f64], wrong: &[f64], false_accept: f64) -> Option<f64> {
    let mut w: Vec<f64> = wrong.iter().copied().filter(|v| v.is_finite()).collect();
    w.sort_by(|a, b| b.total_cmp(a));
    let allowed = (false_accept.clamp(0.0, 1.0) * w.len() as f64).floor() as usize;
    if allowed < w.len() {
        // Strictly above the first wrong value that must be refused.
        let v = w[allowed];
        return Some(next_up(v));
    }
    right
        .iter()
        .chain(wrong.iter())
        .copied()
        .filter(|v| v.is_finite())
        .min_by(f64::total_cmp)
}

/// The smallest representable f64 above `v` (finite `v`).
fn next_up(v: f64) -> f64 {
    if v == 0.0 {
        return f64::MIN_POSITIVE;
    }
    let bits = v.to_bits();
    f64::from_bits(if v > 0.0 { bits + 1 } else { bits - 1 })
}

impl MethodCalibration {
    /// Builds the calibration of `method` from its right and wrong registrations, choosing the threshold for
    /// `false_accept`.
    pub fn from_scores(
        method: &str,
        criterion: Criterion,
        false_accept: f64,
        pairs: (usize, usize),
        right: Vec<PairScore>,
        wrong: Vec<PairScore>,
    ) -> Self {
        let value = |s: &PairScore| match criterion {
            Criterion::Fitness => s.fitness as f64,
            Criterion::Inliers => s.inliers as f64,
        };
        let r: Vec<f64> = right.iter().map(value).collect();
        let w: Vec<f64> = wrong.iter().map(value).collect();
        let t = threshold_for(&r, &w, false_accept);
        let share = |v: &[f64], t: f64, n: usize| {
            if n == 0 {
                0.0
            } else {
                v.iter().filter(|&&x| x >= t).count() as f64 / n as f64
            }
        };
        let (true_accept, wrong_accepted) = t.map_or((0.0, 0.0), |t| {
            (share(&r, t, pairs.0), share(&w, t, w.len()))
        });
        let (min_fitness, min_inliers) = match (criterion, t) {
            (Criterion::Fitness, Some(t)) => (Some(t.clamp(0.0, 1.0)), None),
            (Criterion::Inliers, Some(t)) => (None, Some(t.ceil().max(1.0) as usize)),
            (_, None) => (None, None),
        };
        Self {
            method: method.to_string(),
            criterion,
            false_accept,
            min_fitness,
            min_inliers,
            true_accept,
            wrong_accepted,
            true_pairs: pairs.0,
            false_pairs: pairs.1,
            right,
            wrong,
        }
    }

    /// The least fitness a registration from a tracked robot's prediction, within the track gate, must reach
    /// (criterion `fitness` only): the [`TRACK_WRONG_QUANTILE`] quantile of the wrong registrations, at most
    /// `min_fitness`.
    pub fn track_min_fitness(&self) -> Option<f64> {
        if self.criterion != Criterion::Fitness {
            return None;
        }
        let q = self.quantile(false, TRACK_WRONG_QUANTILE)?;
        Some(self.min_fitness.map_or(q, |t| q.min(t)))
    }

    /// Quantile `q` of the right (`right = true`) or wrong registrations' criterion values (nearest rank).
    pub fn quantile(&self, right: bool, q: f64) -> Option<f64> {
        let scores = if right { &self.right } else { &self.wrong };
        let mut v: Vec<f64> = scores
            .iter()
            .map(|s| match self.criterion {
                Criterion::Fitness => s.fitness as f64,
                Criterion::Inliers => s.inliers as f64,
            })
            .collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        let i = (q.clamp(0.0, 1.0) * (v.len() - 1) as f64).round() as usize;
        Some(v[i])
    }
}

/// A calibration of `icp` alone from the given fitness values (1 m / 1 m / 5°, 1 % false accepts, two true pairs
/// and one false pair attempted), for tests.
#[cfg(test)]
pub(crate) fn icp_example(right: &[f32], wrong: &[f32]) -> FineCalibration {
    let s = |&fitness: &f32| PairScore {
        fitness,
        rmse: 0.05,
        inliers: 900,
    };
    FineCalibration {
        correct_within_m: 1.0,
        guess_offset_m: 1.0,
        guess_yaw_deg: 5.0,
        methods: vec![MethodCalibration::from_scores(
            "icp",
            Criterion::Fitness,
            0.01,
            (2, 1),
            right.iter().map(s).collect(),
            wrong.iter().map(s).collect(),
        )],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn score(fitness: f32, inliers: u32) -> PairScore {
        PairScore {
            fitness,
            rmse: 0.1,
            inliers,
        }
    }

    #[test]
    fn the_threshold_refuses_all_but_the_allowed_share_of_wrong_values() {
        let wrong: Vec<f64> = (0..100).map(|k| k as f64 / 200.0).collect(); // 0 .. 0.495
        let right = [0.6, 0.7, 0.8];
        // 1 % of 100 = 1 wrong value may pass: the threshold lies just above the second largest (0.49).
        let t = threshold_for(&right, &wrong, 0.01).unwrap();
        assert!(t > 0.49 && t < 0.4901, "{t}");
        assert_eq!(wrong.iter().filter(|&&w| w >= t).count(), 1);
        // 0 %: above the largest.
        let t0 = threshold_for(&right, &wrong, 0.0).unwrap();
        assert!(t0 > 0.495 && t0 < 0.4951);
        assert_eq!(wrong.iter().filter(|&&w| w >= t0).count(), 0);
        // No wrong values: everything right passes.
        assert_eq!(threshold_for(&right, &[], 0.01), Some(0.6));
        assert_eq!(threshold_for(&[], &[], 0.01), None);
    }

    #[test]
    fn a_method_calibration_reports_what_its_threshold_keeps() {
        let right: Vec<PairScore> = (0..50)
            .map(|k| score(0.405 + k as f32 / 100.0, 100))
            .collect();
        let wrong: Vec<PairScore> = (0..50).map(|k| score(0.1 + k as f32 / 100.0, 10)).collect();
        // Wrong fitness 0.10 .. 0.59; 2 % of 50 = 1 may pass: threshold just above 0.58.
        let c = MethodCalibration::from_scores(
            "icp",
            Criterion::Fitness,
            0.02,
            (60, 50),
            right.clone(),
            wrong.clone(),
        );
        let t = c.min_fitness.unwrap();
        assert!((0.579..0.581).contains(&t), "{t}");
        assert_eq!(c.min_inliers, None);
        // Right values above it: 0.585 .. 0.895, 32 of the 60 true pairs attempted.
        assert!(
            (c.true_accept - 32.0 / 60.0).abs() < 1e-9,
            "{}",
            c.true_accept
        );
        assert!((c.wrong_accepted - 1.0 / 50.0).abs() < 1e-9);
        // On inliers the two sides are apart: every right one passes, no wrong one.
        let c =
            MethodCalibration::from_scores("dlf", Criterion::Inliers, 0.01, (50, 50), right, wrong);
        assert_eq!(c.min_inliers, Some(11));
        assert_eq!(c.true_accept, 1.0);
        assert_eq!(c.wrong_accepted, 0.0);
        assert_eq!(c.quantile(true, 0.0), Some(100.0));
    }

    #[test]
    fn the_calibration_round_trips_through_json() {
        let c = icp_example(&[0.7, 0.8], &[0.3]);
        let j = serde_json::to_string(&c).unwrap();
        let back: FineCalibration = serde_json::from_str(&j).unwrap();
        assert_eq!(back, c);
        assert!(back.method("icp").is_some());
        assert!(back.method("dlf").is_none());
        let typo = j.replace("\"criterion\"", "\"critérion\"");
        assert!(serde_json::from_str::<FineCalibration>(&typo).is_err());
    }
}
