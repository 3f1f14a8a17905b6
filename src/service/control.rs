//! The control protocol: [`handle`] answers one [`ControlRequest`] against a [`Registry`] of robots. It checks
//! every field (any byte pattern is a valid request) and decides; the registry carries the decision out (the
//! daemon's creates iceoryx2 services, the tests' is a map). No IPC here.
//!
//! Sessions ([`super::session`]): a register returns the robot's session token; unregister, reset and hint
//! requests must carry it (`wrong_session_token` otherwise), and a register of a robot that another live client
//! holds is refused (`session_held`). Status requests need no token.

use super::robot::Command;
use super::session::Claim;
use super::wire::pose_from_wire;
use mcl_dlf_proto::{
    ControlRequest, ControlResponse, ErrorCode, PROTOCOL_VERSION, RequestKind, RobotId,
};
use std::num::NonZeroU64;

/// What the control protocol needs from the robots it manages.
pub trait Registry {
    /// Whether `id` is registered.
    fn contains(&self, id: &RobotId) -> bool;
    /// Robots registered.
    fn count(&self) -> usize;
    /// Most robots served at once.
    fn max_robots(&self) -> usize;
    /// Whether the daemon's memory is over its bound (a register of a new robot is then refused).
    fn memory_exhausted(&self) -> bool {
        false
    }
    /// Registers `id` (not registered yet, below the limit) with a new session: its token, or why it failed.
    fn register(&mut self, id: RobotId) -> Result<NonZeroU64, String>;
    /// A register of the registered `id` that presents `token`: who holds the robot's session afterwards.
    fn claim(&mut self, id: &RobotId, token: u64) -> Claim;
    /// Whether `token` is the token of the registered `id`'s session (the holder's lease is renewed when it is).
    fn admits(&mut self, id: &RobotId, token: u64) -> bool;
    /// Unregisters `id`; false when it was not registered.
    fn unregister(&mut self, id: &RobotId) -> bool;
    /// Queues a command for `id`'s worker; false when it is not registered.
    fn command(&mut self, id: &RobotId, cmd: Command) -> bool;
    /// A status response (daemon figures, and the entry of `only` or of every robot).
    fn status(&self, req: &ControlRequest, only: Option<RobotId>) -> ControlResponse;
    /// Counts and logs a refused request.
    fn note_error(&mut self, code: ErrorCode);
    /// Counts a request answered (whatever the answer).
    fn note_served(&mut self) {}
}

/// Answers one control request.
pub fn handle(reg: &mut impl Registry, req: &ControlRequest) -> ControlResponse {
    if req.protocol_version != PROTOCOL_VERSION {
        return refused(reg, req, ErrorCode::ProtocolVersionMismatch);
    }
    let Some(kind) = RequestKind::from_u32(req.kind) else {
        return refused(reg, req, ErrorCode::UnknownRequest);
    };
    let all_zero = req.robot_id.bytes.iter().all(|&b| b == 0);
    if kind == RequestKind::Status && all_zero {
        return reg.status(req, None);
    }
    if req.robot_id.validate().is_err() {
        return refused(reg, req, ErrorCode::InvalidRobotId);
    }
    let id = req.robot_id;
    if kind == RequestKind::Status {
        if reg.contains(&id) {
            return reg.status(req, Some(id));
        }
        return refused(reg, req, ErrorCode::UnknownRobot);
    }
    let (code, token) = act(reg, kind, req);
    // A register that hands out a token succeeded, even as `RobotExists`.
    if code != ErrorCode::Ok && token.is_none() {
        reg.note_error(code);
    }
    let mut r = reg.status(req, Some(id));
    r.error = code as u32;
    r.session_token = token.map_or(0, NonZeroU64::get);
    if !reg.contains(&id) {
        r.robot_count = 0;
    }
    r
}

/// A refused request: counted, and answered with its code only.
fn refused(reg: &mut impl Registry, req: &ControlRequest, code: ErrorCode) -> ControlResponse {
    reg.note_error(code);
    ControlResponse::answering(req.kind, req.request_id, code)
}

