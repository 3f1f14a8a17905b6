//! The odometry gate: the one place that decides whether an odometry message is usable. The localizer runs it
//! on every message it is fed, and the daemon runs the same gate on its IPC thread before it fuses or publishes
//! anything, so a message is accepted or refused by the same rules in both.
//!
//! Rules, in order: the values are finite; the seq (when the transport has one) is greater than the last
//! accepted one; the stamp is strictly later; a message too long after the previous one is a gap (accepted as a
//! new reference, its increment not applied); an increment faster than the limits is a jump (refused, but it
//! becomes the reference, so a real odometry reset costs one message rather than every later one).
//! Pure state, no I/O.

use crate::geometry::{Pose, StampNs, wrap_angle, yaw_of};

/// The limits of the gate (from [`super::LocalizerConfig`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OdometryLimits {
    /// Messages further apart than this are a gap, seconds.
    pub max_gap_s: f64,
    /// Faster than this is a jump, m/s.
    pub max_speed: f64,
    /// Turning faster than this is a jump, rad/s.
    pub max_yaw_rate: f64,
}

/// What went wrong with an odometry message whose increment was not applied.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum OdometryIssue {
    /// A NaN or infinite value.
    NonFinite,
    /// The seq is not greater than the previous accepted one.
    SeqNotIncreasing {
        /// Seq of the previous accepted message.
        previous: u64,
        /// Seq of this one.
        got: u64,
    },
    /// The stamp is not after the previous one.
    TimeNotIncreasing {
        /// Stamp of the previous accepted message.
        previous: StampNs,
        /// Stamp of this one.
        got: StampNs,
    },
    /// Too long since the previous message, seconds (the message is a new reference).
    Gap {
        /// Time since the previous message, seconds.
        dt_s: f64,
    },
    /// Implausibly fast motion since the previous message (the message is a new reference).
    Jump {
        /// Planar distance of the increment, metres.
        distance_m: f64,
        /// Time since the previous message, seconds.
        dt_s: f64,
    },
}

impl OdometryIssue {
    /// Whether a message with this issue may still be fused and published: a gap only means that the increment
    /// across it is unknown, the pose itself is valid.
    pub fn pose_usable(&self) -> bool {
        matches!(self, Self::Gap { .. })
    }

    /// Whether the message becomes the reference for the next increment.
    pub fn rebases(&self) -> bool {
        matches!(self, Self::Gap { .. } | Self::Jump { .. })
    }
}

/// A message the gate let through.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Admitted {
    /// The first message: the reference for later increments.
    First,
    /// The increment `T_prev⁻¹ · T_now` since the previous message and its planar length.
    Increment {
        /// The increment.
        increment: Pose,
        /// Its planar length, metres.
        distance_m: f64,
    },
}

/// The gate of one odometry stream.
#[derive(Debug, Clone, PartialEq)]
pub struct OdometryGate {
    limits: OdometryLimits,
    /// `(seq, stamp, pose)` of the reference message.
    last: Option<(Option<u64>, StampNs, Pose)>,
    /// A longer gap allowed once, for the increment after the next reference (see [`Self::bridge_next_gap`]).
    bridge_gap_s: Option<f64>,
}

impl OdometryGate {
    /// A gate with no reference yet.
    pub fn new(limits: OdometryLimits) -> Self {
        Self {
            limits,
            last: None,
            bridge_gap_s: None,
        }
    }

    /// Lets the first increment from the reference span up to `max_gap_s` (at least the usual limit): the
    /// reference is the odometry of a saved pose, and the same stream resumes after the daemon's restart. The
    /// odometry frame is continuous across such a gap, so the increment is the robot's travel meanwhile; the
    /// speed and turn-rate checks still apply to it.
    pub fn bridge_next_gap(&mut self, max_gap_s: f64) {
        self.bridge_gap_s = Some(max_gap_s);
    }

    /// The reference message's stamp and pose.
    pub fn last(&self) -> Option<(StampNs, Pose)> {
        self.last.map(|(_, t, p)| (t, p))
    }

