//! The IPC thread's side of the fleet (`[zenoh]`): control queries that arrive over zenoh, what the key space
//! shows (daemons and owners coming and going, other daemons' statuses), takeovers of a dead daemon's robots,
//! and this daemon's statuses. The decisions are [`Fleet`]'s; this carries them out on the registry.

use super::*;
use crate::service::session::Claim;
use zenoh::query::Query;

/// How often each robot's status goes out on zenoh (the pose a takeover starts from is at most this old).
const STATUS_EVERY: Duration = Duration::from_millis(200);

/// The daemon's robots as a control query from zenoh sees them: a register creates a remote robot, and a robot
/// of this host's iceoryx2 cannot be claimed from the network.
struct Remote<'a>(&'a mut State);

impl control::Registry for Remote<'_> {
    fn contains(&self, id: &RobotId) -> bool {
        control::Registry::contains(self.0, id)
    }

    fn count(&self) -> usize {
        control::Registry::count(self.0)
    }

    fn max_robots(&self) -> usize {
        control::Registry::max_robots(self.0)
    }

    fn memory_exhausted(&self) -> bool {
        control::Registry::memory_exhausted(self.0)
    }

    fn register(&mut self, id: RobotId) -> Result<NonZeroU64, String> {
        let token = new_token();
        let session = Session::held(token, Instant::now());
        State::register(self.0, id, session, true).map_err(|e| e.to_string())?;
        Ok(token)
    }

    fn claim(&mut self, id: &RobotId, token: u64) -> Claim {
        if self.0.robots.get(id).is_some_and(|p| !p.is_remote()) {
            return Claim::Held;
        }
        control::Registry::claim(self.0, id, token)
    }

    fn admits(&mut self, id: &RobotId, token: u64) -> bool {
        control::Registry::admits(self.0, id, token)
    }

    fn unregister(&mut self, id: &RobotId) -> bool {
        control::Registry::unregister(self.0, id)
    }

    fn command(&mut self, id: &RobotId, cmd: Command) -> bool {
        control::Registry::command(self.0, id, cmd)
    }

    fn status(&self, req: &ControlRequest, only: Option<RobotId>) -> ControlResponse {
        control::Registry::status(self.0, req, only)
    }

    fn note_error(&mut self, code: ErrorCode) {
        control::Registry::note_error(self.0, code)
    }

    fn note_served(&mut self) {
        control::Registry::note_served(self.0)
    }
}

impl State {
    /// Remote robots this daemon owns: its load in the fleet.
    fn remote_load(&self) -> usize {
        self.robots.iter().filter(|(_, p)| p.is_remote()).count()
    }

    /// Takes what zenoh delivered: the key space's changes first, then the control queries.
    pub(super) fn drain_fleet(&mut self) {
        let Some(f) = self.fleet.as_mut() else {
            return;
        };
        let (events, queries) = (f.link.take_events(), f.link.take_queries());
        let now = Instant::now();
        let robots = &self.robots;
        let mine = |r: &RobotId| robots.get(r).is_some_and(RobotPorts::is_remote);
        let actions: Vec<Action> = events
            .into_iter()
            .filter_map(|e| f.view.observe(e, now, mine))
            .collect();
        for a in actions {
            self.apply_fleet(a);
        }
        for q in queries {
            self.answer_query(q);
        }
    }

    /// Answers a control query when this daemon is the one to: for a robot it serves, for a robot nobody owns
    /// when it is the one to take it (or to say the robot is unknown), and for every fleet-wide status query.
    /// Another daemon's query is dropped unanswered, which ends it here.
    fn answer_query(&mut self, q: Query) {
        let load = self.remote_load();
        let Some(f) = &self.fleet else {
            return;
        };
        let bytes = q.payload().map(|p| p.to_bytes().into_owned());
        let request = decode_request(bytes.as_deref().unwrap_or_default());
        let req = match request {
            Ok(r) => r,
            Err(code) => {
                // No robot to route it by: the daemon that would take a new robot answers.
                if f.view.chosen(load) == f.view.me() {
                    self.rejections.control(code);
                    link::reply(&q, &ControlResponse::answering(0, 0, code));
                }
                return;
            }
        };
        let fleet_wide = req.robot_id.bytes.iter().all(|&b| b == 0);
        let serves = fleet_wide
            || self.robots.contains(&req.robot_id)
            || f.view.decide(&req.robot_id, load) == Decision::Serve;
        if !serves {
            return;
        }
        let response = control::handle(&mut Remote(self), &req);
        self.requests_served += 1;
        link::reply(&q, &response);
    }

    /// The fleet tick: takes over the orphans dealt to this daemon, and publishes the statuses when due.
    pub(super) fn fleet_tick(&mut self) {
        let load = self.remote_load();
        let Some(f) = self.fleet.as_mut() else {
            return;
        };
        let now = Instant::now();
        let status_due = now.saturating_duration_since(f.statuses_at) >= STATUS_EVERY;
        if status_due {
            f.statuses_at = now;
        }
        let robots = &self.robots;
        let actions = f.view.tick(now, load, |r| robots.contains(r));
        for a in actions {
            self.apply_fleet(a);
        }
        if status_due {
            self.publish_statuses();
        }
    }

    /// Each robot's status on zenoh, with this daemon's id and, for a remote robot, its session (so that the
    /// daemon that takes it over lets its client go on; a local robot's session never leaves the host).
    fn publish_statuses(&self) {
        for (_, p) in self.robots.iter() {
            let Some(status) = &p.status else {
                continue;
            };
            let token = match p.is_remote() {
                true => p.session.token().map_or(0, NonZeroU64::get),
                false => 0,
            };
            status.send(&p.robot.snapshot(), token);
        }
    }

    /// Carries out what the fleet decided.
    fn apply_fleet(&mut self, action: Action) {
        match action {
            Action::TakeOver { robot, pose, token } => self.take_over(robot, pose, token),
            Action::Release { robot, to } => {
                if self.robots.get(&robot).is_some_and(RobotPorts::is_remote) {
                    self.robots.remove(&robot);
                    self.control.metrics().remove(robot.as_str());
                    tracing::warn!(
                        robot = robot.as_str(),
                        "daemon {to} owns this robot too and keeps it: released here"
                    );
                }
            }
        }
    }

    /// Serves a robot whose daemon left the fleet: its session goes on (its client's messages carry the same
    /// token), and its last published pose is a prior to verify, as a takeover by a new client is.
    fn take_over(&mut self, robot: RobotId, pose: Option<Pose>, token: Option<NonZeroU64>) {
        let name = robot.as_str();
        let session = token.map_or(Session::Open, |token| Session::Restored { token });
        if let Err(e) = self.register(robot, session, true) {
            tracing::warn!(
                robot = name,
                "taking over from a daemon that left failed: {e}"
            );
            return;
        }
        let (sigma_xy, sigma_yaw) = (self.config.resume.sigma_xy, self.config.resume.sigma_yaw);
        if let (Some(pose), Some(p)) = (pose, self.robots.get(&robot)) {
            p.robot.command(Command::Hint {
                pose,
                sigma_xy,
                sigma_yaw,
            });
            p.robot.schedule(&self.pool);
        }
        let from = match pose {
            Some(p) => format!(
                "from its last published pose ({:.1}, {:.1}), converging until confirmed",
                p.translation.x, p.translation.y
            ),
            None => "in global localization (no pose was published)".into(),
        };
        tracing::info!(
            robot = name,
            "taken over from a daemon that left the fleet, {from}"
        );
    }
}
