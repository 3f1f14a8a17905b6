//! The zenoh key expressions of a fleet: where a remote robot's messages, the control queryable and the
//! liveliness tokens of daemons and robot owners live, under a fleet's key prefix (`[zenoh] prefix`). Pure
//! string helpers, shared by the daemon, the clients and any monitoring tool.
//!
//! - `<prefix>/robot/<id>/scan`: a [`crate::ScanHeader`]'s bytes, then a [`crate::scan_codec`] payload (client).
//! - `<prefix>/robot/<id>/odom`: an [`crate::Odometry`]'s bytes (client).
//! - `<prefix>/robot/<id>/pose`: a [`crate::PoseEstimate`]'s bytes (the owning daemon).
//! - `<prefix>/robot/<id>/status`: a [`crate::RobotStatus`]'s bytes, with an attachment naming the owning daemon
//!   and the robot's session (the owning daemon, once a housekeeping tick).
//! - `<prefix>/control`: the queryable that takes a [`crate::ControlRequest`]'s bytes and answers a
//!   [`crate::ControlResponse`]'s.
//! - `<prefix>/daemon/<zid>`: the liveliness token of each daemon of the fleet.
//! - `<prefix>/owner/<id>/<zid>`: the liveliness token of the daemon that owns robot `<id>`.

use crate::{PROTOCOL_VERSION, RobotId};

/// The topics of a remote robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RemoteTopic {
    /// Scans, client to daemon.
    Scan,
    /// Odometry, client to daemon.
    Odom,
    /// Pose estimates, daemon to clients.
    Pose,
    /// The robot's status and owner, daemon to the fleet.
    Status,
}

impl RemoteTopic {
    /// The last chunk of the topic's key.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Scan => "scan",
            Self::Odom => "odom",
            Self::Pose => "pose",
            Self::Status => "status",
        }
    }
}

/// `<prefix>/robot/<id>/<topic>`.
pub fn robot_key(prefix: &str, robot: &RobotId, topic: RemoteTopic) -> String {
    format!("{prefix}/robot/{}/{}", robot.as_str(), topic.as_str())
}

/// `<prefix>/robot/*/<topic>`: one topic of every robot.
pub fn every_robot_key(prefix: &str, topic: RemoteTopic) -> String {
    format!("{prefix}/robot/*/{}", topic.as_str())
}

/// `<prefix>/control`.
pub fn control_key(prefix: &str) -> String {
    format!("{prefix}/control")
}

/// `<prefix>/daemon/<zid>`.
pub fn daemon_key(prefix: &str, daemon: &str) -> String {
    format!("{prefix}/daemon/{daemon}")
}

/// `<prefix>/daemon/*`.
pub fn every_daemon_key(prefix: &str) -> String {
    format!("{prefix}/daemon/*")
}

/// `<prefix>/owner/<id>/<zid>`.
pub fn owner_key(prefix: &str, robot: &RobotId, daemon: &str) -> String {
    format!("{prefix}/owner/{}/{daemon}", robot.as_str())
}

/// `<prefix>/owner/*/*`.
pub fn every_owner_key(prefix: &str) -> String {
    format!("{prefix}/owner/*/*")
}

/// The chunks of `key` after `<prefix>/<kind>/`, when it has exactly `n` of them.
fn chunks_after<'k>(prefix: &str, kind: &str, key: &'k str, n: usize) -> Option<Vec<&'k str>> {
    let rest = key.strip_prefix(prefix)?.strip_prefix('/')?;
    let rest = rest.strip_prefix(kind)?.strip_prefix('/')?;
    let chunks: Vec<&str> = rest.split('/').collect();
    (chunks.len() == n && chunks.iter().all(|c| !c.is_empty())).then_some(chunks)
}

/// The robot and topic of a `<prefix>/robot/<id>/<topic>` key.
pub fn parse_robot_key(prefix: &str, key: &str) -> Option<(RobotId, RemoteTopic)> {
    let c = chunks_after(prefix, "robot", key, 2)?;
    let topic = match c[1] {
        "scan" => RemoteTopic::Scan,
        "odom" => RemoteTopic::Odom,
        "pose" => RemoteTopic::Pose,
        "status" => RemoteTopic::Status,
        _ => return None,
    };
    Some((RobotId::new(c[0]).ok()?, topic))
}

