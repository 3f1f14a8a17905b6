//! Which daemon of a fleet owns which remote robot: a pure state machine over what the zenoh key space shows
//! (daemons' and owners' liveliness tokens, the owners' status samples), stepped by [`Fleet::observe`] and
//! [`Fleet::tick`], answering with [`Action`]s and [`Decision`]s. No I/O and no clock: the caller passes `now`.
//!
//! The rules, which every daemon applies to the same view and so agrees on:
//! - A robot nobody owns goes to the least loaded daemon (the fewest robots owned; ties to the smaller id).
//! - A robot somebody owns stays with it: a daemon that joins or rejoins takes no robot away.
//! - A robot whose owner's token vanished is an orphan. After `settle` (so that the dead daemon's own token is
//!   gone from every view as well), the least loaded live daemon takes it over, from its last published pose
//!   and session.
//! - Two owners at once (two daemons that registered the same robot before either saw the other's token): the
//!   smaller id keeps it, the other releases it.

use crate::geometry::Pose;
use mcl_dlf_proto::RobotId;
use std::collections::{BTreeMap, BTreeSet};
use std::num::NonZeroU64;
use std::time::{Duration, Instant};

/// A daemon of the fleet: its zenoh id, as text.
pub(crate) type DaemonId = String;

/// What the key space showed.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Event {
    /// A daemon's liveliness token appeared.
    DaemonUp(DaemonId),
    /// A daemon's liveliness token vanished (it stopped, died or lost the network).
    DaemonDown(DaemonId),
    /// A daemon declared that it owns a robot.
    OwnerUp(RobotId, DaemonId),
    /// A daemon's ownership token of a robot vanished.
    OwnerDown(RobotId, DaemonId),
    /// A daemon published a robot's status: its latest fused pose and its session.
    Status {
        /// The robot.
        robot: RobotId,
        /// The daemon that published it.
        daemon: DaemonId,
        /// The latest fused pose in `map`, when the robot has one.
        pose: Option<Pose>,
        /// The robot's session token (0: none).
        token: u64,
    },
}

/// What this daemon must do.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Action {
    /// Serve `robot` from now on: its owner is gone and this daemon is the one to take it.
    TakeOver {
        /// The robot.
        robot: RobotId,
        /// Its last published pose, the prior to verify (none: global localization).
        pose: Option<Pose>,
        /// Its session, so that its client goes on with no change (none: the client registers again).
        token: Option<NonZeroU64>,
    },
    /// Stop serving `robot`: `to` owns it too and keeps it.
    Release {
        /// The robot.
        robot: RobotId,
        /// The daemon that keeps it.
        to: DaemonId,
    },
}

/// Who answers a control request for a robot this daemon does not serve.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum Decision {
    /// This daemon: the robot is its own, or nobody owns it and this daemon is the one to take it.
    Serve,
    /// Another daemon, which owns the robot or is the one to take it.
    Other(DaemonId),
}

/// The latest status another daemon published for a robot.
#[derive(Debug, Clone, PartialEq)]
struct Seen {
    pose: Option<Pose>,
    token: u64,
}

/// The fleet as this daemon sees it.
#[derive(Debug)]
pub(crate) struct Fleet {
    me: DaemonId,
    settle: Duration,
    takeover: bool,
    /// The other live daemons.
    daemons: BTreeSet<DaemonId>,
    /// Each robot's owners (more than one only in a split-brain moment), this daemon's own tokens excluded.
    owners: BTreeMap<RobotId, BTreeSet<DaemonId>>,
    /// The latest status of each robot other daemons serve.
    seen: BTreeMap<RobotId, Seen>,
    /// Robots whose last owner vanished, and when.
    orphans: BTreeMap<RobotId, Instant>,
}

impl Fleet {
    /// The view of daemon `me`; orphans are taken over after `settle` when `takeover` is on.
    pub(crate) fn new(me: DaemonId, settle: Duration, takeover: bool) -> Self {
        Self {
            me,
            settle,
            takeover,
            daemons: BTreeSet::new(),
            owners: BTreeMap::new(),
            seen: BTreeMap::new(),
            orphans: BTreeMap::new(),
        }
    }

    /// This daemon's id.
    pub(crate) fn me(&self) -> &str {
        &self.me
    }

    /// Robots another daemon owns.
    fn load_of(&self, daemon: &str) -> usize {
        self.owners.values().filter(|o| o.contains(daemon)).count()
    }

    /// The daemon that takes the next unowned robot, when this one holds `my_load` robots.
    pub(crate) fn chosen(&self, my_load: usize) -> &str {
        let mut best = (my_load, self.me.as_str());
        for d in &self.daemons {
            let candidate = (self.load_of(d), d.as_str());
            if candidate < best {
                best = candidate;
            }
        }
        best.1
    }

