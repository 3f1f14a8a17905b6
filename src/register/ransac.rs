//! Correspondence RANSAC: samples of 3 correspondences, a Kabsch hypothesis per sample, inliers = correspondences
//! whose transformed source lies within a threshold of its target, best by inlier count then RMSE, adaptive
//! stopping `k ≥ log(1 − confidence) / log(1 − fitness³)`, and an optional refit on the inliers.
//!
//! Determinism: samples are drawn sequentially from one seeded ChaCha stream in fixed-size batches, each batch's
//! hypotheses are scored in parallel (rayon) and reduced in index order, and stopping is checked between batches,
//! so the same seed gives the same result whatever the thread count.
//!
//! Optional pre-check (as Open3D's `CorrespondenceCheckerBasedOnEdgeLength`): a sample is rejected before scoring
//! unless every pair of its points has source and target edge lengths within a ratio `edge_length_ratio` (0.9 means
//! the shorter is at least 90 % of the longer); rigid motions preserve lengths, so this rejects most outlier
//! samples for the cost of three distances. Rejected samples count as iterations.
//!
//! Geometry only: the correspondences come from the caller (feature matching); no I/O.

use super::kabsch::{kabsch, kabsch_weighted};
use super::{FailureReason, RegistrationError};
use nalgebra::{Isometry3, Point3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

/// Fewest correspondences the robust refit rests on.
const ROBUST_MIN_SUPPORT: usize = 12;
/// Reweighted refits after the plain ones.
const ROBUST_ITERATIONS: usize = 10;

/// RANSAC settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RansacParams {
    /// A correspondence is an inlier when `‖T·source − target‖` is below this (metres).
    pub inlier_threshold: f64,
    /// Hypothesis limit.
    pub max_iterations: usize,
    /// Confidence of the adaptive stopping rule (in (0, 1)).
    pub confidence: f64,
    /// Edge-length pre-check ratio in (0, 1]; `None` disables it.
    pub edge_length_ratio: Option<f64>,
    /// Re-estimate the transform from all inliers of the best hypothesis (repeated until the inlier set is stable,
    /// at most 5 times), then by a few Geman–McClure-reweighted refits (kernel a quarter of the threshold).
    pub refit: bool,
    /// Fewest inliers accepted for the final transform.
    pub min_inliers: usize,
    /// Hypotheses per parallel batch (affects only speed, not results, for a given value).
    pub batch: usize,
    /// Random seed.
    pub seed: u64,
}

impl RansacParams {
    /// Open3D's `registration_ransac_based_on_correspondence` defaults as the reference calls it: 3-point samples,
    /// 100,000 iterations, confidence 0.999, no checker, no refit, threshold = the given distance.
    pub fn open3d(max_correspondence_distance: f64) -> Self {
        Self {
            inlier_threshold: max_correspondence_distance,
            max_iterations: 100_000,
            confidence: 0.999,
            edge_length_ratio: None,
            refit: false,
            min_inliers: 3,
            batch: 256,
            seed: 0,
        }
    }

    /// Our defaults for a threshold: Open3D's limits plus the edge-length pre-check (0.9) and the inlier refit.
    pub fn with_threshold(inlier_threshold: f64) -> Self {
        Self {
            edge_length_ratio: Some(0.9),
            refit: true,
            min_inliers: 6,
            ..Self::open3d(inlier_threshold)
        }
    }
}

impl Default for RansacParams {
    fn default() -> Self {
        Self::with_threshold(1.0)
    }
}

/// Result of [`ransac`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RansacResult {
    /// `T_target_source`.
    pub transform: Isometry3<f64>,
    /// Inliers / correspondences.
    pub fitness: f64,
    /// RMS residual of the inliers (metres).
    pub rmse: f64,
    /// Indices (into the correspondence list) of the inliers.
    pub inliers: Vec<usize>,
    /// Hypotheses drawn (pre-check rejections included).
    pub iterations: usize,
}

/// Inlier count and squared-residual sum of `t` over the pairs.
fn score(t: &Isometry3<f64>, src: &[Point3<f64>], dst: &[Point3<f64>], thr2: f64) -> (usize, f64) {
    let mut n = 0;
    let mut s = 0.0;
    for (p, q) in src.iter().zip(dst) {
        let d2 = (t * p - q).norm_squared();
        if d2 < thr2 {
            n += 1;
            s += d2;
        }
    }
    (n, s)
}

fn inlier_set(
    t: &Isometry3<f64>,
    src: &[Point3<f64>],
    dst: &[Point3<f64>],
    thr2: f64,
) -> Vec<usize> {
    (0..src.len())
        .filter(|&i| (t * src[i] - dst[i]).norm_squared() < thr2)
        .collect()
}

fn edges_ok(idx: &[usize; 3], src: &[Point3<f64>], dst: &[Point3<f64>], ratio: f64) -> bool {
    for (a, b) in [(0, 1), (1, 2), (0, 2)] {
        let ls = (src[idx[a]] - src[idx[b]]).norm();
        let lt = (dst[idx[a]] - dst[idx[b]]).norm();
        if ls < ratio * lt || lt < ratio * ls {
            return false;
        }
    }
    true
}

