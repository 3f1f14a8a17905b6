//! Rigid-body geometry on nalgebra: poses as `Isometry3<f64>`, the Euler conventions of the datasets we read,
//! planar errors in the paper's metrics, and timestamped trajectories with SE(3) interpolation.
//!
//! This module knows nothing about files or point clouds; it is the bottom layer every other module stands on.

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};
use thiserror::Error;

/// A 6-DoF rigid pose (`T_parent_child`: maps child-frame points into the parent frame).
pub type Pose = Isometry3<f64>;

/// Timestamps are integer nanoseconds everywhere in the library (NCLT microseconds and KITTI seconds are
/// converted on read), so that no dataset's clock loses precision in an `f64`.
pub type StampNs = i64;

/// Errors from geometric constructions on untrusted numbers.
#[derive(Debug, Error, PartialEq)]
pub enum GeometryError {
    /// A pose component was NaN or infinite.
    #[error("non-finite value in pose: {0}")]
    NonFinite(String),
    /// A 3×3 block that should be a rotation is far from orthonormal.
    #[error("matrix is not a rotation (|RᵀR − I| = {0:.3e})")]
    NotARotation(f64),
    /// Trajectory stamps are not strictly increasing.
    #[error("trajectory stamps not strictly increasing at index {index} ({prev} then {next})")]
    UnorderedStamps {
        index: usize,
        prev: StampNs,
        next: StampNs,
    },
    /// Trajectory stamps and poses differ in length.
    #[error("trajectory has {stamps} stamps but {poses} poses")]
    LengthMismatch { stamps: usize, poses: usize },
}

/// Pose from NCLT's `x, y, z, roll, pitch, heading` with R = Rz(heading)·Ry(pitch)·Rx(roll).
pub fn pose_from_xyz_rpy(x: f64, y: f64, z: f64, roll: f64, pitch: f64, heading: f64) -> Pose {
    // nalgebra's `from_euler_angles(r, p, y)` is exactly Rz(y)·Ry(p)·Rx(r).
    Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_euler_angles(roll, pitch, heading),
    )
}

/// Inverse of [`pose_from_xyz_rpy`]: `[x, y, z, roll, pitch, heading]`.
pub fn xyz_rpy_from_pose(pose: &Pose) -> [f64; 6] {
    let (r, p, h) = pose.rotation.euler_angles();
    let t = pose.translation.vector;
    [t.x, t.y, t.z, r, p, h]
}

/// Pose from a planar position and heading (z = 0, level).
pub fn pose_from_xy_yaw(x: f64, y: f64, yaw: f64) -> Pose {
    pose_from_xyz_rpy(x, y, 0.0, 0.0, 0.0, yaw)
}

/// Pose from 12 numbers of a row-major 3×4 `[R | t]` (KITTI poses and calibration lines). The rotation block is
/// re-orthonormalised, since KITTI's text has ~1e-9 rounding; a block far from a rotation is an error.
pub fn pose_from_3x4(rows: &[f64; 12]) -> Result<Pose, GeometryError> {
    if rows.iter().any(|v| !v.is_finite()) {
        return Err(GeometryError::NonFinite(format!("{rows:?}")));
    }
    let m = Matrix3::new(
        rows[0], rows[1], rows[2], rows[4], rows[5], rows[6], rows[8], rows[9], rows[10],
    );
    let dev = (m.transpose() * m - Matrix3::identity()).norm();
    if dev > 1e-3 {
        return Err(GeometryError::NotARotation(dev));
    }
    // Nearest rotation in the Frobenius sense: U·Vᵀ of the SVD, with the sign fixed so det = +1.
    let svd = m.svd(true, true);
    // Both factors were asked for; a missing one is reported as a matrix that is not a rotation.
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(GeometryError::NotARotation(dev));
    };
    let mut fix = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        fix[(2, 2)] = -1.0;
    }
    let rot = Rotation3::from_matrix_unchecked(u * fix * v_t);
    Ok(Isometry3::from_parts(
        Translation3::new(rows[3], rows[7], rows[11]),
        UnitQuaternion::from_rotation_matrix(&rot),
    ))
}