/// Carries out a checked request other than a status request: its code, and the session token a register
/// hands out.
fn act(
    reg: &mut impl Registry,
    kind: RequestKind,
    req: &ControlRequest,
) -> (ErrorCode, Option<NonZeroU64>) {
    let id = req.robot_id;
    if kind == RequestKind::Register {
        return register(reg, id, req.session_token);
    }
    if !reg.contains(&id) {
        return (ErrorCode::UnknownRobot, None);
    }
    if !reg.admits(&id, req.session_token) {
        tracing::debug!(
            robot = id.as_str(),
            "control request with a wrong session token"
        );
        return (ErrorCode::WrongSessionToken, None);
    }
    let code = match kind {
        RequestKind::Unregister if reg.unregister(&id) => ErrorCode::Ok,
        RequestKind::ResetGlobal if reg.command(&id, Command::ResetGlobal) => {
            tracing::info!(robot = id.as_str(), "reset to global localization");
            ErrorCode::Ok
        }
        RequestKind::SetPoseHint => hint(reg, req),
        RequestKind::Register
        | RequestKind::Unregister
        | RequestKind::ResetGlobal
        | RequestKind::Status => ErrorCode::UnknownRobot,
    };
    (code, None)
}

/// A register: a new robot gets a new session; a registered one goes to the holder of its token, or to a new
/// client once the holder's lease ran out (`RobotExists` with the token either way), else `SessionHeld`.
fn register(reg: &mut impl Registry, id: RobotId, token: u64) -> (ErrorCode, Option<NonZeroU64>) {
    if reg.contains(&id) {
        return match reg.claim(&id, token) {
            Claim::Resumed(t) => (ErrorCode::RobotExists, Some(t)),
            Claim::Granted(t) => {
                tracing::info!(robot = id.as_str(), "session granted to a new client");
                (ErrorCode::RobotExists, Some(t))
            }
            Claim::Held => (ErrorCode::SessionHeld, None),
        };
    }
    if reg.count() >= reg.max_robots() {
        return (ErrorCode::TooManyRobots, None);
    }
    if reg.memory_exhausted() {
        return (ErrorCode::MemoryLimit, None);
    }
    match reg.register(id) {
        Ok(t) => (ErrorCode::Ok, Some(t)),
        Err(e) => {
            tracing::error!(robot = id.as_str(), "registering failed: {e}");
            (ErrorCode::Internal, None)
        }
    }
}

