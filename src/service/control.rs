//! The control protocol: [`handle`] answers one [`ControlRequest`] against a [`Registry`] of robots. It checks
//! every field (any byte pattern is a valid request) and decides; the registry carries the decision out (the
//! daemon's creates iceoryx2 services, the tests' is a map). No IPC here.

use super::robot::Command;
use super::wire::pose_from_wire;
use mcl_dlf_proto::{
    ControlRequest, ControlResponse, ErrorCode, PROTOCOL_VERSION, RequestKind, RobotId,
};

/// What the control protocol needs from the robots it manages.
pub trait Registry {
    /// Whether `id` is registered.
    fn contains(&self, id: &RobotId) -> bool;
    /// Robots registered.
    fn count(&self) -> usize;
    /// Most robots served at once.
    fn max_robots(&self) -> usize;
    /// Registers `id` (not registered yet, below the limit); the error says why it failed.
    fn register(&mut self, id: RobotId) -> Result<(), String>;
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
    let code = act(reg, kind, req);
    if code != ErrorCode::Ok {
        reg.note_error(code);
    }
    let mut r = reg.status(req, Some(id));
    r.error = code as u32;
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

/// Carries out a checked request other than a status request.
fn act(reg: &mut impl Registry, kind: RequestKind, req: &ControlRequest) -> ErrorCode {
    let id = req.robot_id;
    match kind {
        RequestKind::Register if reg.contains(&id) => ErrorCode::RobotExists,
        RequestKind::Register if reg.count() >= reg.max_robots() => ErrorCode::TooManyRobots,
        RequestKind::Register => match reg.register(id) {
            Ok(()) => ErrorCode::Ok,
            Err(e) => {
                tracing::error!(robot = id.as_str(), "registering failed: {e}");
                ErrorCode::Internal
            }
        },
        RequestKind::Unregister if reg.unregister(&id) => ErrorCode::Ok,
        RequestKind::ResetGlobal if reg.command(&id, Command::ResetGlobal) => {
            tracing::info!(robot = id.as_str(), "reset to global localization");
            ErrorCode::Ok
        }
        RequestKind::SetPoseHint if reg.contains(&id) => hint(reg, req),
        RequestKind::Unregister
        | RequestKind::ResetGlobal
        | RequestKind::SetPoseHint
        | RequestKind::Status => ErrorCode::UnknownRobot,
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
    use std::collections::BTreeMap;

    /// Robots as a map from id to the commands they received.
    #[derive(Default)]
    struct Fake {
        robots: BTreeMap<RobotId, Vec<Command>>,
        errors: Vec<ErrorCode>,
        fail_register: bool,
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
        fn register(&mut self, id: RobotId) -> Result<(), String> {
            if self.fail_register {
                return Err("no shared memory".into());
            }
            self.robots.insert(id, Vec::new());
            Ok(())
        }
        fn unregister(&mut self, id: &RobotId) -> bool {
            self.robots.remove(id).is_some()
        }
        fn command(&mut self, id: &RobotId, cmd: Command) -> bool {
            self.robots.get_mut(id).map(|c| c.push(cmd)).is_some()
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

    fn code(r: &ControlResponse) -> Option<ErrorCode> {
        ErrorCode::from_u32(r.error)
    }

    #[test]
    fn register_unregister_and_limits() {
        let mut f = Fake::default();
        let r = handle(&mut f, &req(RequestKind::Register, "a"));
        assert_eq!(
            (code(&r), r.robot_count, r.request_id),
            (Some(ErrorCode::Ok), 1, 7)
        );
        let r = handle(&mut f, &req(RequestKind::Register, "a"));
        assert_eq!(code(&r), Some(ErrorCode::RobotExists));
        handle(&mut f, &req(RequestKind::Register, "b"));
        let r = handle(&mut f, &req(RequestKind::Register, "c"));
        assert_eq!(
            (code(&r), r.robot_count),
            (Some(ErrorCode::TooManyRobots), 0)
        );
        let r = handle(&mut f, &req(RequestKind::Unregister, "a"));
        assert_eq!((code(&r), r.robot_count), (Some(ErrorCode::Ok), 0));
        let r = handle(&mut f, &req(RequestKind::Unregister, "a"));
        assert_eq!(code(&r), Some(ErrorCode::UnknownRobot));
        f.fail_register = true;
        let r = handle(&mut f, &req(RequestKind::Register, "d"));
        assert_eq!(code(&r), Some(ErrorCode::Internal));
        assert_eq!(
            f.errors,
            [
                ErrorCode::RobotExists,
                ErrorCode::TooManyRobots,
                ErrorCode::UnknownRobot,
                ErrorCode::Internal
            ]
        );
    }

    #[test]
    fn commands_reach_the_robot_and_bad_arguments_do_not() {
        let mut f = Fake::default();
        handle(&mut f, &req(RequestKind::Register, "a"));
        let r = handle(&mut f, &req(RequestKind::ResetGlobal, "a"));
        assert_eq!(code(&r), Some(ErrorCode::Ok));
        let mut h = req(RequestKind::SetPoseHint, "a");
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
        let cmds = &f.robots[&RobotId::new("a").unwrap()];
        assert_eq!(cmds.len(), 2, "{cmds:?}");
        assert_eq!(cmds[0], Command::ResetGlobal);
        assert!(matches!(cmds[1], Command::Hint { sigma_xy: 2.0, .. }));
        let r = handle(&mut f, &req(RequestKind::ResetGlobal, "ghost"));
        assert_eq!(code(&r), Some(ErrorCode::UnknownRobot));
        let r = handle(&mut f, &req(RequestKind::SetPoseHint, "ghost"));
        assert_eq!(code(&r), Some(ErrorCode::UnknownRobot));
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
        // Status of every robot: the all-zero id.
        handle(&mut f, &req(RequestKind::Register, "a"));
        let mut all = req(RequestKind::Status, "a");
        all.robot_id.bytes = [0; 32];
        let r = handle(&mut f, &all);
        assert_eq!((code(&r), r.robot_count), (Some(ErrorCode::Ok), 1));
        assert_eq!(f.errors.len(), 4);
    }
}