/// The daemon of a `<prefix>/daemon/<zid>` key.
pub fn parse_daemon_key<'k>(prefix: &str, key: &'k str) -> Option<&'k str> {
    Some(chunks_after(prefix, "daemon", key, 1)?[0])
}

/// The robot and daemon of a `<prefix>/owner/<id>/<zid>` key.
pub fn parse_owner_key<'k>(prefix: &str, key: &'k str) -> Option<(RobotId, &'k str)> {
    let c = chunks_after(prefix, "owner", key, 2)?;
    Some((RobotId::new(c[0]).ok()?, c[1]))
}

/// The attachment of a status sample: `protocol=<version> daemon=<zid> session=<token as 16 hex digits>`
/// (a [`crate::RobotStatus`] has no version field of its own).
pub fn status_attachment(daemon: &str, session_token: u64) -> String {
    format!("protocol={PROTOCOL_VERSION} daemon={daemon} session={session_token:016x}")
}

/// The daemon and session token of a status attachment of this protocol version (`None` for another version
/// or anything malformed).
pub fn parse_status_attachment(text: &str) -> Option<(&str, u64)> {
    let mut daemon = None;
    let mut token = None;
    let mut version = None;
    for field in text.split(' ') {
        match field.split_once('=')? {
            ("protocol", v) => version = Some(v.parse::<u32>().ok()?),
            ("daemon", d) if !d.is_empty() => daemon = Some(d),
            ("session", t) if t.len() == 16 => token = Some(u64::from_str_radix(t, 16).ok()?),
            _ => return None,
        }
    }
    (version? == PROTOCOL_VERSION).then_some(())?;
    Some((daemon?, token?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_built_and_parsed_back() {
        let r = RobotId::new("r-7").unwrap();
        let p = "site/fleet";
        assert_eq!(
            robot_key(p, &r, RemoteTopic::Scan),
            "site/fleet/robot/r-7/scan"
        );
        for t in [
            RemoteTopic::Scan,
            RemoteTopic::Odom,
            RemoteTopic::Pose,
            RemoteTopic::Status,
        ] {
            assert_eq!(parse_robot_key(p, &robot_key(p, &r, t)), Some((r, t)));
        }
        assert_eq!(parse_robot_key(p, "site/fleet/robot/r-7/other"), None);
        assert_eq!(parse_robot_key(p, "site/fleet/robot/r-7/scan/x"), None);
        assert_eq!(parse_robot_key(p, "other/robot/r-7/scan"), None);
        assert_eq!(parse_robot_key(p, "site/fleet/robot/bad!/scan"), None);
        assert_eq!(
            parse_owner_key(p, &owner_key(p, &r, "a1b2")),
            Some((r, "a1b2"))
        );
        assert_eq!(parse_owner_key(p, "site/fleet/owner/r-7"), None);
        assert_eq!(parse_daemon_key(p, &daemon_key(p, "ff")), Some("ff"));
        assert_eq!(parse_daemon_key(p, "site/fleet/daemon/"), None);
        assert_eq!(control_key(p), "site/fleet/control");
        assert_eq!(every_owner_key(p), "site/fleet/owner/*/*");
    }

    #[test]
    fn the_status_attachment_round_trips_and_rejects_garbage() {
        let a = status_attachment("c0ffee", 0x1234);
        assert_eq!(
            a,
            format!("protocol={PROTOCOL_VERSION} daemon=c0ffee session=0000000000001234")
        );
        assert_eq!(parse_status_attachment(&a), Some(("c0ffee", 0x1234)));
        let v = format!("protocol={PROTOCOL_VERSION}");
        assert_eq!(parse_status_attachment(&format!("{v} daemon=x")), None);
        assert_eq!(
            parse_status_attachment(&format!("{v} daemon=x session=12")),
            None
        );
        let bad_hex = format!("{v} daemon=x session=zzzzzzzzzzzzzzzz");
        assert_eq!(parse_status_attachment(&bad_hex), None);
        let who = format!("{v} who=x session=0000000000000001");
        assert_eq!(parse_status_attachment(&who), None);
        // No version, or another one: not ours to read.
        assert_eq!(
            parse_status_attachment("daemon=x session=0000000000000001"),
            None
        );
        let other = format!(
            "protocol={} daemon=x session=0000000000000001",
            PROTOCOL_VERSION + 1
        );
        assert_eq!(parse_status_attachment(&other), None);
    }
}
