//! Closed-form rigid alignment of paired points (Kabsch / Umeyama without scale) by an SVD of the 3×3
//! cross-covariance, reflection-safe. Used by RANSAC for its 3-point hypotheses and for the inlier refit.
//!
//! Pure linear algebra: no correspondence search, no sampling, no I/O.

use super::{FailureReason, RegistrationError};
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Relative size of the second singular value of the cross-covariance below which the points are treated as
/// collinear (the rotation about their line is then undetermined).
pub const COLLINEAR_TOLERANCE: f64 = 1e-9;

/// The rigid transform `T` minimising `Σ ‖T·source_i − target_i‖²`, i.e. `T_target_source`.
///
/// Errors: fewer than 3 pairs, different lengths, non-finite coordinates, or (nearly) collinear points
/// (`RegistrationFailed { reason: DegenerateSample }`).
pub fn kabsch(
    source: &[Point3<f64>],
    target: &[Point3<f64>],
) -> Result<Isometry3<f64>, RegistrationError> {
    if source.len() != target.len() {
        return Err(RegistrationError::InvalidParameter {
            name: "kabsch",
            reason: format!(
                "{} source points but {} target points",
                source.len(),
                target.len()
            ),
        });
    }
    if source.len() < 3 {
        return Err(RegistrationError::TooFewPoints {
            what: "kabsch pairs",
            got: source.len(),
            need: 3,
        });
    }
    let n = source.len() as f64;
    let cs = source.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / n;
    let ct = target.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / n;
    if !cs.iter().chain(ct.iter()).all(|v| v.is_finite()) {
        return Err(RegistrationError::NonFinitePoint {
            what: "kabsch input",
        });
    }
    let mut h = Matrix3::zeros();
    for (p, q) in source.iter().zip(target) {
        h += (p.coords - cs) * (q.coords - ct).transpose();
    }
    align_from_covariance(&h, &cs, &ct)
}

/// Weighted Kabsch: the rigid transform minimising `Σ w_i ‖T·p_i − q_i‖²` (weights ≥ 0, not all zero).
pub fn kabsch_weighted(
    source: &[Point3<f64>],
    target: &[Point3<f64>],
    weights: &[f64],
) -> Result<Isometry3<f64>, RegistrationError> {
    if source.len() != target.len() || weights.len() != source.len() {
        return Err(RegistrationError::InvalidParameter {
            name: "kabsch",
            reason: format!(
                "{} source points, {} target points, {} weights",
                source.len(),
                target.len(),
                weights.len()
            ),
        });
    }
    let total: f64 = weights.iter().sum();
    if weights.iter().any(|w| !(w.is_finite() && *w >= 0.0)) || super::not_positive(total) {
        return Err(RegistrationError::InvalidParameter {
            name: "kabsch weights",
            reason: "weights must be finite, non-negative and not all zero".into(),
        });
    }
    let weighted = |pts: &[Point3<f64>]| {
        pts.iter()
            .zip(weights)
            .fold(Vector3::zeros(), |s, (p, &w)| s + p.coords * w)
            / total
    };
    let (cs, ct) = (weighted(source), weighted(target));
    if !cs.iter().chain(ct.iter()).all(|v| v.is_finite()) {
        return Err(RegistrationError::NonFinitePoint {
            what: "kabsch input",
        });
    }
    let mut h = Matrix3::zeros();
    for ((p, q), &w) in source.iter().zip(target).zip(weights) {
        h += (p.coords - cs) * (q.coords - ct).transpose() * w;
    }
    align_from_covariance(&h, &cs, &ct)
}

