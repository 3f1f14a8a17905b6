//! Conversions between the wire types of `mcl-dlf-proto` and the library's types, and the checks every input
//! passes before it reaches a robot's localizer. Pure functions: no IPC, no state beyond what is passed in.

use super::session::Session;
use crate::cloud::PointCloud;
use crate::geometry::{Pose, StampNs};
use crate::localizer::{Fix, FixSource, OdometryGate, OdometryIssue, Status};
use crate::register::Method;
use mcl_dlf_proto::{
    ErrorCode, Header, LidarPoint, ODOM_HAS_COVARIANCE, ODOM_HAS_TWIST, Odometry, PROTOCOL_VERSION,
    PoseSource, RobotId, ScanHeader, WireFineMethod, WireFineResult, WirePose, WireQuality,
    WireStatus,
};
use nalgebra::{Point3, Quaternion, Translation3, UnitQuaternion};

/// A wire pose as an isometry (the quaternion is normalised); `None` when it is not finite or degenerate.
pub fn pose_from_wire(p: &WirePose) -> Option<Pose> {
    if !p.is_valid() {
        return None;
    }
    let [x, y, z, w] = p.orientation;
    let q = UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z));
    Some(Pose::from_parts(
        Translation3::new(p.position[0], p.position[1], p.position[2]),
        q,
    ))
}

/// An isometry as a wire pose.
pub fn pose_to_wire(p: &Pose) -> WirePose {
    let q = p.rotation.coords; // (i, j, k, w) = (x, y, z, w)
    WirePose {
        position: [p.translation.x, p.translation.y, p.translation.z],
        orientation: [q[0], q[1], q[2], q[3]],
    }
}

/// The wire value of a localizer status.
pub fn status_to_wire(s: Status) -> WireStatus {
    match s {
        Status::Initializing => WireStatus::Initializing,
        Status::Converging => WireStatus::Converging,
        Status::Tracking => WireStatus::Tracking,
        Status::Lost => WireStatus::Lost,
        Status::Unconfirmed => WireStatus::Unconfirmed,
    }
}

/// The wire value of a fix source.
pub fn source_to_wire(s: FixSource) -> PoseSource {
    match s {
        FixSource::Coarse => PoseSource::Coarse,
        FixSource::Fine => PoseSource::Fine,
        FixSource::Tracked => PoseSource::Tracked,
    }
}

/// The wire value of a registration variant.
pub fn fine_method_to_wire(m: Method) -> WireFineMethod {
    match m {
        Method::Icp => WireFineMethod::Icp,
        Method::Fpfh => WireFineMethod::Fpfh,
        Method::FpfhIcp => WireFineMethod::FpfhIcp,
        Method::Dlf => WireFineMethod::Dlf,
        Method::DlfIcp => WireFineMethod::DlfIcp,
    }
}

/// The quality figures of a fix as they go on the wire: the particle figures, and the fine stage's fitness,
/// inlier RMSE, inliers, method and result (all 0 / `none` / `not_run` when no fine stage ran).
pub fn quality_to_wire(fix: &Fix) -> WireQuality {
    let q = &fix.quality;
    let mut w = WireQuality {
        particle_spread_m: q.spread_m,
        global_spread_m: q.global_spread_m,
        cluster_weight: q.cluster_weight,
        n_eff: q.n_eff,
        nearest_node: u32::try_from(q.nearest_node).unwrap_or(u32::MAX),
        ..WireQuality::default()
    };
    if let Some(o) = &fix.fine {
        w.fitness = o.fitness;
        w.inlier_rmse_m = o.rmse;
        w.inliers = u32::try_from(o.inliers).unwrap_or(u32::MAX);
        w.fine_method = fine_method_to_wire(o.method) as u32;
        w.fine_result = if o.accepted() {
            WireFineResult::Accepted
        } else {
            WireFineResult::Rejected
        } as u32;
    }
    w
}

/// A 6×6 matrix as the row-major wire array.
pub fn covariance_to_wire(c: &[[f64; 6]; 6]) -> [f64; 36] {
    let mut out = [0.0; 36];
    for (i, row) in c.iter().enumerate() {
        out[i * 6..i * 6 + 6].copy_from_slice(row);
    }
    out
}

