//! The tracking state machine of one robot: what an update's evidence (particle convergence, place-recognition
//! support, the fine registration, a relocalization candidate, the odometry since the previous update) means for
//! its status. Pure: no scans, no filter, no I/O. The localizer gathers the [`Evidence`], calls
//! [`Tracker::step`], and carries out the [`Action`] it gets back (re-seed the particles, re-initialise them).
//!
//! States and their data:
//! - `Initializing`: no update yet, or after a reset.
//! - `Converging { rejections }`: updates run, not tracked yet; `rejections` consecutive fine registrations at
//!   the estimate were rejected (enough of them re-initialise the filter: it converged on a look-alike).
//! - `Tracking { unsupported, confirmed }`: tracked; `unsupported` consecutive updates were contradicted (no
//!   support, and place recognition matched elsewhere), `confirmed`: the last update had support. A track
//!   without support at its last update reports `unconfirmed`.
//! - `Lost`: the track was dropped (re-initialised globally unless configured otherwise).
//! - `Relocalizing { candidate, votes, .. }`: a place away from the estimate was verified by registration
//!   `votes` times in a row, each agreeing with the previous one moved by odometry.
//! - `VerifyingHint { hint, checks, misses }`: the filter started from a pose hint; each fix is checked until
//!   the hint is verified or refused. A fix agrees when place recognition has a top match near it or the fine
//!   registration at it was accepted.

use crate::geometry::{Pose, wrap_angle, yaw_of};

/// Fixes after a pose hint that are checked against global place recognition, at most.
pub const HINT_CHECKS: usize = 6;
/// A hint is refused when this many of its checked fixes have no top-[`HINT_TOP_K`] match nearby.
pub const HINT_MISSES: usize = 4;
/// Global matches consulted per checked fix.
pub const HINT_TOP_K: usize = 5;
/// A checked fix agrees with place recognition when a top match lies within this distance, metres.
pub const HINT_RADIUS_M: f64 = 10.0;
/// A fix farther than this from every map node is off the map, metres: neither registration nor place recognition
/// can check a hint there.
pub const OFF_MAP_M: f64 = 5.0;
/// Off-map fixes a hint may drive through unchecked (it stays `converging`); beyond them they count as misses, so
/// that a wrong hint off the map is still refused.
pub const HINT_OFF_MAP_UPDATES: usize = 50;
/// Consecutive off-map updates a tracked robot may drive through on dead reckoning from its last fix (it reports
/// `unconfirmed`, and the updates do not count as unconverged); beyond them the usual rules apply, so that a
/// robot that never comes back to the map is still lost.
pub const TRACK_OFF_MAP_UPDATES: usize = 50;

/// Two map poses of the robot agree: within 1.5 m and 0.2 rad (odometry drift over an update plus the fine
/// stage's error, with margin; a wrong place is metres or a large turn away).
pub fn poses_agree(a: &Pose, b: &Pose) -> bool {
    let d = a.translation.vector.xy() - b.translation.vector.xy();
    d.norm() <= 1.5 && wrap_angle(yaw_of(a) - yaw_of(b)).abs() <= 0.2
}

/// The rules of the machine (from [`super::LocalizerConfig`] and the fine stage in use).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerRules {
    /// Consecutive non-converged updates after which a tracked robot is lost.
    pub lost_after_updates: usize,
    /// Consecutive tracked updates without support after which the robot is lost (0: never).
    pub lost_after_unsupported: usize,
    /// Consecutive consistent accepted fine fixes that count as convergence (0: only the particles decide).
    pub confirm_tracking_after: usize,
    /// Consistent verified candidates that relocalize a tracked robot (0: no relocalization for any robot; one
    /// without a track relocalizes at its first).
    pub relocalize_after: usize,
    /// Re-initialise globally when the robot becomes lost.
    pub reinit_when_lost: bool,
    /// Consecutive rejected fine registrations of an untracked robot after which the filter is re-initialised
    /// globally (0: never).
    pub reinit_after_rejections: usize,
    /// A fine method runs: entering `tracking` then also needs the registration to agree.
    pub fine_runs: bool,
    /// Updates for which the last accepted fine fix, moved by the odometry since, stays the track's reference
    /// (0: only the previous update's fix): a later fix that agrees with it continues its streak, a tracked
    /// robot's fix that does not is a jump (see [`Tracker::step`]), and ICP starts there first.
    pub fix_memory_updates: usize,
}

/// What one update produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Evidence {
    /// The particle cloud has converged (spread and cluster weight).
    pub converged: bool,
    /// The map pose of the accepted fine registration at the estimate.
    pub fine_pose: Option<Pose>,
    /// The fine registration at the estimate ran and was rejected.
    pub fine_rejected: bool,
    /// What place recognition says about the estimate.
    pub recognition: Recognition,
    /// The odometry increment since the previous update (`T_prev⁻¹ · T_now`).
    pub increment: Pose,
    /// A place away from the estimate verified by an accepted registration (only looked for when
    /// [`Tracker::wants_candidate`] says so).
    pub candidate: Option<Pose>,
    /// Place recognition has a top match near the fix (consulted while verifying a hint).
    pub hint_agrees: bool,
    /// The fix is farther than [`OFF_MAP_M`] from every map node.
    pub off_map: bool,
}

impl Evidence {
    /// Evidence of a converged update supported by place recognition, with no fine stage (the tests' tables).
    #[cfg(test)]
    pub fn coarse(converged: bool, recognition: Recognition) -> Self {
        Self {
            converged,
            fine_pose: None,
            fine_rejected: false,
            recognition,
            increment: Pose::identity(),
            candidate: None,
            hint_agrees: true,
            off_map: false,
        }
    }
}

/// How an update's accepted fine pose relates to the track's last fix moved by odometry.
#[derive(Debug, Clone, Copy, PartialEq)]
enum FineRelation {
    /// No accepted fine pose.
    None,
    /// A fine pose that supports the estimate (it agrees with the recalled fix, or there is none to compare).
    Supports(Pose),
    /// A tracked robot's fine pose away from its recalled fix: the robot was carried off (or the registration
    /// found a look-alike), evidence against the track and a relocalization vote for the new place.
    Jumps(Pose),
}

impl FineRelation {
    fn support(self) -> Option<Pose> {
        match self {
            Self::Supports(p) => Some(p),
            _ => None,
        }
    }

    /// Support: a fine pose that agrees, or a place-recognition match near the estimate (a jump is neither).
    fn supported(self, e: &Evidence) -> bool {
        match self {
            Self::Supports(_) => true,
            Self::Jumps(_) => false,
            Self::None => e.recognition == Recognition::Here,
        }
    }

    /// Contradicted: a jump, or no fine pose while place recognition is sure of a place elsewhere (a
    /// kidnapped robot).
    fn contradicts(self, e: &Evidence) -> bool {
        match self {
            Self::Supports(_) => false,
            Self::Jumps(_) => true,
            Self::None => e.recognition == Recognition::Elsewhere,
        }
    }
}