/// Row-major 3×4 of a pose, the inverse of [`pose_from_3x4`].
pub fn pose_to_3x4(pose: &Pose) -> [f64; 12] {
    let m = pose.to_homogeneous();
    let mut out = [0.0; 12];
    for r in 0..3 {
        for c in 0..4 {
            out[r * 4 + c] = m[(r, c)];
        }
    }
    out
}

/// Row-major 4×4 of a pose.
pub fn pose_to_4x4(pose: &Pose) -> [f64; 16] {
    let m: Matrix4<f64> = pose.to_homogeneous();
    let mut out = [0.0; 16];
    for r in 0..4 {
        for c in 0..4 {
            out[r * 4 + c] = m[(r, c)];
        }
    }
    out
}

/// KITTI camera-0 pose `P_i` to the LiDAR pose `T_velo0_velo_i = Tr⁻¹ · P_i · Tr`, with `Tr` = velodyne → camera 0.
pub fn kitti_lidar_pose(camera_pose: &Pose, tr_cam_velo: &Pose) -> Pose {
    tr_cam_velo.inverse() * camera_pose * tr_cam_velo
}

/// Pose from a position and a quaternion given in ROS order (x, y, z, w).
pub fn pose_from_xyz_quat(t: [f64; 3], q_xyzw: [f64; 4]) -> Result<Pose, GeometryError> {
    if t.iter().chain(q_xyzw.iter()).any(|v| !v.is_finite()) {
        return Err(GeometryError::NonFinite(format!("{t:?} {q_xyzw:?}")));
    }
    // Scaled by its largest component first, so that a finite quaternion too large to square (a component of
    // 1e308) still normalises instead of overflowing its norm to infinity.
    let scale = q_xyzw.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    // The norm lies between the largest component and twice it.
    if scale < 1e-9 {
        return Err(GeometryError::NonFinite("zero quaternion".into()));
    }
    let [x, y, z, w] = q_xyzw.map(|v| v / scale);
    let q = nalgebra::Quaternion::new(w, x, y, z);
    Ok(Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_quaternion(q),
    ))
}

/// Quaternion of a pose in ROS order (x, y, z, w).
pub fn quat_xyzw(pose: &Pose) -> [f64; 4] {
    let q = pose.rotation.quaternion();
    [q.i, q.j, q.k, q.w]
}

/// Yaw (heading about +z) of a pose, in radians in (−π, π].
pub fn yaw_of(pose: &Pose) -> f64 {
    // Heading of the body x axis projected on the ground plane: well defined even with roll/pitch.
    let x_axis = pose.rotation * Vector3::x();
    x_axis.y.atan2(x_axis.x)
}

/// Wraps an angle to (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    // An angle plus a small increment, the motion step's case (144k particles per update), needs at most one
    // turn added or taken, not libm's fmod.
    if a > -PI && a <= PI {
        return a;
    }
    if a > -3.0 * PI && a <= 3.0 * PI {
        let w = if a > PI { a - TAU } else { a + TAU };
        if w > -PI && w <= PI {
            return w;
        }
    }
    let mut w = a.rem_euclid(TAU);
    if w > PI {
        w -= TAU;
    }
    w
}

/// Planar error of an estimate against ground truth, in the paper's metrics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanarError {
    /// Euclidean distance in the x–y plane, metres.
    pub position_m: f64,
    /// Absolute wrapped yaw difference, degrees in [0, 180].
    pub yaw_deg: f64,
}

/// Planar position error (m) and wrapped absolute yaw error (deg) between an estimate and ground truth.
pub fn planar_error(estimate: &Pose, truth: &Pose) -> PlanarError {
    let d = estimate.translation.vector - truth.translation.vector;
    PlanarError {
        position_m: d.x.hypot(d.y),
        yaw_deg: wrap_angle(yaw_of(estimate) - yaw_of(truth))
            .abs()
            .to_degrees(),
    }
}

/// SE(3) interpolation between two poses: linear in position, slerp in rotation; `s` in [0, 1].
pub fn interpolate_pose(a: &Pose, b: &Pose, s: f64) -> Pose {
    let t = a.translation.vector.lerp(&b.translation.vector, s);
    let r = a
        .rotation
        .try_slerp(&b.rotation, s, 1e-12)
        .unwrap_or(if s < 0.5 { a.rotation } else { b.rotation });
    Isometry3::from_parts(Translation3::from(t), r)
}