/// Iterations needed for `confidence` given the best inlier ratio (samples of 3).
fn needed_iterations(fitness: f64, confidence: f64, cap: usize) -> usize {
    if fitness <= 0.0 {
        return cap;
    }
    let p = fitness.powi(3);
    if p >= 1.0 {
        return 1;
    }
    let k = (1.0 - confidence).ln() / (1.0 - p).ln();
    if k.is_finite() {
        (k.ceil() as usize).clamp(1, cap)
    } else {
        cap
    }
}

/// Estimates `T_target_source` from putative pairs `(source[i], target[i])` (see the module documentation).
pub fn ransac(
    source: &[Point3<f64>],
    target: &[Point3<f64>],
    params: &RansacParams,
) -> Result<RansacResult, RegistrationError> {
    if source.len() != target.len() {
        return Err(RegistrationError::InvalidParameter {
            name: "correspondences",
            reason: format!(
                "{} source points, {} target points",
                source.len(),
                target.len()
            ),
        });
    }
    if super::not_positive(params.inlier_threshold) {
        return Err(RegistrationError::InvalidParameter {
            name: "inlier_threshold",
            reason: format!("{} is not positive", params.inlier_threshold),
        });
    }
    if !(params.confidence > 0.0 && params.confidence < 1.0) {
        return Err(RegistrationError::InvalidParameter {
            name: "confidence",
            reason: format!("{} is not in (0, 1)", params.confidence),
        });
    }
    if let Some(r) = params.edge_length_ratio
        && !(r > 0.0 && r <= 1.0)
    {
        return Err(RegistrationError::InvalidParameter {
            name: "edge_length_ratio",
            reason: format!("{r} is not in (0, 1]"),
        });
    }
    let n = source.len();
    if n < 3 {
        return Err(RegistrationError::failed(
            FailureReason::TooFewCorrespondences { got: n, need: 3 },
        ));
    }
    if source
        .iter()
        .chain(target)
        .any(|p| !p.coords.iter().all(|v| v.is_finite()))
    {
        return Err(RegistrationError::NonFinitePoint {
            what: "RANSAC correspondences",
        });
    }
    let thr2 = params.inlier_threshold * params.inlier_threshold;
    let batch = params.batch.max(1);
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
    // Best so far: (inliers, sse, transform).
    let mut best: Option<(usize, f64, Isometry3<f64>)> = None;
    let mut drawn = 0usize;
    let mut needed = params.max_iterations;
    while drawn < needed {
        let count = batch.min(needed - drawn);
        let samples: Vec<[usize; 3]> = (0..count)
            .map(|_| {
                [
                    rng.random_range(0..n),
                    rng.random_range(0..n),
                    rng.random_range(0..n),
                ]
            })
            .collect();
        drawn += count;
        let scored: Vec<Option<(usize, f64, Isometry3<f64>)>> = samples
            .par_iter()
            .map(|s| {
                if s[0] == s[1] || s[1] == s[2] || s[0] == s[2] {
                    return None;
                }
                if let Some(r) = params.edge_length_ratio
                    && !edges_ok(s, source, target, r)
                {
                    return None;
                }
                let ps = [source[s[0]], source[s[1]], source[s[2]]];
                let pt = [target[s[0]], target[s[1]], target[s[2]]];
                let t = kabsch(&ps, &pt).ok()?;
                let (k, sse) = score(&t, source, target, thr2);
                Some((k, sse, t))
            })
            .collect();
        for c in scored.into_iter().flatten() {
            let better = match &best {
                None => true,
                Some(b) => {
                    c.0 > b.0 || (c.0 == b.0 && c.0 > 0 && c.1 / (c.0 as f64) < b.1 / (b.0 as f64))
                }
            };
            if better {
                best = Some(c);
            }
        }
        if let Some(b) = &best {
            needed = needed_iterations(
                b.0 as f64 / n as f64,
                params.confidence,
                params.max_iterations,
            );
        }
    }
    let Some((_, _, mut t)) = best else {
        return Err(RegistrationError::failed(
            FailureReason::NoValidHypothesis { tried: drawn },
        ));
    };
    let mut inliers = inlier_set(&t, source, target, thr2);
    if params.refit {
        for _ in 0..5 {
            if inliers.len() < 3 {
                break;
            }
            let ps: Vec<_> = inliers.iter().map(|&i| source[i]).collect();
            let pt: Vec<_> = inliers.iter().map(|&i| target[i]).collect();
            let Ok(t2) = kabsch(&ps, &pt) else { break };
            let in2 = inlier_set(&t2, source, target, thr2);
            if in2.len() < inliers.len() {
                break;
            }
            let stable = in2 == inliers;
            t = t2;
            inliers = in2;
            if stable {
                break;
            }
        }
    }
    let need = params.min_inliers.max(3);
    if params.refit && inliers.len() >= ROBUST_MIN_SUPPORT {
        // The threshold that lets RANSAC find the transform (about two feature voxels) also admits
        // correspondences off by most of it, and a least-squares refit on them is biased by a fraction of it
        // (17–22 cm on the small_gicp pair at 0.68 m). A few reweighted refits with a Geman–McClure kernel of a
        // quarter of the threshold lean on the tight correspondences instead. Inliers and fitness are still
        // counted at the full threshold, so acceptance keeps its meaning.
        let mu = (params.inlier_threshold / 4.0).powi(2);
        for _ in 0..ROBUST_ITERATIONS {
            let cand = inlier_set(&t, source, target, thr2);
            if cand.len() < ROBUST_MIN_SUPPORT {
                break;
            }
            let ps: Vec<_> = cand.iter().map(|&i| source[i]).collect();
            let pt: Vec<_> = cand.iter().map(|&i| target[i]).collect();
            let w: Vec<f64> = ps
                .iter()
                .zip(&pt)
                .map(|(p, q)| (mu / (mu + (t * p - q).norm_squared())).powi(2))
                .collect();
            let Ok(t2) = kabsch_weighted(&ps, &pt, &w) else {
                break;
            };
            let step = (t2.inverse() * t).translation.vector.norm();
            t = t2;
            if step < 1e-5 {
                break;
            }
        }
        inliers = inlier_set(&t, source, target, thr2);
    }
    if inliers.len() < need {
        return Err(RegistrationError::failed(FailureReason::TooFewInliers {
            got: inliers.len(),
            need,
        }));
    }
    let sse: f64 = inliers
        .iter()
        .map(|&i| (t * source[i] - target[i]).norm_squared())
        .sum();
    Ok(RansacResult {
        transform: t,
        fitness: inliers.len() as f64 / n as f64,
        rmse: (sse / inliers.len() as f64).sqrt(),
        inliers,
        iterations: drawn,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    /// `n` pairs of which the first `good` follow `truth`, the rest are random.
    fn pairs(
        n: usize,
        good: usize,
        truth: &Isometry3<f64>,
    ) -> (Vec<Point3<f64>>, Vec<Point3<f64>>) {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut p = || {
            Point3::new(
                rng.random_range(-20.0..20.0),
                rng.random_range(-20.0..20.0),
                rng.random_range(-2.0..2.0),
            )
        };
        let src: Vec<_> = (0..n).map(|_| p()).collect();
        let dst: Vec<_> = (0..n)
            .map(|i| if i < good { truth * src[i] } else { p() })
            .collect();
        (src, dst)
    }

    #[test]
    fn finds_the_motion_among_outliers_and_is_thread_independent() {
        let truth = Isometry3::new(Vector3::new(3.0, -1.0, 0.2), Vector3::new(0.0, 0.0, 2.9));
        let (s, d) = pairs(2000, 300, &truth);
        let p = RansacParams::with_threshold(0.3);
        let r = ransac(&s, &d, &p).expect("ransac");
        let err = r.transform.inverse() * truth;
        assert!(err.translation.vector.norm() < 1e-6 && err.rotation.angle() < 1e-6);
        assert!(r.inliers.len() >= 300 && r.iterations < p.max_iterations);
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .expect("pool");
        let r1 = one.install(|| ransac(&s, &d, &p)).expect("ransac");
        assert_eq!(r1, r);
        let o3d = ransac(&s, &d, &RansacParams::open3d(0.3)).expect("ransac");
        assert!((o3d.transform.inverse() * truth).translation.vector.norm() < 0.3);
    }

    #[test]
    fn degenerate_and_short_inputs_are_errors() {
        let line: Vec<_> = (0..50).map(|i| Point3::new(i as f64, 0.0, 0.0)).collect();
        assert!(matches!(
            ransac(&line, &line, &RansacParams::default()),
            Err(RegistrationError::Failed {
                reason: FailureReason::NoValidHypothesis { .. }
            })
        ));
        assert!(matches!(
            ransac(&line[..2], &line[..2], &RansacParams::default()),
            Err(RegistrationError::Failed {
                reason: FailureReason::TooFewCorrespondences { .. }
            })
        ));
        let truth = Isometry3::identity();
        let (s, d) = pairs(100, 0, &truth);
        let p = RansacParams {
            max_iterations: 2000,
            min_inliers: 20,
            ..RansacParams::with_threshold(0.05)
        };
        assert!(matches!(
            ransac(&s, &d, &p),
            Err(RegistrationError::Failed {
                reason: FailureReason::TooFewInliers { .. }
            })
        ));
    }

    #[test]
    fn identical_point_sets_give_identity() {
        let (s, _) = pairs(100, 0, &Isometry3::identity());
        let r = ransac(&s, &s, &RansacParams::default()).expect("ransac");
        assert!(r.transform.translation.vector.norm() < 1e-9 && r.fitness == 1.0);
    }
}
