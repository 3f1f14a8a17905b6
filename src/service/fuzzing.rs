//! Entry points for the fuzz harness (`tests/fuzz_inputs.rs`) into the decoders that live in this crate's private
//! service modules: the state file as a restart reads it, and the daemon's own checks of every wire message it
//! receives (scans, odometry streams, control requests). Each runs the daemon's code exactly as the daemon does,
//! with nothing of its own in between; only the control registry is a plain map instead of iceoryx2 services
//! (`control::handle` decides, the registry only carries the decision out). Not a stable API.

use super::control::{self, Registry};
use super::robot::Command;
use super::session::{Claim, Session};
use super::state::{read_state, resume_plan};
use super::wire::{OdometryVerdict, StreamCursor, check_odometry, check_scan, scan_to_cloud};
use crate::cloud::PointCloud;
use crate::geometry::Pose;
use crate::localizer::LocalizerConfig;
use crate::localizer::gate::OdometryGate;
use mcl_dlf_proto::{
    ControlRequest, ControlResponse, ErrorCode, LidarPoint, Odometry, RobotId, ScanHeader,
};
use std::collections::BTreeMap;
use std::num::NonZeroU64;
use std::path::Path;
use std::time::{Duration, Instant};

/// The session token of the fuzzed robot's client, and the first token the fuzzed registry hands out.
pub const TOKEN: NonZeroU64 = NonZeroU64::MIN.saturating_add(0x5eed - 1);

fn session() -> Session {
    Session::held(TOKEN, Instant::now())
}

/// The daemon's check of one scan on robot `robot`'s service (its session held with [`TOKEN`], no scan before),
/// then the cloud its worker would get.
pub fn daemon_scan(
    header: &ScanHeader,
    points: &[LidarPoint],
    robot: &RobotId,
    max_points: usize,
) -> Result<PointCloud, ErrorCode> {
    let cursor = StreamCursor::default();
    let sensor = check_scan(header, points, robot, &session(), &cursor, max_points)?;
    Ok(scan_to_cloud(points, &sensor))
}

/// The daemon's checks of an odometry stream on robot `robot`'s service (the default localizer's gate): per
/// message, the pose fused and handed on, or the rejection's code.
pub fn daemon_odometry(msgs: &[Odometry], robot: &RobotId) -> Vec<Result<Pose, ErrorCode>> {
    let session = session();
    let mut gate = OdometryGate::new(LocalizerConfig::default().odometry_limits());
    msgs.iter()
        .map(|m| match check_odometry(m, robot, &session, &mut gate) {
            OdometryVerdict::Accept(pose) => Ok(pose),
            OdometryVerdict::Reject { code, .. } => Err(code),
        })
        .collect()
}

/// Robots as a map from id to their session; tokens count up from [`TOKEN`]; at most 4 robots.
#[derive(Default)]
struct MapRegistry {
    robots: BTreeMap<RobotId, Session>,
    issued: u64,
}

impl MapRegistry {
    fn fresh(&mut self) -> NonZeroU64 {
        let t = TOKEN.saturating_add(self.issued);
        self.issued += 1;
        t
    }
}

impl Registry for MapRegistry {
    fn contains(&self, id: &RobotId) -> bool {
        self.robots.contains_key(id)
    }
    fn count(&self) -> usize {
        self.robots.len()
    }
    fn max_robots(&self) -> usize {
        4
    }
    fn register(&mut self, id: RobotId) -> Result<NonZeroU64, String> {
        let t = self.fresh();
        self.robots.insert(id, Session::held(t, Instant::now()));
        Ok(t)
    }
    fn claim(&mut self, id: &RobotId, token: u64) -> Claim {
        let fresh = self.fresh();
        match self.robots.get_mut(id) {
            Some(s) => s.claim(token, Instant::now(), Duration::from_secs(10), || fresh),
            None => Claim::Held,
        }
    }
    fn admits(&mut self, id: &RobotId, token: u64) -> bool {
        self.robots
            .get_mut(id)
            .is_some_and(|s| s.check(token, Instant::now()))
    }
    fn unregister(&mut self, id: &RobotId) -> bool {
        self.robots.remove(id).is_some()
    }
    fn command(&mut self, id: &RobotId, _cmd: Command) -> bool {
        self.robots.contains_key(id)
    }
    fn status(&self, req: &ControlRequest, only: Option<RobotId>) -> ControlResponse {
        let mut r = ControlResponse::answering(req.kind, req.request_id, ErrorCode::Ok);
        r.robots_total = self.robots.len() as u64;
        r.robot_count = match only {
            Some(id) => u32::from(self.robots.contains_key(&id)),
            None => self.robots.len() as u32,
        };
        r
    }
    fn note_error(&mut self, _code: ErrorCode) {}
}

/// The daemon's answers to a sequence of control requests, from a registry with no robot.
pub fn daemon_requests(reqs: &[ControlRequest]) -> Vec<ControlResponse> {
    let mut reg = MapRegistry::default();
    reqs.iter().map(|r| control::handle(&mut reg, r)).collect()
}

/// A state file read as a restart reads it (`dir/robots.json`), and what the daemon would resume on map `map_id`:
/// each robot's id and prior. The error is the text the daemon logs.
pub fn state_file(dir: &Path, map_id: &str) -> Result<Vec<(RobotId, Option<Pose>)>, String> {
    let saved = read_state(dir)
        .map_err(|e| e.to_string())?
        .ok_or_else(|| "no state file".to_string())?;
    let plan = resume_plan(saved, map_id).map_err(|e| e.to_string())?;
    Ok(plan.into_iter().map(|s| (s.id, s.prior)).collect())
}