/// Where the previous accepted message of one stream (a robot's scans, or its odometry) stood.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StreamCursor {
    /// `(seq, stamp)` of the last accepted message, if any.
    pub last: Option<(u64, StampNs)>,
}

impl StreamCursor {
    /// Checks the order of a new message against the last accepted one (does not advance).
    pub fn check(&self, seq: u64, stamp: StampNs) -> Result<(), ErrorCode> {
        if let Some((last_seq, last_stamp)) = self.last {
            if seq <= last_seq {
                return Err(ErrorCode::DuplicateSeq);
            }
            if stamp < last_stamp {
                return Err(ErrorCode::TimestampBackwards);
            }
        }
        Ok(())
    }

    /// Records an accepted message.
    pub fn advance(&mut self, seq: u64, stamp: StampNs) {
        self.last = Some((seq, stamp));
    }
}

/// Checks a header: protocol version, reserved bits, robot id bytes, that it is the robot of the service and
/// carries its session's token, and the stream order.
pub(crate) fn check_header(
    h: &Header,
    robot: &RobotId,
    session: &Session,
    cursor: &StreamCursor,
) -> Result<(), ErrorCode> {
    check_header_fields(h, robot, session)?;
    cursor.check(h.seq, h.stamp_ns)
}

/// Checks a header's fields (not its place in the stream): protocol version, reserved bits, robot id bytes, that
/// it is the robot of the service, and that it carries the token of the robot's session.
pub(crate) fn check_header_fields(
    h: &Header,
    robot: &RobotId,
    session: &Session,
) -> Result<(), ErrorCode> {
    if h.protocol_version != PROTOCOL_VERSION {
        return Err(ErrorCode::ProtocolVersionMismatch);
    }
    if h.reserved != 0 {
        return Err(ErrorCode::MalformedMessage);
    }
    if h.robot_id.validate().is_err() {
        return Err(ErrorCode::InvalidRobotId);
    }
    if h.robot_id != *robot {
        return Err(ErrorCode::RobotMismatch);
    }
    if !session.admits(h.session_token) {
        return Err(ErrorCode::WrongSessionToken);
    }
    Ok(())
}

/// The largest coordinate a scan point may have, metres: far beyond any LiDAR's range, and small enough that the
/// sensor transform and every later sum stay finite in f32 (a point near f32::MAX would become infinite).
pub(crate) const MAX_POINT_COORD_M: f32 = 1.0e5;
/// The farthest a sensor may be mounted from `base_link`, metres.
pub(crate) const MAX_SENSOR_OFFSET_M: f64 = 100.0;

/// Checks a scan (header, sensor pose, point count and values); on success gives the sensor pose in `base_link`.
pub(crate) fn check_scan(
    header: &ScanHeader,
    points: &[LidarPoint],
    robot: &RobotId,
    session: &Session,
    cursor: &StreamCursor,
    max_points: usize,
) -> Result<Pose, ErrorCode> {
    check_header(&header.header, robot, session, cursor)?;
    let sensor = pose_from_wire(&header.sensor_pose)
        .filter(|p| p.translation.vector.norm() <= MAX_SENSOR_OFFSET_M)
        .ok_or(ErrorCode::InvalidPose)?;
    if points.is_empty() {
        return Err(ErrorCode::EmptyScan);
    }
    if points.len() > max_points {
        return Err(ErrorCode::TooManyPoints);
    }
    let sane = |v: f32| v.is_finite() && v.abs() <= MAX_POINT_COORD_M;
    let finite = points
        .iter()
        .all(|p| sane(p.x) && sane(p.y) && sane(p.z) && p.intensity.is_finite());
    if !finite {
        return Err(ErrorCode::NonFinitePoint);
    }
    Ok(sensor)
}