/// Kabsch from a precomputed cross-covariance `H = Σ (p − c_p)(q − c_q)ᵀ` and the two centroids.
pub fn align_from_covariance(
    h: &Matrix3<f64>,
    source_centroid: &Vector3<f64>,
    target_centroid: &Vector3<f64>,
) -> Result<Isometry3<f64>, RegistrationError> {
    let svd = h.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(RegistrationError::Failed {
            reason: FailureReason::DegenerateSample,
        });
    };
    let mut s: Vec<f64> = svd.singular_values.iter().copied().collect();
    s.sort_by(|a, b| b.total_cmp(a));
    if super::not_positive(s[0]) || s[1] <= COLLINEAR_TOLERANCE * s[0] {
        return Err(RegistrationError::Failed {
            reason: FailureReason::DegenerateSample,
        });
    }
    let v = v_t.transpose();
    let d = (v * u.transpose()).determinant().signum();
    let r = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = target_centroid - rot * source_centroid;
    Ok(Isometry3::from_parts(Translation3::from(t), rot))
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn weighted_kabsch_ignores_zero_weights_and_equals_plain_kabsch_with_equal_ones() {
        let truth = Isometry3::new(Vector3::new(1.0, -2.0, 0.5), Vector3::new(0.1, -0.2, 0.7));
        let src = pts();
        let mut dst: Vec<Point3<f64>> = src.iter().map(|p| truth * p).collect();
        let plain = kabsch(&src, &dst).unwrap();
        let equal = kabsch_weighted(&src, &dst, &vec![2.5; src.len()]).unwrap();
        assert_relative_eq!(plain.to_matrix(), equal.to_matrix(), epsilon = 1e-9);
        // A gross outlier with weight 0 changes nothing.
        let mut src2 = src.clone();
        src2.push(Point3::new(5.0, 5.0, 5.0));
        dst.push(Point3::new(-40.0, 3.0, 9.0));
        let mut w = vec![1.0; src.len()];
        w.push(0.0);
        let t = kabsch_weighted(&src2, &dst, &w).unwrap();
        assert_relative_eq!(t.to_matrix(), truth.to_matrix(), epsilon = 1e-9);
        assert!(kabsch_weighted(&src, &dst[..src.len()], &vec![0.0; src.len()]).is_err());
        assert!(kabsch_weighted(&src, &dst[..src.len()], &[1.0]).is_err());
    }

    fn pts() -> Vec<Point3<f64>> {
        vec![
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(1.0, 0.2, 0.0),
            Point3::new(0.3, 2.0, 0.5),
            Point3::new(-1.0, 0.5, 1.5),
        ]
    }

    #[test]
    fn recovers_known_transform() {
        let t = Isometry3::new(Vector3::new(1.0, -2.0, 0.5), Vector3::new(0.1, -0.3, 2.5));
        let src = pts();
        let dst: Vec<_> = src.iter().map(|p| t * p).collect();
        let est = kabsch(&src, &dst).expect("aligns");
        assert_relative_eq!(est.to_matrix(), t.to_matrix(), epsilon = 1e-9);
    }

    #[test]
    fn three_points_and_mirrored_target_give_a_rotation() {
        let src = &pts()[..3];
        let dst: Vec<_> = src.iter().map(|p| Point3::new(p.x, p.y, -p.z)).collect();
        let est = kabsch(src, &dst).expect("aligns");
        assert_relative_eq!(
            est.rotation.to_rotation_matrix().matrix().determinant(),
            1.0,
            epsilon = 1e-9
        );
    }

    #[test]
    fn collinear_and_short_inputs_are_errors() {
        let line: Vec<_> = (0..5)
            .map(|i| Point3::new(i as f64, 2.0 * i as f64, 0.0))
            .collect();
        assert!(matches!(
            kabsch(&line, &line),
            Err(RegistrationError::Failed {
                reason: FailureReason::DegenerateSample
            })
        ));
        assert!(matches!(
            kabsch(&line[..2], &line[..2]),
            Err(RegistrationError::TooFewPoints { .. })
        ));
        let mut bad = pts();
        bad[1].x = f64::NAN;
        assert!(matches!(
            kabsch(&bad, &pts()),
            Err(RegistrationError::NonFinitePoint { .. })
        ));
    }
}