/// The last accepted fine fix of the track, moved by the odometry since.
#[derive(Debug, Clone, Copy, PartialEq)]
struct FixMemory {
    /// The map pose of the robot: the fix moved by the odometry of the updates since.
    pose: Pose,
    /// Consecutive consistent accepted fixes that led to it.
    streak: usize,
    /// Updates since it was accepted.
    age: usize,
}

/// What place recognition says about the estimate: the query's best matches within the support distance in
/// descriptor space (calibrated from the map), and where they lie.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Recognition {
    /// A match lies near the estimate: support.
    Here,
    /// Matches exist, all away from the estimate: evidence against it.
    Elsewhere,
    /// No match is close enough in descriptor space: the scene is not on the map (off the map, or changed
    /// beyond recognition): evidence neither way.
    Nowhere,
}

/// The state, with the data that belongs to it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum State {
    /// No update yet, or after a reset.
    Initializing,
    /// Updates run; not tracked yet.
    Converging {
        /// Consecutive updates whose fine registration at the estimate ran and was rejected.
        rejections: usize,
    },
    /// Tracked; consecutive updates without support so far.
    Tracking {
        /// Consecutive contradicted updates (no support, place recognition sure of a place elsewhere); an
        /// unrecognised update leaves the count as it is.
        unsupported: usize,
        /// The last update had support (an accepted fine pose, or a match near the estimate).
        confirmed: bool,
    },
    /// The track was dropped.
    Lost,
    /// A verified place away from the estimate, confirmed `votes` times in a row.
    Relocalizing {
        /// The map pose of the scan at the verified place.
        candidate: Pose,
        /// Consecutive consistent verifications.
        votes: usize,
        /// Whether the robot was tracked meanwhile (and its unsupported count).
        tracked: Option<usize>,
    },
    /// Started from a pose hint, which place recognition is checked against.
    VerifyingHint {
        /// The hint.
        hint: Pose,
        /// Fixes checked.
        checks: usize,
        /// Checked fixes without a nearby place-recognition match.
        misses: usize,
        /// Fixes off the map, left unchecked.
        off_map: usize,
    },
}

/// What the localizer must do after a step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Action {
    /// Nothing beyond publishing the fix.
    None,
    /// Re-seed the particles at this verified map pose (relocalization); the fix becomes that registration.
    Reseed(Pose),
    /// Re-initialise the particles over the whole map (lost).
    ReinitGlobal,
    /// The pose hint was refused: re-initialise globally and do not publish this fix.
    RefuseHint {
        /// Fixes checked.
        checks: usize,
        /// Of which without a nearby match.
        misses: usize,
    },
}

/// The outcome of one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// The status to report for this update.
    pub status: super::Status,
    /// What to do.
    pub action: Action,
}

/// The tracking state machine.
#[derive(Debug, Clone, PartialEq)]
pub struct Tracker {
    rules: TrackerRules,
    state: State,
    /// Consecutive non-converged updates.
    not_converged: usize,
    /// The last accepted fine fix of the track, moved by odometry.
    fine: Option<FixMemory>,
    /// Consecutive updates of a tracked robot held off the map (dead-reckoned from its last fix).
    held_off_map: usize,
    /// Whether the last step held a tracked robot off the map ([`Tracker::hold_track`]).
    held_last: bool,
}

/// The status-defining part of a step, before relocalization and the hint check.
struct Base {
    status: super::Status,
    /// Consecutive rejected fine registrations while not tracked, this update included.
    rejections: usize,
    unsupported: usize,
    confirmed: bool,
    not_converged: usize,
    fine: Option<FixMemory>,
    /// A tracked robot's fine pose away from its recalled fix.
    jump: Option<Pose>,
}

impl Tracker {
    /// A tracker in `Initializing`.
    pub fn new(rules: TrackerRules) -> Self {
        Self {
            rules,
            state: State::Initializing,
            not_converged: 0,
            fine: None,
            held_off_map: 0,
            held_last: false,
        }
    }

    /// The current state (the tests look into it).
    #[cfg(test)]
    pub fn state(&self) -> &State {
        &self.state
    }

    /// Whether a pose hint is being verified (neither confirmed nor refused yet).
    pub fn verifying_hint(&self) -> bool {
        matches!(self.state, State::VerifyingHint { .. })
    }

    /// The status the current state reports.
    pub fn status(&self) -> super::Status {
        use super::Status;
        match self.state {
            State::Initializing => Status::Initializing,
            State::Converging { .. } | State::VerifyingHint { .. } => Status::Converging,
            State::Tracking {
                confirmed: true, ..
            } => Status::Tracking,
            State::Tracking { .. }
            | State::Relocalizing {
                tracked: Some(_), ..
            } => Status::Unconfirmed,
            State::Relocalizing { tracked: None, .. } => Status::Converging,
            State::Lost => Status::Lost,
        }
    }

    /// Back to `Initializing` (global localization), forgetting the track.
    pub fn reset(&mut self) {
        self.state = State::Initializing;
        self.forget();
    }

    /// The filter was started from `hint`: verify it against place recognition. The hint is remembered as a fix
    /// of no streak, moved by the odometry like an accepted one: the first registration starts from it instead of
    /// from the particles (which place recognition may pull to a look-alike while the hint is checked), and a
    /// fix that agrees with it counts as the first of a streak, not the second.
    pub fn verify_hint(&mut self, hint: Pose) {
        self.state = State::VerifyingHint {
            hint,
            checks: 0,
            misses: 0,
            off_map: 0,
        };
        self.forget();
        self.fine = Some(FixMemory {
            pose: hint,
            streak: 0,
            age: 0,
        });
    }

    /// The robot was tracked at `pose` just before the daemon stopped, and the same odometry stream goes on (a
    /// restart after a crash, within seconds): the track resumes as if the updates it missed had found no
    /// support. The pose is remembered as a confirmed fix, moved by the odometry like one; the status is
    /// `unconfirmed` until an update supports it, and from the first update the usual rules apply (a
    /// contradicted track is lost, a jump votes for relocalization, unconverged particles lose it).
    pub fn resume_track(&mut self, pose: Pose) {
        self.forget();
        self.state = State::Tracking {
            unsupported: 0,
            confirmed: false,
        };
        self.fine = Some(FixMemory {
            pose,
            streak: self.rules.confirm_tracking_after.max(1),
            age: 0,
        });
    }

    fn forget(&mut self) {
        self.not_converged = 0;
        self.fine = None;
        self.held_off_map = 0;
    }

    fn tracked(&self) -> Option<usize> {
        match self.state {
            State::Tracking { unsupported, .. } => Some(unsupported),
            State::Relocalizing { tracked, .. } => tracked,
            _ => None,
        }
    }