    /// Checks one message (`seq` is `None` where the transport has none) and advances the reference as the
    /// rules say.
    pub fn admit(
        &mut self,
        seq: Option<u64>,
        stamp: StampNs,
        pose: &Pose,
    ) -> Result<Admitted, OdometryIssue> {
        let finite = pose.translation.vector.iter().all(|v| v.is_finite())
            && pose.rotation.coords.iter().all(|v| v.is_finite());
        if !finite {
            return Err(OdometryIssue::NonFinite);
        }
        let Some((prev_seq, prev_stamp, prev)) = self.last else {
            self.last = Some((seq, stamp, *pose));
            return Ok(Admitted::First);
        };
        if let (Some(previous), Some(got)) = (prev_seq, seq)
            && got <= previous
        {
            return Err(OdometryIssue::SeqNotIncreasing { previous, got });
        }
        if stamp <= prev_stamp {
            return Err(OdometryIssue::TimeNotIncreasing {
                previous: prev_stamp,
                got: stamp,
            });
        }
        self.last = Some((seq.or(prev_seq), stamp, *pose));
        let max_gap_s = self
            .bridge_gap_s
            .take()
            .map_or(self.limits.max_gap_s, |g| g.max(self.limits.max_gap_s));
        // In i128: stamps in order may still be more than i64::MAX ns apart (found by the daemon-wire fuzz run).
        let dt_s = (i128::from(stamp) - i128::from(prev_stamp)) as f64 * 1e-9;
        if dt_s > max_gap_s {
            return Err(OdometryIssue::Gap { dt_s });
        }
        let increment = prev.inverse() * pose;
        let distance_m = increment.translation.vector.xy().norm();
        let dyaw = wrap_angle(yaw_of(&increment)).abs();
        if distance_m > self.limits.max_speed * dt_s || dyaw > self.limits.max_yaw_rate * dt_s {
            return Err(OdometryIssue::Jump { distance_m, dt_s });
        }
        Ok(Admitted::Increment {
            increment,
            distance_m,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose_from_xyz_rpy;

    const LIMITS: OdometryLimits = OdometryLimits {
        max_gap_s: 2.0,
        max_speed: 10.0,
        max_yaw_rate: 4.0,
    };

    fn x(v: f64) -> Pose {
        pose_from_xyz_rpy(v, 0.0, 0.0, 0.0, 0.0, 0.0)
    }

    #[test]
    fn a_bridged_gap_is_allowed_once_with_the_speed_check() {
        // The reference is a saved pose's odometry; the stream resumes 8 s later, 6 m on: one increment.
        let mut g = OdometryGate::new(LIMITS);
        g.bridge_next_gap(30.0);
        assert_eq!(g.admit(None, 0, &x(0.0)), Ok(Admitted::First));
        match g.admit(Some(40), 8_000_000_000, &x(6.0)) {
            Ok(Admitted::Increment { distance_m, .. }) => assert!((distance_m - 6.0).abs() < 1e-12),
            other => panic!("{other:?}"),
        }
        // Only once: the next 8 s gap is a gap again.
        assert!(matches!(
            g.admit(Some(41), 16_000_000_000, &x(7.0)),
            Err(OdometryIssue::Gap { .. })
        ));
        // Beyond the bridge (a gap), and too fast across it (a jump), as before.
        for (bridge_s, stamp, to, want_gap) in [
            (5.0, 6_000_000_000, 1.0, true),
            (30.0, 3_000_000_000, 100.0, false),
        ] {
            let mut g = OdometryGate::new(LIMITS);
            g.bridge_next_gap(bridge_s);
            g.admit(None, 0, &x(0.0)).unwrap();
            let got = g.admit(Some(1), stamp, &x(to));
            let ok = match got {
                Err(OdometryIssue::Gap { .. }) => want_gap,
                Err(OdometryIssue::Jump { .. }) => !want_gap,
                _ => false,
            };
            assert!(ok, "bridge {bridge_s} s: {got:?}");
        }
    }

    #[test]
    fn every_rule_in_turn() {
        let mut g = OdometryGate::new(LIMITS);
        assert_eq!(g.admit(Some(1), 0, &x(0.0)), Ok(Admitted::First));
        assert!(matches!(
            g.admit(Some(2), 100_000_000, &x(0.5)),
            Ok(Admitted::Increment { distance_m, .. }) if (distance_m - 0.5).abs() < 1e-12
        ));
        // An equal stamp is refused (strictly increasing), so is a repeated seq.
        assert_eq!(
            g.admit(Some(3), 100_000_000, &x(0.5)),
            Err(OdometryIssue::TimeNotIncreasing {
                previous: 100_000_000,
                got: 100_000_000
            })
        );
        assert_eq!(
            g.admit(Some(2), 150_000_000, &x(0.5)),
            Err(OdometryIssue::SeqNotIncreasing {
                previous: 2,
                got: 2
            })
        );
        let mut nan = x(0.5);
        nan.translation.y = f64::NAN;
        assert_eq!(
            g.admit(Some(4), 150_000_000, &nan),
            Err(OdometryIssue::NonFinite)
        );
        // Refused messages left the reference alone: the next increment is from 0.5 m.
        assert!(matches!(
            g.admit(Some(5), 200_000_000, &x(1.0)),
            Ok(Admitted::Increment { distance_m, .. }) if (distance_m - 0.5).abs() < 1e-12
        ));
        // 100 m in 0.1 s: a jump, refused, and the new reference.
        let jump = g.admit(Some(6), 300_000_000, &x(101.0));
        assert!(matches!(jump, Err(OdometryIssue::Jump { .. })), "{jump:?}");
        assert!(!jump.unwrap_err().pose_usable());
        assert!(matches!(
            g.admit(Some(7), 400_000_000, &x(101.5)),
            Ok(Admitted::Increment { .. })
        ));
        // A fast turn is a jump too.
        let turn = pose_from_xyz_rpy(101.5, 0.0, 0.0, 0.0, 0.0, 1.0);
        assert!(matches!(
            g.admit(Some(8), 500_000_000, &turn),
            Err(OdometryIssue::Jump { .. })
        ));
        // A gap: usable pose, no increment.
        let gap = g.admit(Some(9), 10_000_000_000, &turn).unwrap_err();
        assert!(matches!(gap, OdometryIssue::Gap { .. }) && gap.pose_usable());
        assert_eq!(g.last(), Some((10_000_000_000, turn)));
    }

    #[test]
    fn stamps_more_than_i64_max_apart_are_a_gap_not_an_overflow() {
        let mut g = OdometryGate::new(LIMITS);
        assert_eq!(g.admit(None, i64::MIN + 1, &x(0.0)), Ok(Admitted::First));
        assert!(matches!(
            g.admit(None, i64::MAX, &x(0.0)),
            Err(OdometryIssue::Gap { dt_s }) if dt_s > 1e10
        ));
    }

    #[test]
    fn streams_without_seq_check_stamps_only() {
        let mut g = OdometryGate::new(LIMITS);
        assert_eq!(g.admit(None, 5, &x(0.0)), Ok(Admitted::First));
        assert!(g.admit(None, 6, &x(0.0)).is_ok());
        assert!(matches!(
            g.admit(None, 6, &x(0.0)),
            Err(OdometryIssue::TimeNotIncreasing { .. })
        ));
    }
}