/// A time-ordered sequence of poses with strictly increasing stamps.
#[derive(Debug, Clone, Default)]
pub struct Trajectory {
    stamps: Vec<StampNs>,
    poses: Vec<Pose>,
}

impl Trajectory {
    /// Builds a trajectory, checking lengths and strict stamp order.
    pub fn new(stamps: Vec<StampNs>, poses: Vec<Pose>) -> Result<Self, GeometryError> {
        if stamps.len() != poses.len() {
            return Err(GeometryError::LengthMismatch {
                stamps: stamps.len(),
                poses: poses.len(),
            });
        }
        if let Some(i) = stamps.windows(2).position(|w| w[1] <= w[0]) {
            return Err(GeometryError::UnorderedStamps {
                index: i + 1,
                prev: stamps[i],
                next: stamps[i + 1],
            });
        }
        Ok(Self { stamps, poses })
    }

    /// Number of poses.
    pub fn len(&self) -> usize {
        self.stamps.len()
    }

    /// True when there are no poses.
    pub fn is_empty(&self) -> bool {
        self.stamps.is_empty()
    }

    /// The stamps, increasing.
    pub fn stamps(&self) -> &[StampNs] {
        &self.stamps
    }

    /// The poses, in stamp order.
    pub fn poses(&self) -> &[Pose] {
        &self.poses
    }

    /// First and last stamp, if any.
    pub fn span(&self) -> Option<(StampNs, StampNs)> {
        Some((*self.stamps.first()?, *self.stamps.last()?))
    }

    /// Pose at `t`, interpolated between the bracketing samples; `None` outside the covered span.
    pub fn interpolate(&self, t: StampNs) -> Option<Pose> {
        let (first, last) = self.span()?;
        if t < first || t > last {
            return None;
        }
        let i = self.stamps.partition_point(|&s| s <= t);
        if i == 0 {
            return Some(self.poses[0]);
        }
        let (i0, i1) = (i - 1, i.min(self.len() - 1));
        if i0 == i1 || self.stamps[i0] == t {
            return Some(self.poses[i0]);
        }
        let s = (t - self.stamps[i0]) as f64 / (self.stamps[i1] - self.stamps[i0]) as f64;
        Some(interpolate_pose(&self.poses[i0], &self.poses[i1], s))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{FRAC_PI_2, PI};

    #[test]
    fn nclt_euler_round_trip_and_convention() {
        let p = pose_from_xyz_rpy(1.0, 2.0, 3.0, 0.1, -0.2, 2.5);
        let v = xyz_rpy_from_pose(&p);
        for (a, b) in v.iter().zip([1.0, 2.0, 3.0, 0.1, -0.2, 2.5]) {
            assert!((a - b).abs() < 1e-12, "{v:?}");
        }
        // R = Rz(h)·Ry(p)·Rx(r), built by hand.
        let (r, pi, h) = (0.1f64, -0.2f64, 2.5f64);
        let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, r.cos(), -r.sin(), 0.0, r.sin(), r.cos());
        let ry = Matrix3::new(
            pi.cos(),
            0.0,
            pi.sin(),
            0.0,
            1.0,
            0.0,
            -pi.sin(),
            0.0,
            pi.cos(),
        );
        let rz = Matrix3::new(h.cos(), -h.sin(), 0.0, h.sin(), h.cos(), 0.0, 0.0, 0.0, 1.0);
        let m = rz * ry * rx;
        assert!((p.rotation.to_rotation_matrix().matrix() - m).norm() < 1e-12);
    }

    #[test]
    fn kitti_rows_round_trip_and_conversion() {
        let p = pose_from_xyz_rpy(0.5, -1.0, 4.0, 0.01, 0.02, 0.3);
        let rows = pose_to_3x4(&p);
        let q = pose_from_3x4(&rows).unwrap();
        assert!((p.to_homogeneous() - q.to_homogeneous()).norm() < 1e-12);
        let tr = pose_from_xyz_rpy(0.0, -0.08, -0.27, -FRAC_PI_2, 0.0, -FRAC_PI_2);
        let lidar = kitti_lidar_pose(&p, &tr);
        let back = tr * lidar * tr.inverse();
        assert!((back.to_homogeneous() - p.to_homogeneous()).norm() < 1e-12);
        let mut bad = rows;
        bad[0] = 3.0;
        assert!(matches!(
            pose_from_3x4(&bad),
            Err(GeometryError::NotARotation(_))
        ));
        bad[0] = f64::NAN;
        assert!(matches!(
            pose_from_3x4(&bad),
            Err(GeometryError::NonFinite(_))
        ));
    }

