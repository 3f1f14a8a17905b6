//! The daemon's state file (`<state_dir>/robots.json`): each robot's last pose, written atomically at shutdown
//! (temporary file, fsync, rename, fsync of the folder) and read at start to resume the robots. A state file
//! belongs to one map (by id); it is ignored for another map.
//!
//! This module reads and writes the file only; deciding what to do with a saved pose is the daemon's job.

use super::ServiceError;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Version of the state file layout.
pub const STATE_VERSION: u32 = 1;
/// File name inside the state folder.
pub const STATE_FILE: &str = "robots.json";

/// Everything the state file holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SavedState {
    /// [`STATE_VERSION`].
    pub version: u32,
    /// Id of the map the poses are in.
    pub map_id: String,
    /// Id of the weights in use.
    pub weights_id: String,
    /// Wall-clock time of the save, nanoseconds since the Unix epoch.
    pub saved_unix_ns: i64,
    /// One entry per robot.
    pub robots: Vec<SavedRobot>,
}

/// One robot's saved state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SavedRobot {
    /// Robot id.
    pub id: String,
    /// Status at shutdown (`initializing`, `converging`, `tracking`, `lost`).
    pub status: String,
    /// Last fused map pose `T_map_base`: x, y, z (m), quaternion x, y, z, w.
    pub pose: [f64; 7],
    /// Stamp of that pose's input, nanoseconds.
    pub stamp_ns: i64,
    /// Filter updates run.
    pub updates: u64,
}

/// Path of the state file in `dir`.
pub fn state_path(dir: &Path) -> PathBuf {
    dir.join(STATE_FILE)
}

fn state_err(path: &Path, reason: impl std::fmt::Display) -> ServiceError {
    ServiceError::State {
        path: path.to_path_buf(),
        reason: reason.to_string(),
    }
}

/// Writes the state file atomically: readers see the old file or the new one, never a partial one.
pub fn write_state(dir: &Path, state: &SavedState) -> Result<PathBuf, ServiceError> {
    std::fs::create_dir_all(dir).map_err(|e| state_err(dir, e))?;
    let path = state_path(dir);
    let tmp = dir.join(format!(".{STATE_FILE}.tmp-{}", std::process::id()));
    let json = serde_json::to_vec_pretty(state).map_err(|e| state_err(&path, e))?;
    let write = || -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(&json)?;
        f.write_all(b"\n")?;
        f.sync_all()?;
        drop(f);
        std::fs::rename(&tmp, &path)?;
        std::fs::File::open(dir)?.sync_all()
    };
    write().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        state_err(&path, e)
    })?;
    Ok(path)
}

/// Reads the state file of `dir`: `Ok(None)` when there is none, an error naming the file when it is unreadable
/// or not a state file of this version.
pub fn read_state(dir: &Path) -> Result<Option<SavedState>, ServiceError> {
    let path = state_path(dir);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(state_err(&path, e)),
    };
    let state: SavedState = serde_json::from_str(&text).map_err(|e| state_err(&path, e))?;
    if state.version != STATE_VERSION {
        return Err(state_err(
            &path,
            format!(
                "version {}, this build reads version {STATE_VERSION}",
                state.version
            ),
        ));
    }
    if let Some(r) = state
        .robots
        .iter()
        .find(|r| r.pose.iter().any(|v| !v.is_finite()))
    {
        return Err(state_err(
            &path,
            format!("robot {:?}: non-finite pose", r.id),
        ));
    }
    Ok(Some(state))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> SavedState {
        SavedState {
            version: STATE_VERSION,
            map_id: "map:m:0123".into(),
            weights_id: "w".into(),
            saved_unix_ns: 5,
            robots: vec![SavedRobot {
                id: "r1".into(),
                status: "tracking".into(),
                pose: [1.0, 2.0, 0.0, 0.0, 0.0, 0.0, 1.0],
                stamp_ns: 7,
                updates: 3,
            }],
        }
    }

    #[test]
    fn state_round_trips_and_bad_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let sub = dir.path().join("new");
        assert_eq!(read_state(&sub).unwrap(), None);
        let p = write_state(&sub, &sample()).unwrap();
        assert_eq!(p, sub.join(STATE_FILE));
        assert_eq!(read_state(&sub).unwrap(), Some(sample()));
        // No temporary file is left behind.
        assert_eq!(std::fs::read_dir(&sub).unwrap().count(), 1);
        std::fs::write(&p, "{ not json").unwrap();
        let e = read_state(&sub).unwrap_err().to_string();
        assert!(e.contains(STATE_FILE), "{e}");
        let mut s = sample();
        s.version = 99;
        std::fs::write(&p, serde_json::to_string(&s).unwrap()).unwrap();
        assert!(
            read_state(&sub)
                .unwrap_err()
                .to_string()
                .contains("version 99")
        );
        let json = serde_json::to_string(&sample())
            .unwrap()
            .replace("2.0", "1e999");
        std::fs::write(&p, json).unwrap();
        assert!(read_state(&sub).is_err());
    }

    #[test]
    fn an_unwritable_state_folder_is_an_error_not_a_panic() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("plain-file");
        std::fs::write(&file, "x").unwrap();
        let e = write_state(&file.join("sub"), &sample()).unwrap_err();
        assert!(matches!(e, ServiceError::State { .. }), "{e}");
    }
}