fn hint(reg: &mut impl Registry, req: &ControlRequest) -> ErrorCode {
    let Some(pose) = pose_from_wire(&req.pose) else {
        return ErrorCode::InvalidPose;
    };
    let sigma_ok = |s: f64| s.is_finite() && s > 0.0;
    if !(sigma_ok(req.sigma_xy) && sigma_ok(req.sigma_yaw)) {
        return ErrorCode::InvalidArgument;
    }
    let cmd = Command::Hint {
        pose,
        sigma_xy: req.sigma_xy,
        sigma_yaw: req.sigma_yaw,
    };
    if !reg.command(&req.robot_id, cmd) {
        return ErrorCode::UnknownRobot;
    }
    tracing::info!(robot = req.robot_id.as_str(), "initial-pose hint set");
    ErrorCode::Ok
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::session::Session;
    use std::collections::BTreeMap;
    use std::time::{Duration, Instant};

    /// Robots as a map from id to their session and the commands they received; tokens count up from 100.
    struct Fake {
        robots: BTreeMap<RobotId, (Session, Vec<Command>)>,
        errors: Vec<ErrorCode>,
        fail_register: bool,
        memory_exhausted: bool,
        lease: Duration,
        next_token: u64,
    }

    impl Default for Fake {
        fn default() -> Self {
            Self {
                robots: BTreeMap::new(),
                errors: Vec::new(),
                fail_register: false,
                memory_exhausted: false,
                lease: Duration::from_secs(60),
                next_token: 100,
            }
        }
    }

    impl Fake {
        fn fresh(&mut self) -> NonZeroU64 {
            self.next_token += 1;
            NonZeroU64::new(self.next_token).unwrap()
        }

        fn commands(&self, id: &str) -> &[Command] {
            &self.robots[&RobotId::new(id).unwrap()].1
        }
    }

    impl Registry for Fake {
        fn contains(&self, id: &RobotId) -> bool {
            self.robots.contains_key(id)
        }
        fn count(&self) -> usize {
            self.robots.len()
        }
        fn max_robots(&self) -> usize {
            2
        }
        fn memory_exhausted(&self) -> bool {
            self.memory_exhausted
        }
        fn register(&mut self, id: RobotId) -> Result<NonZeroU64, String> {
            if self.fail_register {
                return Err("no shared memory".into());
            }
            let t = self.fresh();
            self.robots
                .insert(id, (Session::held(t, Instant::now()), Vec::new()));
            Ok(t)
        }
        fn claim(&mut self, id: &RobotId, token: u64) -> Claim {
            let fresh = self.fresh();
            let lease = self.lease;
            let (session, _) = self.robots.get_mut(id).unwrap();
            session.claim(token, Instant::now(), lease, || fresh)
        }
        fn admits(&mut self, id: &RobotId, token: u64) -> bool {
            let (session, _) = self.robots.get_mut(id).unwrap();
            session.check(token, Instant::now())
        }
        fn unregister(&mut self, id: &RobotId) -> bool {
            self.robots.remove(id).is_some()
        }
        fn command(&mut self, id: &RobotId, cmd: Command) -> bool {
            self.robots.get_mut(id).map(|c| c.1.push(cmd)).is_some()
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
        fn note_error(&mut self, code: ErrorCode) {
            self.errors.push(code);
        }
    }

    fn req(kind: RequestKind, id: &str) -> ControlRequest {
        ControlRequest::new(kind, RobotId::new(id).unwrap(), 7)
    }

    /// A request carrying `token`.
    fn with(kind: RequestKind, id: &str, token: u64) -> ControlRequest {
        ControlRequest {
            session_token: token,
            ..req(kind, id)
        }
    }

    fn code(r: &ControlResponse) -> Option<ErrorCode> {
        ErrorCode::from_u32(r.error)
    }

    #[test]
    fn register_unregister_and_limits() {
        let mut f = Fake::default();
        let r = handle(&mut f, &req(RequestKind::Register, "a"));
        assert_eq!(
            (code(&r), r.robot_count, r.request_id, r.session_token),
            (Some(ErrorCode::Ok), 1, 7, 101)
        );
        // The holder registers again with its token: the same session.
        let r = handle(&mut f, &with(RequestKind::Register, "a", 101));
        assert_eq!(
            (code(&r), r.session_token),
            (Some(ErrorCode::RobotExists), 101)
        );
        // Another client (no token) while the holder is live: refused, and no token.
        let r = handle(&mut f, &req(RequestKind::Register, "a"));
        assert_eq!(
            (code(&r), r.session_token),
            (Some(ErrorCode::SessionHeld), 0)
        );
        let b_token = handle(&mut f, &req(RequestKind::Register, "b")).session_token;
        let r = handle(&mut f, &req(RequestKind::Register, "c"));
        assert_eq!(
            (code(&r), r.robot_count, r.session_token),
            (Some(ErrorCode::TooManyRobots), 0, 0)
        );
        let r = handle(&mut f, &req(RequestKind::Unregister, "a"));
        assert_eq!(code(&r), Some(ErrorCode::WrongSessionToken));
        assert!(f.contains(&RobotId::new("a").unwrap()));
        let r = handle(&mut f, &with(RequestKind::Unregister, "a", 101));
        assert_eq!((code(&r), r.robot_count), (Some(ErrorCode::Ok), 0));
        let r = handle(&mut f, &with(RequestKind::Unregister, "a", 101));
        assert_eq!(code(&r), Some(ErrorCode::UnknownRobot));
        // Over the memory bound: a new robot is refused, the registered one is still served.
        f.memory_exhausted = true;
        let r = handle(&mut f, &req(RequestKind::Register, "d"));
        assert_eq!(
            (code(&r), r.session_token),
            (Some(ErrorCode::MemoryLimit), 0)
        );
        assert!(!f.contains(&RobotId::new("d").unwrap()));
        let r = handle(&mut f, &with(RequestKind::ResetGlobal, "b", b_token));
        assert_eq!(code(&r), Some(ErrorCode::Ok));
        f.memory_exhausted = false;
        f.fail_register = true;
        let r = handle(&mut f, &req(RequestKind::Register, "d"));
        assert_eq!(code(&r), Some(ErrorCode::Internal));
        assert_eq!(
            f.errors,
            [
                ErrorCode::SessionHeld,
                ErrorCode::TooManyRobots,
                ErrorCode::WrongSessionToken,
                ErrorCode::UnknownRobot,
                ErrorCode::MemoryLimit,
                ErrorCode::Internal
            ]
        );
    }

    #[test]
    fn commands_reach_the_robot_and_bad_arguments_do_not() {
        let mut f = Fake::default();
        let t = handle(&mut f, &req(RequestKind::Register, "a")).session_token;
        let r = handle(&mut f, &with(RequestKind::ResetGlobal, "a", t));
        assert_eq!(code(&r), Some(ErrorCode::Ok));
        let mut h = with(RequestKind::SetPoseHint, "a", t);
        h.sigma_xy = 2.0;
        h.sigma_yaw = 0.3;
        assert_eq!(code(&handle(&mut f, &h)), Some(ErrorCode::Ok));
        let mut bad = h;
        bad.sigma_xy = f64::NAN;
        assert_eq!(
            code(&handle(&mut f, &bad)),
            Some(ErrorCode::InvalidArgument)
        );
        bad = h;
        bad.pose.orientation = [0.0; 4];
        assert_eq!(code(&handle(&mut f, &bad)), Some(ErrorCode::InvalidPose));
        let cmds = f.commands("a");
        assert_eq!(cmds.len(), 2, "{cmds:?}");
        assert_eq!(cmds[0], Command::ResetGlobal);
        assert!(matches!(cmds[1], Command::Hint { sigma_xy: 2.0, .. }));
        let r = handle(&mut f, &with(RequestKind::ResetGlobal, "ghost", t));
        assert_eq!(code(&r), Some(ErrorCode::UnknownRobot));
        let r = handle(&mut f, &with(RequestKind::SetPoseHint, "ghost", t));
        assert_eq!(code(&r), Some(ErrorCode::UnknownRobot));
    }

    #[test]
    fn another_clients_token_commands_nothing_and_takes_over_only_a_silent_robot() {
        let mut f = Fake::default();
        let a = handle(&mut f, &req(RequestKind::Register, "a")).session_token;
        let b = handle(&mut f, &req(RequestKind::Register, "b")).session_token;
        assert_ne!(a, b);
        // b's client sends requests for a, with its own token or none: refused, nothing reaches a.
        for token in [b, 0, a ^ 1] {
            let mut h = with(RequestKind::SetPoseHint, "a", token);
            h.sigma_xy = 1.0;
            h.sigma_yaw = 0.1;
            for r in [h, with(RequestKind::ResetGlobal, "a", token)] {
                let resp = handle(&mut f, &r);
                assert_eq!(
                    (code(&resp), resp.session_token),
                    (Some(ErrorCode::WrongSessionToken), 0)
                );
            }
        }
        assert!(f.commands("a").is_empty());
        assert_eq!(f.errors.len(), 6);
        // Once a's client has been silent for the lease, a register takes a over with a new token; the old
        // token stops working, the new one commands.
        f.lease = Duration::ZERO;
        let r = handle(&mut f, &req(RequestKind::Register, "a"));
        let new = r.session_token;
        assert_eq!(code(&r), Some(ErrorCode::RobotExists));
        assert!(new != 0 && new != a && new != b);
        let r = handle(&mut f, &with(RequestKind::ResetGlobal, "a", a));
        assert_eq!(code(&r), Some(ErrorCode::WrongSessionToken));
        let r = handle(&mut f, &with(RequestKind::ResetGlobal, "a", new));
        assert_eq!(code(&r), Some(ErrorCode::Ok));
        assert_eq!(f.commands("a"), [Command::ResetGlobal]);
        assert!(f.commands("b").is_empty());
    }

    #[test]
    fn garbage_is_answered_with_its_code() {
        let mut f = Fake::default();
        let mut r = req(RequestKind::Status, "a");
        r.protocol_version = PROTOCOL_VERSION + 1;
        assert_eq!(
            code(&handle(&mut f, &r)),
            Some(ErrorCode::ProtocolVersionMismatch)
        );
        let mut r = req(RequestKind::Status, "a");
        r.kind = 0xdead_beef;
        assert_eq!(code(&handle(&mut f, &r)), Some(ErrorCode::UnknownRequest));
        let mut r = req(RequestKind::ResetGlobal, "a");
        r.robot_id.bytes = [0xfe; 32];
        assert_eq!(code(&handle(&mut f, &r)), Some(ErrorCode::InvalidRobotId));
        assert_eq!(
            code(&handle(&mut f, &req(RequestKind::Status, "a"))),
            Some(ErrorCode::UnknownRobot)
        );
        // Status of every robot: the all-zero id; status needs no token.
        handle(&mut f, &req(RequestKind::Register, "a"));
        let mut all = req(RequestKind::Status, "a");
        all.robot_id.bytes = [0; 32];
        let r = handle(&mut f, &all);
        assert_eq!(
            (code(&r), r.robot_count, r.session_token),
            (Some(ErrorCode::Ok), 1, 0)
        );
        let r = handle(&mut f, &req(RequestKind::Status, "a"));
        assert_eq!((code(&r), r.robot_count), (Some(ErrorCode::Ok), 1));
        assert_eq!(f.errors.len(), 4);
    }
}