    #[test]
    fn quaternion_order_is_xyzw() {
        let p = pose_from_xyz_rpy(0.0, 0.0, 0.0, 0.0, 0.0, FRAC_PI_2);
        let q = quat_xyzw(&p);
        let s = (0.5f64).sqrt();
        assert!((q[2] - s).abs() < 1e-12 && (q[3] - s).abs() < 1e-12 && q[0].abs() < 1e-12);
        let back = pose_from_xyz_quat([1.0, 2.0, 3.0], q).unwrap();
        assert!((yaw_of(&back) - FRAC_PI_2).abs() < 1e-12);
        assert!(pose_from_xyz_quat([0.0; 3], [0.0; 4]).is_err());
        // Too large to square, yet finite: normalised, not a zero "unit" quaternion.
        let big = pose_from_xyz_quat([0.0; 3], [0.0, 0.0, 1e308, 1e308]).unwrap();
        assert!((big.rotation.angle() - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!((big.rotation.quaternion().norm() - 1.0).abs() < 1e-12);
        assert!(pose_from_xyz_quat([0.0; 3], [0.0, 0.0, 0.0, 1e-10]).is_err());
    }

    #[test]
    fn planar_error_wraps_yaw() {
        let a = pose_from_xy_yaw(3.0, 4.0, PI - 0.01);
        let b = pose_from_xy_yaw(0.0, 0.0, -PI + 0.01);
        let e = planar_error(&a, &b);
        assert!((e.position_m - 5.0).abs() < 1e-12);
        assert!((e.yaw_deg - 0.02f64.to_degrees()).abs() < 1e-9);
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-12);
    }

    #[test]
    fn wrap_angle_fast_paths_agree_with_the_remainder() {
        let slow = |a: f64| {
            let mut w = a.rem_euclid(std::f64::consts::TAU);
            if w > PI {
                w -= std::f64::consts::TAU;
            }
            w
        };
        for k in -4000..=4000 {
            let a = k as f64 * 0.00437 + 0.1234;
            let (f, s) = (wrap_angle(a), slow(a));
            assert!(f > -PI && f <= PI, "{a}: {f}");
            // The same angle, to rounding (the fast paths skip an add-and-subtract of 2π).
            assert!((f - s).abs() < 1e-12, "{a}: {f} vs {s}");
        }
        for a in [PI, -PI, 3.0 * PI, -3.0 * PI, 1e9, -1e9] {
            assert!((wrap_angle(a) - slow(a)).abs() < 1e-9, "{a}");
        }
        assert!(wrap_angle(f64::NAN).is_nan());
    }

    #[test]
    fn trajectory_interpolation() {
        let t = Trajectory::new(
            vec![0, 10, 20],
            vec![
                pose_from_xy_yaw(0.0, 0.0, 0.0),
                pose_from_xy_yaw(10.0, 0.0, FRAC_PI_2),
                pose_from_xy_yaw(10.0, 10.0, FRAC_PI_2),
            ],
        )
        .unwrap();
        let m = t.interpolate(5).unwrap();
        assert!((m.translation.x - 5.0).abs() < 1e-12);
        assert!((yaw_of(&m) - FRAC_PI_2 / 2.0).abs() < 1e-12);
        assert!((t.interpolate(20).unwrap().translation.y - 10.0).abs() < 1e-12);
        assert!(t.interpolate(-1).is_none() && t.interpolate(21).is_none());
        assert!(matches!(
            Trajectory::new(vec![0, 0], vec![Pose::identity(); 2]),
            Err(GeometryError::UnorderedStamps { .. })
        ));
        assert!(Trajectory::new(vec![0], vec![]).is_err());
    }
}