    /// Whether the robot holds a confirmed track (`tracking`, or relocalizing from one), not only a recent
    /// accepted fix (which a converging robot may have).
    pub fn holds_track(&self) -> bool {
        self.tracked().is_some()
    }

    /// Whether the last step held a tracked robot off the map on dead reckoning (it reports `unconfirmed`: the map
    /// there can neither support nor contradict the track).
    pub fn held_off_map(&self) -> bool {
        self.held_last
    }

    /// After a held update whose scan was registered all the same (scan tracking's LiDAR odometry against the
    /// robot's own scans, or the map's clouds from the tracked pose): the held fix moves to that registration, and
    /// the update does not count against the hold's bound ([`TRACK_OFF_MAP_UPDATES`] is for dead reckoning;
    /// scan tracking bounds its own odometry). Nothing when the last step did not hold.
    pub fn held_at(&mut self, pose: Pose) {
        if !self.held_last {
            return;
        }
        if let Some(m) = self.fine.as_mut() {
            m.pose = pose;
        }
        self.held_off_map = self.held_off_map.saturating_sub(1);
    }

    /// The last fix moved by `increment` (this update's odometry), while it is recent enough to recall.
    fn recalled(&self, increment: &Pose) -> Option<FixMemory> {
        let m = self.fine?;
        let age = m.age + 1;
        (age <= self.rules.fix_memory_updates.max(1)).then(|| FixMemory {
            pose: m.pose * increment,
            age,
            ..m
        })
    }

    /// Where the last accepted fine fix, moved by this update's odometry `increment`, puts the robot, while it
    /// is recent (the localizer's first ICP start).
    pub fn predicted_pose(&self, increment: &Pose) -> Option<Pose> {
        (self.rules.fix_memory_updates > 0)
            .then(|| self.recalled(increment).map(|m| m.pose))
            .flatten()
    }

    /// The pose this update may be held at, should it lie off the map: while a hint is verified and may still
    /// drive off the map unchecked (fewer than [`HINT_OFF_MAP_UPDATES`] off-map fixes so far), or while a tracked
    /// robot may still drive off the map on dead reckoning (fewer than [`TRACK_OFF_MAP_UPDATES`] held updates in a
    /// row), the hint or the last fix moved by the odometry since, this update's `increment` included. Off the
    /// map this is the robot's pose (dead reckoning); the particles are not observed there.
    pub fn held_prediction(&self, increment: &Pose) -> Option<Pose> {
        let may_hold = match self.state {
            State::VerifyingHint { off_map, .. } => off_map < HINT_OFF_MAP_UPDATES,
            State::Tracking { .. } => self.held_off_map < TRACK_OFF_MAP_UPDATES,
            _ => false,
        };
        may_hold
            .then(|| self.recalled(increment).map(|m| m.pose))
            .flatten()
    }

    /// The fix memory of a held update: moved by the odometry (`b`'s recalled fix), not aged, since off the map
    /// it is the only estimate.
    fn hold_fix(&mut self, b: &Base) {
        let age = self.fine.map(|m| m.age);
        self.fine = b.fine.map(|m| FixMemory {
            age: age.unwrap_or(m.age),
            ..m
        });
    }

    /// A tracked robot off the map with no accepted registration, while its last fix is recalled and the hold
    /// lasts (fewer than [`TRACK_OFF_MAP_UPDATES`] held updates): the map can neither support nor contradict
    /// the track there, so the update only moves the fix by odometry. It reports `unconfirmed`, and neither the
    /// unconverged nor the unsupported count moves: the particles spread out off the map by design.
    fn hold_track(&mut self, e: &Evidence, b: &Base) -> Option<Step> {
        let State::Tracking { unsupported, .. } = self.state else {
            return None;
        };
        if !e.off_map
            || e.fine_pose.is_some()
            || self.held_off_map >= TRACK_OFF_MAP_UPDATES
            || self.recalled(&e.increment).is_none()
        {
            return None;
        }
        self.held_off_map += 1;
        self.hold_fix(b);
        self.state = State::Tracking {
            unsupported,
            confirmed: false,
        };
        Some(Step {
            status: self.status(),
            action: Action::None,
        })
    }

    /// How this update's fine pose relates to the recalled fix.
    fn relation(&self, e: &Evidence, recalled: Option<&FixMemory>) -> FineRelation {
        match (e.fine_pose, recalled) {
            (None, _) => FineRelation::None,
            (Some(p), Some(m))
                if self.tracked().is_some()
                    && self.rules.relocalize_after > 0
                    && !poses_agree(&m.pose, &p) =>
            {
                FineRelation::Jumps(p)
            }
            (Some(p), _) => FineRelation::Supports(p),
        }
    }

    /// The status rules: fine streak, convergence, support.
    fn base(&self, e: &Evidence) -> Base {
        use super::Status;
        let r = &self.rules;
        // The last accepted fix moves with the odometry through updates without one, so that a fix after a gap
        // (off the map, a changed scene) still agrees with the track; a kidnapped robot's does not. Through a
        // jump the old track's fix is kept: one look-alike registration does not replace it.
        let recalled = self.recalled(&e.increment);
        let relation = self.relation(e, recalled.as_ref());
        let fine = match relation.support() {
            Some(p) => Some(FixMemory {
                pose: p,
                streak: recalled
                    .filter(|m| poses_agree(&m.pose, &p))
                    .map_or(1, |m| m.streak + 1),
                age: 0,
            }),
            None => recalled,
        };
        let confirmed = r.confirm_tracking_after > 0
            && relation.support().is_some()
            && fine.is_some_and(|m| m.streak >= r.confirm_tracking_after);
        let was_tracking = self.tracked();
        // Entering `tracking` with a fine stage also needs the registration to agree: a particle cloud can
        // converge on a look-alike place, above all while the robot drives off the map. A tracked robot keeps
        // its track on converged particles or on a registration that agrees with its previous one moved by the
        // odometry since: off the map the particles spread out while the registration still holds the pose.
        let converged = if was_tracking.is_some() || !r.fine_runs {
            e.converged || confirmed
        } else {
            confirmed || (e.converged && e.fine_pose.is_some())
        };
        let not_converged = if converged { 0 } else { self.not_converged + 1 };
        let status = if converged {
            Status::Tracking
        } else {
            let was_lost = matches!(self.state, State::Lost);
            match was_tracking {
                _ if (was_tracking.is_some() || was_lost)
                    && not_converged >= r.lost_after_updates =>
                {
                    Status::Lost
                }
                Some(_) => Status::Tracking,
                None => Status::Converging,
            }
        };
        let unsupported = match (status, was_tracking) {
            (Status::Tracking, prev) if !relation.supported(e) => {
                prev.unwrap_or(0) + usize::from(relation.contradicts(e))
            }
            _ => 0,
        };
        let rejections = match (status, self.state) {
            (Status::Converging, State::Converging { rejections }) if e.fine_rejected => {
                rejections + 1
            }
            (Status::Converging, _) if e.fine_rejected => 1,
            _ => 0,
        };
        Base {
            status,
            rejections,
            unsupported,
            confirmed: relation.supported(e),
            not_converged,
            fine,
            jump: match relation {
                FineRelation::Jumps(p) => Some(p),
                _ => None,
            },
        }
    }

