//! What every zenoh participant of a fleet shares: the session config of a mode and its endpoints (the daemon's
//! `[zenoh]`, `mcl-dlf router`, `mcl-dlf watch`), and a robot's status sample read back.

use super::config::ZenohMode;
use super::link::FleetError;
use mcl_dlf_proto::fleet_keys::{RemoteTopic, parse_robot_key, parse_status_attachment};
use mcl_dlf_proto::{RobotId, RobotStatus, from_bytes};
use zenoh::sample::Sample;

/// zenoh's config: `mode`, the endpoints to listen on (none in client mode) and to connect to, and UDP multicast
/// scouting on or off.
pub fn zenoh_config(
    mode: ZenohMode,
    listen: &[String],
    connect: &[String],
    multicast_scouting: bool,
) -> Result<zenoh::Config, FleetError> {
    let mut c = zenoh::Config::default();
    let mut set = |key: &'static str, value: String| {
        c.insert_json5(key, &value)
            .map_err(|source| FleetError::Config { key, source })
    };
    let json = |list: &[String]| serde_json::to_string(list).unwrap_or_else(|_| "[]".into());
    set("mode", format!("\"{}\"", mode.as_str()))?;
    set("connect/endpoints", json(connect))?;
    if mode != ZenohMode::Client {
        set("listen/endpoints", json(listen))?;
    }
    set("scouting/multicast/enabled", multicast_scouting.to_string())?;
    Ok(c)
}

/// A robot's status as a daemon published it on `<prefix>/robot/<id>/status`.
#[derive(Debug, Clone)]
pub struct StatusSample {
    /// The robot (from the key).
    pub robot: RobotId,
    /// The daemon that holds it (its zenoh id, from the attachment).
    pub daemon: String,
    /// The robot's session token (0: none; a local robot's never leaves its host).
    pub session_token: u64,
    /// The status.
    pub status: RobotStatus,
}

/// Reads a status sample of this protocol version; `None` for anything else (another key, attachment, version
/// or layout): statuses are hints, never commands.
pub fn read_status(prefix: &str, s: &Sample) -> Option<StatusSample> {
    let (robot, topic) = parse_robot_key(prefix, s.key_expr().as_str())?;
    if topic != RemoteTopic::Status {
        return None;
    }
    let attachment = s.attachment()?.try_to_string().ok()?;
    let (daemon, session_token) = parse_status_attachment(&attachment)?;
    let status: RobotStatus = from_bytes(&s.payload().to_bytes()).ok()?;
    Some(StatusSample {
        robot,
        daemon: daemon.to_string(),
        session_token,
        status,
    })
}