    /// Who answers a request for `robot`, which this daemon does not serve, when it holds `my_load` robots.
    pub(crate) fn decide(&self, robot: &RobotId, my_load: usize) -> Decision {
        if let Some(owner) = self.owners.get(robot).and_then(|o| o.first()) {
            return Decision::Other(owner.clone());
        }
        let chosen = self.chosen(my_load);
        if chosen == self.me {
            Decision::Serve
        } else {
            Decision::Other(chosen.to_string())
        }
    }

    /// Applies what the key space showed. `mine` tells whether this daemon serves a robot.
    pub(crate) fn observe(
        &mut self,
        event: Event,
        now: Instant,
        mine: impl Fn(&RobotId) -> bool,
    ) -> Option<Action> {
        match event {
            Event::DaemonUp(d) if d != self.me => {
                self.daemons.insert(d);
            }
            Event::DaemonDown(d) => {
                self.daemons.remove(&d);
            }
            Event::OwnerUp(robot, d) if d != self.me => {
                self.orphans.remove(&robot);
                let owners = self.owners.entry(robot).or_default();
                owners.insert(d.clone());
                if mine(&robot) && d < self.me {
                    return Some(Action::Release { robot, to: d });
                }
            }
            Event::OwnerDown(robot, d) if d != self.me => {
                let owners = self.owners.get_mut(&robot)?;
                owners.remove(&d);
                if owners.is_empty() {
                    self.owners.remove(&robot);
                    if self.takeover && !mine(&robot) {
                        self.orphans.insert(robot, now);
                    }
                }
            }
            Event::Status {
                robot,
                daemon,
                pose,
                token,
            } if daemon != self.me => {
                self.seen.insert(robot, Seen { pose, token });
            }
            _ => {}
        }
        None
    }

    /// The takeovers due at `now`: orphans older than `settle` that nobody has claimed since. They are dealt out
    /// in robot order, each to the least loaded live daemon counting those dealt before it, as every daemon
    /// with the same view deals them; this daemon (holding `my_load` robots) takes those dealt to it.
    pub(crate) fn tick(
        &mut self,
        now: Instant,
        my_load: usize,
        mine: impl Fn(&RobotId) -> bool,
    ) -> Vec<Action> {
        let due: Vec<RobotId> = self
            .orphans
            .iter()
            .filter(|(_, since)| now.saturating_duration_since(**since) >= self.settle)
            .map(|(r, _)| *r)
            .collect();
        let mut loads: BTreeMap<&str, usize> = self
            .daemons
            .iter()
            .map(|d| (d.as_str(), self.load_of(d)))
            .collect();
        loads.insert(self.me.as_str(), my_load);
        let mut dealt = Vec::new();
        for &robot in &due {
            self.orphans.remove(&robot);
            if mine(&robot) || self.owners.contains_key(&robot) {
                continue;
            }
            let Some((&to, _)) = loads.iter().min_by_key(|(d, load)| (**load, **d)) else {
                continue;
            };
            if let Some(load) = loads.get_mut(to) {
                *load += 1;
            }
            dealt.push((robot, to == self.me));
        }
        let mut actions = Vec::new();
        for (robot, to_me) in dealt {
            let seen = self.seen.remove(&robot);
            if to_me {
                actions.push(Action::TakeOver {
                    robot,
                    pose: seen.as_ref().and_then(|s| s.pose),
                    token: seen.and_then(|s| NonZeroU64::new(s.token)),
                });
            }
        }
        actions
    }