/// What the IPC thread does with an odometry message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum OdometryVerdict {
    /// Fuse it, publish the fused pose and queue it for the localizer (`T_odom_base`).
    Accept(Pose),
    /// Answer it with exactly one rejection carrying `code`, and publish no pose. `rebase` holds the pose when
    /// the gate took the message as its new reference all the same (a jump): it goes to the localizer, whose
    /// own gate then refuses it too and stays in step with this one.
    Reject {
        /// The error code of the rejection.
        code: ErrorCode,
        /// `T_odom_base` of a message that became the reference.
        rebase: Option<Pose>,
    },
}

/// The error code that answers an odometry issue (a gap is not an error and gets `Ok`).
pub fn odometry_issue_code(issue: &OdometryIssue) -> ErrorCode {
    match issue {
        OdometryIssue::NonFinite => ErrorCode::InvalidPose,
        OdometryIssue::SeqNotIncreasing { .. } => ErrorCode::DuplicateSeq,
        OdometryIssue::TimeNotIncreasing { .. } => ErrorCode::TimestampBackwards,
        OdometryIssue::Jump { .. } => ErrorCode::OdometryJump,
        OdometryIssue::Gap { .. } => ErrorCode::Ok,
    }
}

/// Checks an odometry message: its header and flags, then the robot's [`OdometryGate`] (the localizer's rules:
/// seq, strictly increasing stamp, finite values, gap, jump), which it advances.
pub(crate) fn check_odometry(
    odom: &Odometry,
    robot: &RobotId,
    session: &Session,
    gate: &mut OdometryGate,
) -> OdometryVerdict {
    let reject = |code| OdometryVerdict::Reject { code, rebase: None };
    if let Err(code) = check_odometry_fields(odom, robot, session) {
        return reject(code);
    }
    let Some(pose) = pose_from_wire(&odom.pose) else {
        return reject(ErrorCode::InvalidPose);
    };
    match gate.admit(Some(odom.header.seq), odom.header.stamp_ns, &pose) {
        Ok(_) => OdometryVerdict::Accept(pose),
        Err(issue) if issue.pose_usable() => OdometryVerdict::Accept(pose),
        Err(issue) => OdometryVerdict::Reject {
            code: odometry_issue_code(&issue),
            rebase: issue.rebases().then_some(pose),
        },
    }
}

fn check_odometry_fields(
    odom: &Odometry,
    robot: &RobotId,
    session: &Session,
) -> Result<(), ErrorCode> {
    check_header_fields(&odom.header, robot, session)?;
    if odom.reserved != 0 || odom.flags & !(ODOM_HAS_TWIST | ODOM_HAS_COVARIANCE) != 0 {
        return Err(ErrorCode::MalformedMessage);
    }
    if odom.flags & ODOM_HAS_TWIST != 0 && odom.twist.iter().any(|v| !v.is_finite()) {
        return Err(ErrorCode::InvalidArgument);
    }
    if odom.flags & ODOM_HAS_COVARIANCE != 0 && odom.covariance.iter().any(|v| !v.is_finite()) {
        return Err(ErrorCode::InvalidArgument);
    }
    Ok(())
}

