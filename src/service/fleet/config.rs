//! The `[zenoh]` section: whether the daemon also serves robots on other hosts over zenoh, how it joins the
//! key space (mode, endpoints), and the key prefix that names the fleet. Parsing and checks only.

use serde::{Deserialize, Serialize};

/// How the daemon's zenoh session takes part in the network (zenoh's own modes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ZenohMode {
    /// Connects to its `connect` endpoints and to peers it hears of; listens on `listen`: a daemon that robots
    /// connect to directly. (Daemons that are peers of one router do not see each other's tokens through it:
    /// a fleet's daemons are its clients.)
    #[default]
    Peer,
    /// Connects to one router of `connect`, which must be up when the session opens (and listens on nothing): the
    /// mode of a fleet's daemons.
    Client,
    /// Routes for others too, like a zenoh router would.
    Router,
}

impl ZenohMode {
    /// zenoh's name of the mode.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Peer => "peer",
            Self::Client => "client",
            Self::Router => "router",
        }
    }
}

/// The daemon's zenoh transport (off unless `enabled`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ZenohConfig {
    /// Serve robots over zenoh as well as over iceoryx2.
    pub enabled: bool,
    /// `peer`, `client` or `router`.
    pub mode: ZenohMode,
    /// Endpoints to listen on, e.g. `["tcp/0.0.0.0:7447"]` (this build carries TCP links only).
    pub listen: Vec<String>,
    /// Endpoints to connect to, e.g. `["tcp/10.0.0.1:7447"]` (a router, or peers).
    pub connect: Vec<String>,
    /// Find peers by UDP multicast on the local network as well (zenoh's scouting). Off: only `connect`.
    pub multicast_scouting: bool,
    /// The key prefix that names the fleet: every daemon and robot of one fleet uses the same one. Its robots'
    /// keys are `<prefix>/robot/<id>/{scan,odom,pose,status}`, the control queryable `<prefix>/control`.
    pub prefix: String,
    /// When another daemon of the fleet vanishes, take over its robots (each by exactly one daemon, the least
    /// loaded), seeded from their last published pose.
    pub takeover: bool,
    /// How long a robot's owner must have been gone before a takeover, seconds: the other daemons' views settle
    /// (the owner's daemon token vanishes with its robot tokens) so that they agree who takes it.
    pub takeover_settle_s: f64,
}

impl Default for ZenohConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            mode: ZenohMode::Peer,
            listen: Vec::new(),
            connect: Vec::new(),
            multicast_scouting: false,
            prefix: "mcl-dlf".into(),
            takeover: true,
            takeover_settle_s: 0.3,
        }
    }
}

/// Why a `[zenoh]` value is not acceptable: the key and the reason.
pub(crate) type Invalid = (String, String);

/// Checks an endpoint: `tcp/<host>:<port>`, the one link this build has.
pub fn check_endpoint(e: &str) -> Result<(), String> {
    let Some(addr) = e.strip_prefix("tcp/") else {
        return Err(format!(
            "{e:?}: only tcp/<host>:<port> endpoints (this build has TCP links only)"
        ));
    };
    let Some((host, port)) = addr.rsplit_once(':') else {
        return Err(format!("{e:?}: no port (tcp/<host>:<port>)"));
    };
    if host.is_empty() {
        return Err(format!("{e:?}: no host"));
    }
    port.parse::<u16>()
        .map_err(|_| format!("{e:?}: port {port:?} is not a number from 0 to 65535"))?;
    Ok(())
}

/// Checks a key prefix: one or more chunks of `[A-Za-z0-9_-]` separated by `/`.
pub fn check_prefix(p: &str) -> Result<(), String> {
    if p.is_empty() || p.len() > 200 {
        return Err(format!("{p:?}: 1 to 200 bytes"));
    }
    for chunk in p.split('/') {
        if chunk.is_empty() {
            return Err(format!(
                "{p:?}: an empty chunk (a leading, trailing or double '/')"
            ));
        }
        if let Some(c) = chunk
            .chars()
            .find(|c| !(c.is_ascii_alphanumeric() || *c == '_' || *c == '-'))
        {
            return Err(format!(
                "{p:?}: {c:?} (chunks of A-Z, a-z, 0-9, _ and - separated by /; no wildcards)"
            ));
        }
    }
    Ok(())
}

impl ZenohConfig {
    /// Checks every value; the error names the key.
    pub(crate) fn validate(&self) -> Result<(), Invalid> {
        let invalid = |key: &str, reason: String| (format!("zenoh.{key}"), reason);
        check_prefix(&self.prefix).map_err(|r| invalid("prefix", r))?;
        for (key, list) in [("listen", &self.listen), ("connect", &self.connect)] {
            for e in list {
                check_endpoint(e).map_err(|r| invalid(key, r))?;
            }
        }
        if self.enabled && self.mode == ZenohMode::Client && self.connect.is_empty() {
            return Err(invalid(
                "connect",
                "mode \"client\" needs a router to connect to".into(),
            ));
        }
        let t = self.takeover_settle_s;
        if !(t.is_finite() && (0.0..=10.0).contains(&t)) {
            return Err(invalid(
                "takeover_settle_s",
                format!("{t}: 0 to 10 seconds"),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_and_prefixes_are_checked_with_the_reason() {
        assert!(check_endpoint("tcp/10.0.0.1:7447").is_ok());
        assert!(check_endpoint("tcp/[::1]:7447").is_ok());
        assert!(check_endpoint("tcp/router.local:7447").is_ok());
        assert!(
            check_endpoint("udp/10.0.0.1:7447")
                .unwrap_err()
                .contains("TCP links only")
        );
        assert!(
            check_endpoint("tcp/10.0.0.1")
                .unwrap_err()
                .contains("no port")
        );
        assert!(check_endpoint("tcp/:7447").unwrap_err().contains("no host"));
        assert!(check_endpoint("tcp/h:99999").unwrap_err().contains("99999"));
        assert!(check_prefix("mcl-dlf").is_ok());
        assert!(check_prefix("site_3/fleet-a").is_ok());
        assert!(check_prefix("").is_err());
        assert!(check_prefix("a//b").unwrap_err().contains("empty chunk"));
        assert!(check_prefix("a/*").unwrap_err().contains("wildcards"));
        assert!(check_prefix("a/b/").is_err());
    }

    #[test]
    fn the_section_names_the_bad_key() {
        let mut c = ZenohConfig::default();
        assert!(c.validate().is_ok());
        c.connect = vec!["tcp/x".into()];
        assert_eq!(c.validate().unwrap_err().0, "zenoh.connect");
        c.connect.clear();
        c.enabled = true;
        c.mode = ZenohMode::Client;
        assert_eq!(c.validate().unwrap_err().0, "zenoh.connect");
        c.mode = ZenohMode::Peer;
        c.takeover_settle_s = -1.0;
        assert_eq!(c.validate().unwrap_err().0, "zenoh.takeover_settle_s");
    }
}