    /// Whether this update should look for a relocalization candidate (a registration against the best
    /// place-recognition match away from the estimate): no accepted fine pose, and no supported track.
    pub fn wants_candidate(&self, e: &Evidence) -> bool {
        if matches!(self.state, State::VerifyingHint { .. })
            || self.rules.relocalize_after == 0
            || !self.rules.fine_runs
            || e.fine_pose.is_some()
        {
            return false;
        }
        let b = self.base(e);
        b.status != super::Status::Tracking || !b.confirmed
    }

    /// One update: the new state and status, and what the localizer must do.
    pub fn step(&mut self, e: &Evidence) -> Step {
        use super::Status;
        let b = self.base(e);
        if let State::VerifyingHint { .. } = self.state {
            return self.step_hint(e, b);
        }
        let held = self.hold_track(e, &b);
        self.held_last = held.is_some();
        if let Some(step) = held {
            return step;
        }
        if !e.off_map || e.fine_pose.is_some() {
            // Back on the map (or registered off it): the next stretch off the map may be held again.
            self.held_off_map = 0;
        }
        // A place away from the track, verified by registration: a candidate the localizer looked for, or a
        // tracked robot's accepted fix that jumped away from its recalled one. Either is a relocalization vote.
        let candidate = if self.wants_candidate(e) {
            e.candidate
        } else {
            b.jump
        };
        self.not_converged = b.not_converged;
        self.fine = b.fine;
        if let Some(p) = candidate {
            let votes = match self.state {
                State::Relocalizing {
                    candidate: prev,
                    votes,
                    ..
                } if poses_agree(&(prev * e.increment), &p) => votes + 1,
                _ => 1,
            };
            // A tracked robot's votes must agree `relocalize_after` times: one look-alike registration does not
            // replace its track. A robot without a track has no pose to keep, and a verified candidate passed the
            // same acceptance as a fine fix at its estimate, which it would output at once.
            let needed = if self.holds_track() {
                self.rules.relocalize_after
            } else {
                1
            };
            if votes >= needed {
                // A tracked robot lost its track (kidnapped); one still searching has found a place to confirm.
                let was_tracked = b.status == Status::Tracking;
                self.forget();
                self.fine = Some(FixMemory {
                    pose: p,
                    streak: 1,
                    age: 0,
                });
                self.state = if was_tracked {
                    State::Lost
                } else {
                    State::Converging { rejections: 0 }
                };
                return Step {
                    status: self.status(),
                    action: Action::Reseed(p),
                };
            }
            if b.status != Status::Lost && !self.unsupported_too_long(b.unsupported) {
                self.state = State::Relocalizing {
                    candidate: p,
                    votes,
                    tracked: (b.status == Status::Tracking).then_some(b.unsupported),
                };
                return Step {
                    status: self.status(),
                    action: Action::None,
                };
            }
        }
        self.settle(b)
    }

    fn unsupported_too_long(&self, unsupported: usize) -> bool {
        self.rules.lost_after_unsupported > 0 && unsupported >= self.rules.lost_after_unsupported
    }

    /// The state the base rules give, with the unsupported limit and the re-initialisation of a lost robot.
    fn settle(&mut self, b: Base) -> Step {
        use super::Status;
        let status = if self.unsupported_too_long(b.unsupported) {
            Status::Lost
        } else {
            b.status
        };
        self.state = match status {
            Status::Tracking | Status::Unconfirmed => State::Tracking {
                unsupported: b.unsupported,
                confirmed: b.confirmed,
            },
            Status::Lost => State::Lost,
            Status::Converging | Status::Initializing => State::Converging {
                rejections: b.rejections,
            },
        };
        let mut action = Action::None;
        if status == Status::Lost && self.rules.reinit_when_lost {
            self.forget();
            action = Action::ReinitGlobal;
        }
        if matches!(self.state, State::Converging { rejections } if self.rules.reinit_after_rejections > 0
            && rejections >= self.rules.reinit_after_rejections)
        {
            // The cloud holds a place that the registration keeps refusing: start the search over.
            self.forget();
            self.state = State::Converging { rejections: 0 };
            action = Action::ReinitGlobal;
        }
        Step {
            status: self.status(),
            action,
        }
    }