/// The points of a checked scan in `base_link` (the one copy the daemon makes of a scan; the localizer then
/// downsamples it).
pub fn scan_to_cloud(points: &[LidarPoint], sensor_in_base: &Pose) -> PointCloud {
    let identity = *sensor_in_base == Pose::identity();
    let m = sensor_in_base.to_homogeneous().cast::<f32>();
    let pts = points
        .iter()
        .map(|p| {
            let q = Point3::new(p.x, p.y, p.z);
            if identity { q } else { m.transform_point(&q) }
        })
        .collect();
    let mut cloud = PointCloud::from_points(pts);
    cloud.intensity = Some(points.iter().map(|p| p.intensity).collect());
    cloud
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose_from_xyz_rpy;

    const TOKEN: u64 = 0x5eed_cafe;

    fn header(seq: u64, stamp: i64) -> Header {
        Header::new(RobotId::new("r1").unwrap(), seq, stamp).with_token(TOKEN)
    }

    fn session() -> Session {
        Session::held(
            std::num::NonZeroU64::new(TOKEN).unwrap(),
            std::time::Instant::now(),
        )
    }

    #[test]
    fn poses_round_trip_and_bad_ones_are_refused() {
        let p = pose_from_xyz_rpy(1.0, -2.0, 0.5, 0.1, -0.2, 2.5);
        let back = pose_from_wire(&pose_to_wire(&p)).unwrap();
        assert!((back.translation.vector - p.translation.vector).norm() < 1e-12);
        assert!(back.rotation.angle_to(&p.rotation) < 1e-12);
        let mut w = pose_to_wire(&p);
        w.orientation[3] = f64::INFINITY;
        assert!(pose_from_wire(&w).is_none());
    }

    #[test]
    fn stream_order_is_enforced() {
        let mut c = StreamCursor::default();
        assert_eq!(c.check(5, 100), Ok(()));
        c.advance(5, 100);
        assert_eq!(c.check(5, 200), Err(ErrorCode::DuplicateSeq));
        assert_eq!(c.check(4, 200), Err(ErrorCode::DuplicateSeq));
        assert_eq!(c.check(6, 99), Err(ErrorCode::TimestampBackwards));
        assert_eq!(c.check(6, 100), Ok(()));
    }

    #[test]
    fn scans_get_their_specific_error() {
        let r1 = RobotId::new("r1").unwrap();
        let (cur, ses) = (StreamCursor::default(), session());
        let ok_pts = vec![
            LidarPoint {
                x: 1.0,
                y: 2.0,
                z: 0.5,
                intensity: 3.0
            };
            10
        ];
        let mut h = ScanHeader {
            header: header(1, 10),
            sensor_pose: WirePose::IDENTITY,
        };
        assert!(check_scan(&h, &ok_pts, &r1, &ses, &cur, 100).is_ok());
        assert_eq!(
            check_scan(&h, &[], &r1, &ses, &cur, 100),
            Err(ErrorCode::EmptyScan)
        );
        assert_eq!(
            check_scan(&h, &ok_pts, &r1, &ses, &cur, 5),
            Err(ErrorCode::TooManyPoints)
        );
        let mut nan = ok_pts.clone();
        nan[3].y = f32::NAN;
        assert_eq!(
            check_scan(&h, &nan, &r1, &ses, &cur, 100),
            Err(ErrorCode::NonFinitePoint)
        );
        h.header.protocol_version = 99;
        assert_eq!(
            check_scan(&h, &ok_pts, &r1, &ses, &cur, 100),
            Err(ErrorCode::ProtocolVersionMismatch)
        );
        h.header.protocol_version = PROTOCOL_VERSION;
        h.header.robot_id = RobotId::new("r2").unwrap();
        assert_eq!(
            check_scan(&h, &ok_pts, &r1, &ses, &cur, 100),
            Err(ErrorCode::RobotMismatch)
        );
        h.header.robot_id.bytes = [0xaa; 32];
        assert_eq!(
            check_scan(&h, &ok_pts, &r1, &ses, &cur, 100),
            Err(ErrorCode::InvalidRobotId)
        );
        h.header.robot_id = r1;
        // Another client's token, no token, or a robot whose session nobody holds yet.
        for (token, s) in [(TOKEN + 1, ses), (0, ses), (TOKEN, Session::Open)] {
            h.header.session_token = token;
            assert_eq!(
                check_scan(&h, &ok_pts, &r1, &s, &cur, 100),
                Err(ErrorCode::WrongSessionToken)
            );
        }
        h.header.session_token = TOKEN;
        // Finite, but so large that the sensor transform would overflow f32: refused as not finite.
        let mut huge = ok_pts.clone();
        huge[1].x = f32::MAX / 2.0;
        assert_eq!(
            check_scan(&h, &huge, &r1, &ses, &cur, 100),
            Err(ErrorCode::NonFinitePoint)
        );
        huge[1].x = MAX_POINT_COORD_M;
        assert!(check_scan(&h, &huge, &r1, &ses, &cur, 100).is_ok());
        h.sensor_pose.position[2] = 1e300;
        assert_eq!(
            check_scan(&h, &ok_pts, &r1, &ses, &cur, 100),
            Err(ErrorCode::InvalidPose)
        );
        h.sensor_pose.position[2] = 0.0;
        h.sensor_pose.orientation = [0.0; 4];
        assert_eq!(
            check_scan(&h, &ok_pts, &r1, &ses, &cur, 100),
            Err(ErrorCode::InvalidPose)
        );
    }

    fn gate() -> OdometryGate {
        OdometryGate::new(crate::localizer::LocalizerConfig::default().odometry_limits())
    }

    fn rejected(v: OdometryVerdict) -> Option<ErrorCode> {
        match v {
            OdometryVerdict::Accept(_) => None,
            OdometryVerdict::Reject { code, .. } => Some(code),
        }
    }

    #[test]
    fn odometry_flags_and_values_are_checked() {
        let (r1, ses) = (RobotId::new("r1").unwrap(), session());
        let mut g = gate();
        let mut o = Odometry::new(header(1, 10), WirePose::IDENTITY);
        o.header.session_token = 1;
        assert_eq!(
            rejected(check_odometry(&o, &r1, &ses, &mut g)),
            Some(ErrorCode::WrongSessionToken)
        );
        o.header.session_token = TOKEN;
        assert_eq!(rejected(check_odometry(&o, &r1, &ses, &mut g)), None);
        o.header = header(2, 20);
        o.flags = 8;
        assert_eq!(
            rejected(check_odometry(&o, &r1, &ses, &mut g)),
            Some(ErrorCode::MalformedMessage)
        );
        o.flags = ODOM_HAS_TWIST;
        o.twist[2] = f64::NAN;
        assert_eq!(
            rejected(check_odometry(&o, &r1, &ses, &mut g)),
            Some(ErrorCode::InvalidArgument)
        );
        o.flags = 0;
        o.pose.position[0] = f64::NAN;
        assert_eq!(
            rejected(check_odometry(&o, &r1, &ses, &mut g)),
            Some(ErrorCode::InvalidPose)
        );
    }

    #[test]
    fn odometry_passes_the_localizers_gate() {
        let (r1, ses) = (RobotId::new("r1").unwrap(), session());
        let mut g = gate();
        let at = |seq, stamp, x: f64| {
            let mut p = WirePose::IDENTITY;
            p.position[0] = x;
            Odometry::new(header(seq, stamp), p)
        };
        assert_eq!(
            rejected(check_odometry(&at(1, 1_000, 0.0), &r1, &ses, &mut g)),
            None
        );
        // An equal stamp is refused, as the localizer refuses it; so is a repeated seq.
        assert_eq!(
            rejected(check_odometry(&at(2, 1_000, 0.0), &r1, &ses, &mut g)),
            Some(ErrorCode::TimestampBackwards)
        );
        assert_eq!(
            rejected(check_odometry(&at(1, 2_000, 0.0), &r1, &ses, &mut g)),
            Some(ErrorCode::DuplicateSeq)
        );
        // 100 m in 0.1 s: refused, and the new reference (handed on to the localizer).
        let jump = check_odometry(&at(3, 100_001_000, 100.0), &r1, &ses, &mut g);
        assert!(matches!(
            jump,
            OdometryVerdict::Reject {
                code: ErrorCode::OdometryJump,
                rebase: Some(_)
            }
        ));
        assert_eq!(
            rejected(check_odometry(
                &at(4, 200_001_000, 100.5),
                &r1,
                &ses,
                &mut g
            )),
            None
        );
        // A gap is no error: the pose is published, the increment across it is not applied.
        assert_eq!(
            rejected(check_odometry(
                &at(5, 60_000_000_000, 100.5),
                &r1,
                &ses,
                &mut g
            )),
            None
        );
    }

    #[test]
    fn scans_are_moved_into_base_link() {
        let pts = [LidarPoint {
            x: 1.0,
            y: 0.0,
            z: 0.0,
            intensity: 7.0,
        }];
        let mount = pose_from_xyz_rpy(0.0, 0.0, 1.0, 0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let c = scan_to_cloud(&pts, &mount);
        assert!((c.points[0] - Point3::new(0.0, 1.0, 1.0)).norm() < 1e-6);
        assert_eq!(c.intensity.as_deref(), Some(&[7.0][..]));
    }
}
