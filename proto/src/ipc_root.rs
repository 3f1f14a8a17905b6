//! Where the daemon and its clients meet: iceoryx2's resource folder (its nodes, services and sockets) and the
//! prefix of its shared-memory objects in `/dev/shm`.
//!
//! By default both come from iceoryx2's own config (`/tmp/iceoryx2/`, prefix `iox2_`). A deployment names another
//! folder: the daemon's `[ipc] root_path`, a client's [`IPC_ROOT_ENV`] (or its explicit argument). The systemd
//! unit puts it under the daemon's runtime directory, where only its group may enter.
//!
//! Shared memory is not under that folder (POSIX shared memory has one flat namespace), and its names come from
//! the service names, which every daemon shares. So a folder of our own also gets a prefix of its own,
//! [`shm_prefix`], derived from the folder alone: two daemons with two folders never open each other's
//! segments, and a client finds the daemon's from the folder it was given. The Python client
//! (`clients/python/mcl_dlf/client.py`) derives the same prefix; `tests/proto_layout.rs` checks they agree.

use iceoryx2::config::Config;
use iceoryx2::prelude::{FileName, Path, SemanticString};

/// The environment variable from which a client takes the daemon's resource folder (the daemon's
/// `[ipc] root_path`); unset or empty, the client uses iceoryx2's own config as the daemon does.
pub const IPC_ROOT_ENV: &str = "MCL_DLF_IPC_ROOT";

/// The longest resource folder accepted, in bytes: iceoryx2's paths hold 255, and its node and service folders
/// and file names go below it.
pub const MAX_IPC_ROOT_LEN: usize = 160;

/// Why a resource folder cannot be used.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum IpcRootError {
    /// The folder is not an absolute path.
    NotAbsolute(String),
    /// The folder is longer than [`MAX_IPC_ROOT_LEN`] bytes.
    TooLong(usize),
    /// iceoryx2 does not accept the path (a character it does not allow, such as a space).
    Refused(String),
}

impl core::fmt::Display for IpcRootError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            IpcRootError::NotAbsolute(p) => {
                write!(
                    f,
                    "the iceoryx2 resource folder {p:?} is not an absolute path"
                )
            }
            IpcRootError::TooLong(n) => write!(
                f,
                "the iceoryx2 resource folder has {n} bytes, at most {MAX_IPC_ROOT_LEN} allowed"
            ),
            IpcRootError::Refused(p) => write!(
                f,
                "iceoryx2 does not accept {p:?} as a folder (letters, digits and . _ - / only)"
            ),
        }
    }
}

impl std::error::Error for IpcRootError {}

/// The folder as iceoryx2 stores it: normalised, with one trailing `/`.
pub fn normalized_root(root: &str) -> Result<String, IpcRootError> {
    if !root.starts_with('/') {
        return Err(IpcRootError::NotAbsolute(root.to_string()));
    }
    let mut parts: Vec<&str> = Vec::new();
    for part in root.split('/').filter(|p| !p.is_empty() && *p != ".") {
        if part == ".." {
            parts.pop();
        } else {
            parts.push(part);
        }
    }
    let s = format!("/{}/", parts.join("/")).replace("//", "/");
    if s.len() > MAX_IPC_ROOT_LEN {
        return Err(IpcRootError::TooLong(s.len()));
    }
    let allowed = |c: char| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-' | '/');
    if !s.chars().all(allowed) {
        return Err(IpcRootError::Refused(root.to_string()));
    }
    Ok(s)
}

/// 32-bit FNV-1a of `bytes` (the Python client computes the same).
fn fnv1a32(bytes: &[u8]) -> u32 {
    bytes.iter().fold(0x811c_9dc5u32, |h, b| {
        (h ^ u32::from(*b)).wrapping_mul(0x0100_0193)
    })
}

/// The shared-memory prefix of a resource folder (normalised by [`normalized_root`]): `iox2_` and the folder's
/// 32-bit FNV-1a hash in hex, so that every segment still reads as iceoryx2's.
pub fn shm_prefix(normalized_root: &str) -> String {
    format!("iox2_{:08x}_", fnv1a32(normalized_root.as_bytes()))
}

/// `base` (iceoryx2's own config) with its resource folder and prefix set for `root`, or `base` unchanged when
/// `root` is `None` or empty.
pub fn ipc_config(base: &Config, root: Option<&str>) -> Result<Config, IpcRootError> {
    let mut config = base.clone();
    let Some(root) = root.filter(|r| !r.is_empty()) else {
        return Ok(config);
    };
    let normalized = normalized_root(root)?;
    let path =
        Path::new(normalized.as_bytes()).map_err(|_| IpcRootError::Refused(root.to_string()))?;
    let prefix = FileName::new(shm_prefix(&normalized).as_bytes())
        .map_err(|_| IpcRootError::Refused(root.to_string()))?;
    config.global.set_root_path(&path);
    config.global.prefix = prefix;
    Ok(config)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_folder_is_normalised_and_checked() {
        assert_eq!(
            normalized_root("/run/mcl-dlf/iceoryx2").unwrap(),
            "/run/mcl-dlf/iceoryx2/"
        );
        assert_eq!(normalized_root("//run/./x/../y//").unwrap(), "/run/y/");
        assert_eq!(normalized_root("/").unwrap(), "/");
        assert_eq!(
            normalized_root("run/x"),
            Err(IpcRootError::NotAbsolute("run/x".into()))
        );
        assert!(matches!(
            normalized_root("/has space"),
            Err(IpcRootError::Refused(_))
        ));
        let long = format!("/{}", "a".repeat(MAX_IPC_ROOT_LEN));
        assert_eq!(
            normalized_root(&long),
            Err(IpcRootError::TooLong(MAX_IPC_ROOT_LEN + 2))
        );
    }

    #[test]
    fn the_prefix_is_fnv1a_of_the_folder() {
        // FNV-1a reference values: the empty input is the offset basis, "a" is 0xe40c292c.
        assert_eq!(fnv1a32(b""), 0x811c_9dc5);
        assert_eq!(fnv1a32(b"a"), 0xe40c_292c);
        assert_eq!(shm_prefix("a"), "iox2_e40c292c_");
        assert_ne!(shm_prefix("/run/a/"), shm_prefix("/run/b/"));
    }

    #[test]
    fn the_config_gets_the_folder_and_its_prefix_or_stays_as_it_was() {
        let base = Config::default();
        assert_eq!(ipc_config(&base, None).unwrap(), base);
        assert_eq!(ipc_config(&base, Some("")).unwrap(), base);
        let c = ipc_config(&base, Some("/run/mcl-dlf/iceoryx2")).unwrap();
        assert_eq!(c.global.root_path().to_string(), "/run/mcl-dlf/iceoryx2/");
        assert_eq!(
            c.global.prefix.to_string(),
            shm_prefix("/run/mcl-dlf/iceoryx2/")
        );
        assert_eq!(c.global.service, base.global.service);
        assert!(ipc_config(&base, Some("relative")).is_err());
    }
}