    /// Whether an orphan waits for its settle time.
    #[cfg(test)]
    pub(crate) fn has_orphans(&self) -> bool {
        !self.orphans.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose_from_xy_yaw;

    fn id(s: &str) -> RobotId {
        RobotId::new(s).unwrap()
    }

    fn fleet(me: &str) -> Fleet {
        Fleet::new(me.into(), Duration::from_millis(300), true)
    }

    const NONE: fn(&RobotId) -> bool = |_| false;

    #[test]
    fn unowned_robots_go_to_the_least_loaded_daemon_ties_to_the_smaller_id() {
        let t = Instant::now();
        let mut b = fleet("b");
        assert_eq!(b.decide(&id("r1"), 0), Decision::Serve, "alone, b serves");
        b.observe(Event::DaemonUp("a".into()), t, NONE);
        assert_eq!(b.decide(&id("r1"), 0), Decision::Other("a".into()));
        // a owns one robot: b, with none, takes the next.
        b.observe(Event::OwnerUp(id("r1"), "a".into()), t, NONE);
        assert_eq!(b.decide(&id("r2"), 0), Decision::Serve);
        // r1 stays a's whatever the load.
        assert_eq!(b.decide(&id("r1"), 0), Decision::Other("a".into()));
        // b with two robots: a (one) takes the next.
        assert_eq!(b.decide(&id("r3"), 2), Decision::Other("a".into()));
        // The same view from a's side agrees.
        let mut a = fleet("a");
        a.observe(Event::DaemonUp("b".into()), t, NONE);
        assert_eq!(a.decide(&id("r2"), 1), Decision::Other("b".into()));
        assert_eq!(a.chosen(0), "a");
    }

    #[test]
    fn a_dead_owners_robot_is_taken_once_after_settling_by_the_least_loaded_with_its_pose_and_session()
     {
        let t = Instant::now();
        let pose = pose_from_xy_yaw(3.0, 4.0, 0.5);
        let (mut b, mut c) = (fleet("b"), fleet("c"));
        for f in [&mut b, &mut c] {
            for d in ["a", "b", "c"] {
                f.observe(Event::DaemonUp(d.into()), t, NONE);
            }
            f.observe(Event::OwnerUp(id("r1"), "a".into()), t, NONE);
            f.observe(Event::OwnerUp(id("r2"), "a".into()), t, NONE);
            f.observe(
                Event::Status {
                    robot: id("r1"),
                    daemon: "a".into(),
                    pose: Some(pose),
                    token: 77,
                },
                t,
                NONE,
            );
        }
        // a dies: its robot tokens vanish, then its daemon token.
        for f in [&mut b, &mut c] {
            f.observe(Event::OwnerDown(id("r1"), "a".into()), t, NONE);
            f.observe(Event::OwnerDown(id("r2"), "a".into()), t, NONE);
            f.observe(Event::DaemonDown("a".into()), t, NONE);
            assert!(f.has_orphans());
            assert!(
                f.tick(t + Duration::from_millis(100), 0, NONE).is_empty(),
                "too soon"
            );
        }
        let later = t + Duration::from_millis(400);
        // b and c hold nothing: b (smaller id) takes r1, then c (now less loaded) takes r2.
        let taken_b = b.tick(later, 0, NONE);
        let taken_c = c.tick(later, 0, NONE);
        assert_eq!(
            taken_b,
            vec![Action::TakeOver {
                robot: id("r1"),
                pose: Some(pose),
                token: NonZeroU64::new(77),
            }]
        );
        assert_eq!(
            taken_c,
            vec![Action::TakeOver {
                robot: id("r2"),
                pose: None,
                token: None,
            }]
        );
        assert!(!b.has_orphans() && !c.has_orphans());
    }

    #[test]
    fn a_rejoining_daemon_takes_nothing_and_a_claimed_orphan_is_left_alone() {
        let t = Instant::now();
        let mut a = fleet("a");
        a.observe(Event::DaemonUp("b".into()), t, NONE);
        a.observe(Event::OwnerUp(id("r1"), "b".into()), t, NONE);
        // a, with no robots and the smaller id, still does not take b's robot.
        assert_eq!(a.decide(&id("r1"), 0), Decision::Other("b".into()));
        assert!(a.tick(t + Duration::from_secs(5), 0, NONE).is_empty());
        // An orphan that another daemon claims within the settle time is not taken.
        a.observe(Event::OwnerDown(id("r1"), "b".into()), t, NONE);
        a.observe(Event::OwnerUp(id("r1"), "c".into()), t, NONE);
        assert!(a.tick(t + Duration::from_secs(5), 0, NONE).is_empty());
        // Nor one this daemon serves already, nor any when takeover is off.
        let mut off = Fleet::new("a".into(), Duration::ZERO, false);
        off.observe(Event::OwnerUp(id("r2"), "b".into()), t, NONE);
        off.observe(Event::OwnerDown(id("r2"), "b".into()), t, NONE);
        assert!(off.tick(t, 0, NONE).is_empty());
    }

    #[test]
    fn two_owners_at_once_leave_the_robot_with_the_smaller_id() {
        let t = Instant::now();
        let mine = |r: &RobotId| *r == id("r1");
        let mut b = fleet("b");
        assert_eq!(
            b.observe(Event::OwnerUp(id("r1"), "a".into()), t, mine),
            Some(Action::Release {
                robot: id("r1"),
                to: "a".into()
            })
        );
        let mut a = fleet("a");
        assert_eq!(
            a.observe(Event::OwnerUp(id("r1"), "b".into()), t, mine),
            None
        );
        // Own tokens and own statuses change nothing.
        assert_eq!(
            a.observe(Event::OwnerUp(id("r9"), "a".into()), t, NONE),
            None
        );
        assert_eq!(a.decide(&id("r9"), 0), Decision::Serve);
    }
}