    /// A step while a hint is verified: the base rules run, the status stays `converging` until the hint is
    /// verified (enough fixes agree with place recognition) or refused (too many do not).
    fn step_hint(&mut self, e: &Evidence, b: Base) -> Step {
        let State::VerifyingHint {
            hint,
            checks,
            misses,
            off_map,
        } = self.state
        else {
            return self.settle(b);
        };
        // Off the map nothing can check the hint: drive on it (dead reckoning, still `converging`) until the map
        // is reached, for a bounded stretch.
        if e.off_map && e.fine_pose.is_none() && off_map < HINT_OFF_MAP_UPDATES {
            self.not_converged = b.not_converged;
            self.hold_fix(&b);
            self.state = State::VerifyingHint {
                hint,
                checks,
                misses,
                off_map: off_map + 1,
            };
            return Step {
                status: super::Status::Converging,
                action: Action::None,
            };
        }
        let checks = checks + 1;
        // An accepted registration at the fix confirms the hint as well as place recognition does (and better
        // where the scene changed or aliases: a resumed prior refused there is a robot sent into global
        // localization for nothing); the acceptance thresholds keep its false accepts near 1 %.
        let agrees = e.hint_agrees || e.fine_pose.is_some();
        let misses = misses + usize::from(!agrees);
        if misses >= HINT_MISSES {
            self.reset();
            return Step {
                status: super::Status::Initializing,
                action: Action::RefuseHint { checks, misses },
            };
        }
        self.not_converged = b.not_converged;
        self.fine = b.fine;
        // Verified once the misses can no longer reach the limit within HINT_CHECKS fixes.
        if checks - misses > HINT_CHECKS - HINT_MISSES || checks >= HINT_CHECKS {
            return self.settle(b);
        }
        self.state = State::VerifyingHint {
            hint,
            checks,
            misses,
            off_map,
        };
        Step {
            status: super::Status::Converging,
            action: Action::None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::Status::{self, *};
    use super::*;
    use crate::geometry::pose_from_xy_yaw;

    const RULES: TrackerRules = TrackerRules {
        lost_after_updates: 5,
        lost_after_unsupported: 3,
        confirm_tracking_after: 2,
        relocalize_after: 2,
        reinit_when_lost: true,
        reinit_after_rejections: 0,
        fine_runs: true,
        fix_memory_updates: 30,
    };

    /// A supported track with nothing against it.
    const CONFIRMED: State = State::Tracking {
        unsupported: 0,
        confirmed: true,
    };

    /// One row of a table: the evidence and the expected status and action.
    struct Row {
        e: Evidence,
        status: Status,
        action: Action,
    }

    fn run(rules: TrackerRules, start: Option<Pose>, rows: &[Row]) -> Tracker {
        let mut t = Tracker::new(rules);
        if let Some(h) = start {
            t.verify_hint(h);
        }
        for (i, r) in rows.iter().enumerate() {
            let s = t.step(&r.e);
            assert_eq!(
                (s.status, s.action),
                (r.status, r.action),
                "row {i}: {:?}",
                t.state()
            );
        }
        t
    }

    fn at(x: f64) -> Pose {
        pose_from_xy_yaw(x, 0.0, 0.0)
    }

    /// Driving 1 m along x per update.
    fn step_1m() -> Pose {
        at(1.0)
    }

    /// A supported update with an accepted fine fix at `x`.
    fn fine_at(x: f64, converged: bool) -> Evidence {
        Evidence {
            converged,
            fine_pose: Some(at(x)),
            fine_rejected: false,
            recognition: Recognition::Here,
            increment: step_1m(),
            candidate: None,
            hint_agrees: true,
            off_map: false,
        }
    }

    /// An unsupported update (no fine fix, place recognition elsewhere), optionally with a verified candidate.
    fn unsupported(candidate: Option<f64>) -> Evidence {
        Evidence {
            converged: true,
            fine_pose: None,
            fine_rejected: true,
            recognition: Recognition::Elsewhere,
            increment: step_1m(),
            candidate: candidate.map(at),
            hint_agrees: false,
            off_map: false,
        }
    }

    fn row(e: Evidence, status: Status) -> Row {
        Row {
            e,
            status,
            action: Action::None,
        }
    }

    /// An update off the map: no registration, no place-recognition match near the fix.
    fn off_map_unchecked() -> Evidence {
        Evidence {
            fine_pose: None,
            hint_agrees: false,
            off_map: true,
            ..unsupported(None)
        }
    }

    #[test]
    fn a_hint_off_the_map_is_carried_unchecked_for_a_bounded_stretch() {
        let off = off_map_unchecked();
        // Through 50 off-map updates the hint stands (converging); back on the map, fixes that agree verify it.
        let mut t = Tracker::new(RULES);
        t.verify_hint(at(0.0));
        for _ in 0..HINT_OFF_MAP_UPDATES {
            assert_eq!(t.step(&off).status, Converging);
        }
        assert!(t.verifying_hint());
        for _ in 0..3 {
            t.step(&fine_at(0.0, true));
        }
        assert!(!t.verifying_hint(), "{:?}", t.state());
        // A wrong hint that stays off the map is refused once the stretch is used up.
        let mut t = Tracker::new(RULES);
        t.verify_hint(at(0.0));
        let refused = (0..HINT_OFF_MAP_UPDATES + HINT_MISSES)
            .map(|_| t.step(&off).action)
            .filter(|a| matches!(a, Action::RefuseHint { .. }))
            .count();
        assert_eq!(refused, 1);
        // On the map, the same evidence refuses it after HINT_MISSES fixes, as before.
        let on = Evidence {
            off_map: false,
            ..off
        };
        let mut t = Tracker::new(RULES);
        t.verify_hint(at(0.0));
        let actions: Vec<Action> = (0..HINT_MISSES).map(|_| t.step(&on).action).collect();
        assert!(
            matches!(actions[HINT_MISSES - 1], Action::RefuseHint { .. }),
            "{actions:?}"
        );
    }

    #[test]
    fn a_resumed_track_is_unconfirmed_until_supported_and_lost_when_contradicted() {
        let mut t = Tracker::new(RULES);
        t.resume_track(at(10.0));
        assert_eq!(t.status(), Unconfirmed);
        assert!(!t.verifying_hint());
        // The saved pose moved by the odometry is the recalled fix: the first agreeing fix continues a confirmed
        // streak, so one is enough for `tracking`.
        let p = t
            .predicted_pose(&step_1m())
            .expect("the saved pose is recalled");
        assert!((p.translation.x - 11.0).abs() < 1e-12);
        assert_eq!(t.step(&fine_at(11.0, true)).status, Tracking);
        // A resumed robot that was carried off while the daemon was down: place recognition elsewhere, no
        // registration, lost after lost_after_unsupported (3) contradicted updates, as any track.
        let mut t = Tracker::new(RULES);
        t.resume_track(at(10.0));
        let statuses: Vec<Status> = (0..3).map(|_| t.step(&unsupported(None)).status).collect();
        assert_eq!(statuses, [Unconfirmed, Unconfirmed, Lost]);
        // A registration far from the saved pose is a jump, not support.
        let mut t = Tracker::new(RULES);
        t.resume_track(at(10.0));
        assert_ne!(t.step(&fine_at(40.0, true)).status, Tracking);
    }

    #[test]
    fn a_tracked_robot_off_the_map_is_dead_reckoned_and_found_again_on_it() {
        // Off the map: the registration fails, the particles spread out, nothing is recognised.
        let off = Evidence {
            converged: false,
            recognition: Recognition::Nowhere,
            ..off_map_unchecked()
        };
        let tracked = || {
            let mut t = Tracker::new(RULES);
            t.step(&fine_at(0.0, true));
            assert_eq!(t.step(&fine_at(1.0, true)).status, Tracking);
            t
        };
        // Through the whole stretch the last fix, moved by every update's odometry, is the pose; the robot
        // reports unconfirmed and is not lost, although no update converged.
        let mut t = tracked();
        for k in 0..TRACK_OFF_MAP_UPDATES {
            let p = t
                .held_prediction(&step_1m())
                .expect("a dead-reckoned track");
            assert!(
                (p.translation.x - (k + 2) as f64).abs() < 1e-9,
                "update {k}"
            );
            assert_eq!(t.step(&off).status, Unconfirmed, "update {k}");
        }
        // Back on the map, a registration where dead reckoning put the robot continues the track.
        let back = 1.0 + TRACK_OFF_MAP_UPDATES as f64 + 1.0;
        assert_eq!(t.step(&fine_at(back, false)).status, Tracking);
        // The same updates on the map lose the track after lost_after_updates (5), as before.
        let on = Evidence {
            off_map: false,
            ..off
        };
        let mut t = tracked();
        let statuses: Vec<Status> = (0..5).map(|_| t.step(&on).status).collect();
        assert_eq!(
            statuses,
            [Unconfirmed, Unconfirmed, Unconfirmed, Unconfirmed, Lost]
        );
        // A robot that never comes back is lost once the stretch is used up.
        let mut t = tracked();
        let lost_at = (0..TRACK_OFF_MAP_UPDATES + 10).position(|_| t.step(&off).status == Lost);
        assert_eq!(lost_at, Some(TRACK_OFF_MAP_UPDATES + 4));
        // An on-map update ends a hold, and the next stretch off the map starts afresh.
        let mut t = tracked();
        for _ in 0..TRACK_OFF_MAP_UPDATES - 1 {
            t.step(&off);
        }
        t.step(&fine_at(1.0 + TRACK_OFF_MAP_UPDATES as f64, true));
        assert!(t.held_prediction(&step_1m()).is_some());
        for _ in 0..TRACK_OFF_MAP_UPDATES {
            assert_eq!(t.step(&off).status, Unconfirmed);
        }
    }

    #[test]
    fn a_held_update_registered_all_the_same_moves_the_held_fix_and_does_not_count() {
        let off = Evidence {
            converged: false,
            recognition: Recognition::Nowhere,
            ..off_map_unchecked()
        };
        let mut t = Tracker::new(RULES);
        t.step(&fine_at(0.0, true));
        t.step(&fine_at(1.0, true));
        // Not held yet: nothing moves.
        t.held_at(at(50.0));
        assert!((t.held_prediction(&step_1m()).expect("held").translation.x - 2.0).abs() < 1e-9);
        // Twice the dead-reckoning bound, every held update registered (LiDAR odometry 0.1 m beside the odometry's
        // dead reckoning): still held, and the held fix is the registration's, moved by the next increment.
        for k in 0..2 * TRACK_OFF_MAP_UPDATES {
            assert_eq!(t.step(&off).status, Unconfirmed, "update {k}");
            t.held_at(pose_from_xy_yaw((k + 2) as f64, 0.1, 0.0));
        }
        let p = t.held_prediction(&step_1m()).expect("still held");
        let x = (2 * TRACK_OFF_MAP_UPDATES + 2) as f64;
        assert!((p.translation.x - x).abs() < 1e-9 && (p.translation.y - 0.1).abs() < 1e-9);
        // Without the registrations the bound applies again.
        let lost_at = (0..TRACK_OFF_MAP_UPDATES + 10).position(|_| t.step(&off).status == Lost);
        assert_eq!(lost_at, Some(TRACK_OFF_MAP_UPDATES + 4));
    }

    #[test]
    fn off_the_map_the_hint_is_dead_reckoned_through_the_whole_stretch() {
        let off = off_map_unchecked();
        // 50 off-map updates of 1 m each, more than the fix memory's 30: the hint, moved by all of them, stays
        // the prediction (it does not age off the map), and the first fix back on the map can start from it.
        let mut t = Tracker::new(RULES);
        t.verify_hint(at(0.0));
        for k in 0..HINT_OFF_MAP_UPDATES {
            let p = t.held_prediction(&step_1m()).expect("a dead-reckoned hint");
            assert!(
                (p.translation.x - (k + 1) as f64).abs() < 1e-9,
                "update {k}"
            );
            t.step(&off);
        }
        assert!(t.verifying_hint());
        // The stretch is used up: no more dead reckoning, though the hint is still checked (and starts ICP).
        assert_eq!(t.held_prediction(&step_1m()), None);
        let p = t
            .predicted_pose(&step_1m())
            .expect("still the registration start");
        assert!((p.translation.x - 51.0).abs() < 1e-9);
        // Outside hint verification and tracking (converging here) there is no held prediction.
        let mut t = Tracker::new(RULES);
        assert_eq!(t.step(&fine_at(0.0, false)).status, Converging);
        assert_eq!(t.held_prediction(&step_1m()), None);
    }

    #[test]
    fn a_hint_is_the_first_registration_start_but_no_streak() {
        let mut t = Tracker::new(RULES);
        t.verify_hint(at(10.0));
        // The next update's start: the hint moved by the odometry, as an accepted fix would be.
        let p = t.predicted_pose(&step_1m()).expect("a start from the hint");
        assert!((p.translation.x - 11.0).abs() < 1e-12);
        // A fix that agrees with it is the first of a streak: not yet `tracking` (confirm_tracking_after 2) on a
        // cloud that has not converged.
        let s = t.step(&fine_at(11.0, false));
        assert_eq!(s.status, Converging);
        let p = t.predicted_pose(&step_1m()).unwrap();
        assert!((p.translation.x - 12.0).abs() < 1e-12);
    }

    #[test]
    fn convergence_needs_the_registration_to_agree() {
        // Converged particles alone do not make `tracking` with a fine stage; a fine fix does.
        let no_fine = Evidence {
            fine_pose: None,
            ..fine_at(0.0, true)
        };
        run(
            RULES,
            None,
            &[
                row(no_fine, Converging),
                row(no_fine, Converging),
                row(fine_at(2.0, true), Tracking),
            ],
        );
        // Two consistent accepted fixes confirm a track while the particles are still wide...
        run(
            RULES,
            None,
            &[
                row(fine_at(0.0, false), Converging),
                row(fine_at(1.0, false), Tracking),
            ],
        );
        // ... two inconsistent ones do not.
        run(
            RULES,
            None,
            &[
                row(fine_at(0.0, false), Converging),
                row(fine_at(7.0, false), Converging),
            ],
        );
        // Without a fine stage the particles decide.
        let coarse = TrackerRules {
            fine_runs: false,
            ..RULES
        };
        run(
            coarse,
            None,
            &[
                row(Evidence::coarse(false, Recognition::Here), Converging),
                row(Evidence::coarse(true, Recognition::Here), Tracking),
            ],
        );
    }

    #[test]
    fn tracking_survives_short_spells_and_is_lost_after_long_ones() {
        let coarse = TrackerRules {
            fine_runs: false,
            ..RULES
        };
        // Four non-converged updates keep the track; the fifth loses it and re-initialises.
        let mut rows = vec![row(Evidence::coarse(true, Recognition::Here), Tracking)];
        rows.extend((0..4).map(|_| row(Evidence::coarse(false, Recognition::Here), Tracking)));
        rows.push(Row {
            e: Evidence::coarse(false, Recognition::Here),
            status: Lost,
            action: Action::ReinitGlobal,
        });
        rows.push(row(Evidence::coarse(false, Recognition::Here), Converging));
        rows.push(row(Evidence::coarse(true, Recognition::Here), Tracking));
        run(coarse, None, &rows);
    }

    #[test]
    fn an_accepted_registration_keeps_a_track_whose_particles_spread_out() {
        // Tracked; then the particles stay wide (off the map) for longer than `lost_after_updates`: the updates
        // without a registration count toward the limit, one accepted registration resets it.
        let wide_fine = |x| fine_at(x, false);
        let wide = Evidence {
            fine_pose: None,
            fine_rejected: true,
            recognition: Recognition::Nowhere,
            ..wide_fine(0.0)
        };
        let mut rows = vec![row(fine_at(0.0, true), Tracking)];
        rows.extend((0..4).map(|_| row(wide, Unconfirmed)));
        // 5 m further on, where the first fix moved by the odometry says the robot is.
        rows.push(row(wide_fine(5.0), Tracking));
        rows.extend((0..4).map(|_| row(wide, Unconfirmed)));
        rows.push(Row {
            e: wide,
            status: Lost,
            action: Action::ReinitGlobal,
        });
        run(RULES, None, &rows);
        // A registration elsewhere (a kidnapped robot's, once its particles followed) does not reset the count.
        let mut rows = vec![row(fine_at(0.0, true), Tracking)];
        rows.extend((0..4).map(|_| row(wide, Unconfirmed)));
        rows.push(Row {
            e: wide_fine(40.0),
            status: Lost,
            action: Action::ReinitGlobal,
        });
        run(RULES, None, &rows);
    }

    #[test]
    fn a_tracked_robot_whose_fix_jumps_away_is_relocalized_by_consistent_fixes() {
        // Kidnapped after x = 1 to x = 50, where the particles followed at once: the registration is accepted
        // there, away from the last fix moved by odometry. The first such fix is a vote (`unconfirmed`), the
        // second, consistent with it, drops the old track (`lost`) and re-seeds at the new place.
        let t = run(
            RULES,
            None,
            &[
                row(fine_at(0.0, true), Tracking),
                row(fine_at(1.0, true), Tracking),
                row(fine_at(50.0, true), Unconfirmed),
                Row {
                    e: fine_at(51.0, true),
                    status: Lost,
                    action: Action::Reseed(at(51.0)),
                },
                row(fine_at(52.0, true), Tracking),
            ],
        );
        assert_eq!(t.state(), &CONFIRMED);
        // One look-alike registration neither replaces the track nor loses it: the next fix agrees with the
        // old track moved by odometry.
        let t = run(
            RULES,
            None,
            &[
                row(fine_at(0.0, true), Tracking),
                row(fine_at(1.0, true), Tracking),
                row(fine_at(50.0, true), Unconfirmed),
                row(fine_at(3.0, true), Tracking),
            ],
        );
        assert_eq!(t.state(), &CONFIRMED);
        // Without relocalization a jump starts a new streak, and the converged particles keep `tracking`.
        let no_reloc = TrackerRules {
            relocalize_after: 0,
            ..RULES
        };
        run(
            no_reloc,
            None,
            &[
                row(fine_at(0.0, true), Tracking),
                row(fine_at(1.0, true), Tracking),
                row(fine_at(50.0, true), Tracking),
            ],
        );
    }

    #[test]
    fn the_last_fix_is_recalled_for_fix_memory_updates() {
        // Off the map for four updates (converged particles, no registration accepted), then a fix 40 m from
        // where the last one moved to: a jump while the last fix is remembered, a plain fix once it is forgotten.
        let off_map = Evidence {
            fine_pose: None,
            fine_rejected: true,
            recognition: Recognition::Nowhere,
            ..fine_at(0.0, true)
        };
        let mut rows = vec![row(fine_at(0.0, true), Tracking)];
        rows.extend((0..4).map(|_| row(off_map, Unconfirmed)));
        let mut remembered = rows.iter().map(|r| row(r.e, r.status)).collect::<Vec<_>>();
        remembered.push(row(fine_at(45.0, true), Unconfirmed));
        run(RULES, None, &remembered);
        rows.push(row(fine_at(45.0, true), Tracking));
        let short = TrackerRules {
            fix_memory_updates: 3,
            ..RULES
        };
        run(short, None, &rows);
        // The prediction for ICP's first start: the fix moved by this update's odometry, while remembered.
        let mut t = Tracker::new(short);
        assert_eq!(t.predicted_pose(&step_1m()), None, "no fix yet");
        t.step(&fine_at(0.0, true));
        assert_eq!(t.predicted_pose(&step_1m()), Some(at(1.0)));
        t.step(&off_map);
        t.step(&off_map);
        assert_eq!(t.predicted_pose(&at(2.0)), Some(at(4.0)));
        t.step(&off_map);
        assert_eq!(
            t.predicted_pose(&step_1m()),
            None,
            "forgotten after 3 updates"
        );
        let mut t = Tracker::new(TrackerRules {
            fix_memory_updates: 0,
            ..RULES
        });
        t.step(&fine_at(0.0, true));
        assert_eq!(
            t.predicted_pose(&step_1m()),
            None,
            "0: ICP never starts there"
        );
    }

    #[test]
    fn losing_support_loses_the_track() {
        // Tracked, then three updates without support (no fine fix, place recognition elsewhere, no candidate).
        let t = run(
            TrackerRules {
                relocalize_after: 0,
                ..RULES
            },
            None,
            &[
                row(fine_at(0.0, true), Tracking),
                row(unsupported(None), Unconfirmed),
                row(unsupported(None), Unconfirmed),
                Row {
                    e: unsupported(None),
                    status: Lost,
                    action: Action::ReinitGlobal,
                },
            ],
        );
        assert_eq!(t.state(), &State::Lost);
        // Support in between resets the count.
        run(
            RULES,
            None,
            &[
                row(fine_at(0.0, true), Tracking),
                row(unsupported(None), Unconfirmed),
                row(unsupported(None), Unconfirmed),
                row(fine_at(3.0, true), Tracking),
                row(unsupported(None), Unconfirmed),
                row(unsupported(None), Unconfirmed),
            ],
        );
    }

    #[test]
    fn off_the_map_the_track_is_unconfirmed_but_not_lost() {
        // Coarse only: converged particles make a track. Off the map no match is close enough in descriptor
        // space (`Nowhere`): each such update reports `unconfirmed`, and however many come, none loses the
        // track, which the robot keeps by odometry until the map recognises it again.
        let coarse = TrackerRules {
            fine_runs: false,
            ..RULES
        };
        let here = Evidence::coarse(true, Recognition::Here);
        let off_map = Evidence::coarse(true, Recognition::Nowhere);
        let mut rows = vec![row(here, Tracking)];
        rows.extend((0..10).map(|_| row(off_map, Unconfirmed)));
        rows.push(row(here, Tracking));
        let t = run(coarse, None, &rows);
        assert_eq!(t.state(), &CONFIRMED);
        // Contradicted updates (a confident match elsewhere) count towards `lost`; unrecognised ones in between
        // neither count nor reset the count.
        let elsewhere = Evidence::coarse(true, Recognition::Elsewhere);
        let t = run(
            coarse,
            None,
            &[
                row(here, Tracking),
                row(elsewhere, Unconfirmed),
                row(off_map, Unconfirmed),
                row(elsewhere, Unconfirmed),
                row(off_map, Unconfirmed),
                Row {
                    e: elsewhere,
                    status: Lost,
                    action: Action::ReinitGlobal,
                },
                // Re-initialised: particles converged on a place that nothing recognises are not `tracking`.
                row(off_map, Unconfirmed),
            ],
        );
        assert_eq!(
            t.state(),
            &State::Tracking {
                unsupported: 0,
                confirmed: false
            }
        );
    }

    #[test]
    fn a_kidnapped_robot_is_relocalized_by_consistent_votes() {
        // Tracked at x = 0..1, kidnapped to x = 50: two verified candidates there, 1 m apart as odometry says.
        let t = run(
            RULES,
            None,
            &[
                row(fine_at(0.0, true), Tracking),
                row(fine_at(1.0, true), Tracking),
                row(unsupported(Some(50.0)), Unconfirmed),
                Row {
                    e: unsupported(Some(51.0)),
                    status: Lost,
                    action: Action::Reseed(at(51.0)),
                },
                // The re-seeded track confirms itself with the next consistent fine fix.
                row(fine_at(52.0, true), Tracking),
            ],
        );
        assert_eq!(t.state(), &CONFIRMED);
    }

    #[test]
    fn relocalization_votes_must_agree() {
        let mut t = Tracker::new(RULES);
        t.step(&fine_at(0.0, true));
        t.step(&unsupported(Some(50.0)));
        assert!(matches!(
            t.state(),
            State::Relocalizing {
                votes: 1,
                tracked: Some(1),
                ..
            }
        ));
        // A second candidate 20 m from where the first one moved to: the count starts again.
        let s = t.step(&unsupported(Some(71.0)));
        assert_eq!((s.status, s.action), (Unconfirmed, Action::None));
        assert!(matches!(
            t.state(),
            State::Relocalizing {
                votes: 1,
                tracked: Some(2),
                ..
            }
        ));
        // The third unsupported update loses the track before a second vote.
        let s = t.step(&unsupported(Some(100.0)));
        assert_eq!((s.status, s.action), (Lost, Action::ReinitGlobal));
        // A robot not tracked yet has no track for one look-alike to replace: its first verified candidate
        // re-seeds it, into `converging`, and so does each later one while it is still not tracked. The robot that
        // lost its track above is not tracked either.
        let s = t.step(&unsupported(Some(130.0)));
        assert_eq!(
            (s.status, s.action),
            (Converging, Action::Reseed(at(130.0)))
        );
        let mut t = Tracker::new(RULES);
        let s = t.step(&unsupported(Some(10.0)));
        assert_eq!((s.status, s.action), (Converging, Action::Reseed(at(10.0))));
        let s = t.step(&unsupported(Some(40.0)));
        assert_eq!((s.status, s.action), (Converging, Action::Reseed(at(40.0))));
        assert_eq!(t.state(), &State::Converging { rejections: 0 });
        // No relocalization is looked for while the track is supported, or without a fine stage.
        let mut t = Tracker::new(RULES);
        t.step(&fine_at(0.0, true));
        assert!(!t.wants_candidate(&fine_at(1.0, true)));
        assert!(t.wants_candidate(&unsupported(None)));
        let coarse = Tracker::new(TrackerRules {
            fine_runs: false,
            ..RULES
        });
        assert!(!coarse.wants_candidate(&unsupported(None)));
    }

    #[test]
    fn an_untracked_filter_that_the_registration_keeps_refusing_starts_over() {
        let rules = TrackerRules {
            reinit_after_rejections: 3,
            ..RULES
        };
        // Converged on a look-alike: the registration at the estimate is rejected at every update.
        let refused = Evidence {
            fine_pose: None,
            fine_rejected: true,
            recognition: Recognition::Nowhere,
            ..fine_at(0.0, true)
        };
        let reinit = || Row {
            e: refused,
            status: Converging,
            action: Action::ReinitGlobal,
        };
        let t = run(
            rules,
            None,
            &[
                row(refused, Converging),
                row(refused, Converging),
                reinit(),
                // The count starts again after the re-initialisation...
                row(refused, Converging),
                row(refused, Converging),
            ],
        );
        assert_eq!(t.state(), &State::Converging { rejections: 2 });
        // ... and after any update whose registration was not rejected (here: it did not run).
        let quiet = Evidence {
            fine_rejected: false,
            ..refused
        };
        run(
            rules,
            None,
            &[
                row(refused, Converging),
                row(refused, Converging),
                row(quiet, Converging),
                row(refused, Converging),
                row(refused, Converging),
                reinit(),
            ],
        );
        // A tracked robot's rejections do not count (the lost rules decide there), and 0 turns the rule off.
        let t = run(
            rules,
            None,
            &[
                row(fine_at(0.0, true), Tracking),
                row(refused, Unconfirmed),
                row(refused, Unconfirmed),
                row(refused, Unconfirmed),
            ],
        );
        assert!(matches!(t.state(), State::Tracking { .. }));
        let rows: Vec<Row> = (0..8).map(|_| row(refused, Converging)).collect();
        run(RULES, None, &rows);
    }

    #[test]
    fn a_wrong_hint_is_refused() {
        // Place recognition matches elsewhere and the registration at the hinted place is rejected.
        let wrong = |converged| Evidence {
            hint_agrees: false,
            fine_pose: None,
            fine_rejected: true,
            ..fine_at(0.0, converged)
        };
        let t = run(
            RULES,
            Some(at(40.0)),
            &[
                row(wrong(true), Converging),
                row(wrong(true), Converging),
                row(fine_at(0.0, true), Converging),
                row(wrong(true), Converging),
                Row {
                    e: wrong(true),
                    status: Initializing,
                    action: Action::RefuseHint {
                        checks: 5,
                        misses: 4,
                    },
                },
            ],
        );
        assert_eq!(t.state(), &State::Initializing);
    }

    #[test]
    fn a_right_hint_is_accepted() {
        // Three agreeing fixes verify the hint (the misses can no longer reach 4 of 6); then the usual rules.
        let t = run(
            RULES,
            Some(at(0.0)),
            &[
                row(fine_at(0.0, true), Converging),
                row(fine_at(1.0, true), Converging),
                row(fine_at(2.0, true), Tracking),
                row(fine_at(3.0, true), Tracking),
            ],
        );
        assert_eq!(t.state(), &CONFIRMED);
        // A fix whose registration is accepted agrees, even where place recognition matches elsewhere (a changed
        // or aliased place): a resumed prior is not sent into global localization by it.
        let aliased = Evidence {
            hint_agrees: false,
            ..fine_at(0.0, true)
        };
        let rows: Vec<Row> = (0..6)
            .map(|i| {
                let e = Evidence {
                    fine_pose: Some(at(i as f64)),
                    ..aliased
                };
                row(e, if i < 2 { Converging } else { Tracking })
            })
            .collect();
        run(RULES, Some(at(0.0)), &rows);
        // Misses below the limit do not refuse it: verified after six checks.
        let miss = Evidence {
            hint_agrees: false,
            fine_pose: None,
            ..fine_at(0.0, true)
        };
        let mut rows = vec![
            row(miss, Converging),
            row(miss, Converging),
            row(miss, Converging),
            row(fine_at(0.0, true), Converging),
            row(fine_at(1.0, true), Converging),
        ];
        rows.push(row(fine_at(2.0, true), Tracking));
        run(RULES, Some(at(0.0)), &rows);
    }
}
