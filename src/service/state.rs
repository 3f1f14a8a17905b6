//! The daemon's state file (`<state_dir>/robots.json`): each robot's last pose, written atomically at shutdown
//! (temporary file, fsync, rename, fsync of the folder) and read at start to resume the robots. A state file
//! belongs to one map (by id); it is ignored for another map. Each write keeps the file it replaces as
//! `robots.json.prev`; at start a damaged state file is moved aside (`robots.json.bad-<unix ns>`, kept for
//! inspection, never overwritten) and the previous one is used instead ([`load_state`]).
//!
//! This module reads and writes the file, and decides, as pure functions, what goes into it
//! ([`saved_robot`]) and what the daemon does with it at start ([`resume_plan`]); the daemon carries that out.

use super::ServiceError;
use super::wire::{pose_from_wire, pose_to_wire, status_to_wire};
use crate::geometry::{Pose, StampNs};
use crate::localizer::Status;
use mcl_dlf_proto::{RobotId, WirePose};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use std::num::NonZeroU64;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};

/// Version of the state file layout.
pub const STATE_VERSION: u32 = 1;
/// File name inside the state folder.
pub const STATE_FILE: &str = "robots.json";
/// The state file that the last write replaced, inside the state folder.
pub const PREVIOUS_STATE_FILE: &str = "robots.json.prev";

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
    /// Status at shutdown (`initializing`, `converging`, `tracking`, `unconfirmed`, `lost`); only `tracking`
    /// resumes from the saved pose.
    pub status: String,
    /// Last fused map pose `T_map_base`: x, y, z (m), quaternion x, y, z, w.
    pub pose: [f64; 7],
    /// Stamp of that pose's input, nanoseconds.
    pub stamp_ns: i64,
    /// Filter updates run.
    pub updates: u64,
    /// Token of the robot's session, so that its client's token still works after a restart (absent: nobody
    /// held one). The file is written readable by its owner only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub session_token: Option<u64>,
    /// `converging` from a pose hint or saved pose that was not refused yet: the pose continues that prior, and
    /// a restart resumes from it as from a `tracking` one (a crash during the check does not lose the track).
    #[serde(default)]
    pub on_prior: bool,
    /// `T_map_odom` when the pose was saved, `[x, y, z, qx, qy, qz, qw]`: with the same client's odometry after a
    /// restart, the robot's motion since the save is applied instead of lost (absent in older files).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub t_map_odom: Option<[f64; 7]>,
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

/// Checks, before the map is read, that the daemon will be able to keep its state in `dir`, and leaves nothing
/// behind: an existing `dir` must be a folder that takes a file; a missing one, a folder that can be created under
/// its nearest existing ancestor (which must take a file). [`prepare_state_dir`] creates it once the map has loaded,
/// so a start that fails on its map writes nothing.
pub fn check_state_dir(dir: &Path) -> Result<(), ServiceError> {
    let err = |source: std::io::Error| ServiceError::StateDir {
        path: dir.to_path_buf(),
        source,
    };
    let not_a_dir = || err(std::io::Error::from(std::io::ErrorKind::NotADirectory));
    let mut at = Some(dir);
    while let Some(p) = at {
        let p = if p.as_os_str().is_empty() {
            Path::new(".")
        } else {
            p
        };
        if p.exists() {
            if !p.is_dir() {
                return Err(not_a_dir());
            }
            let probe = p.join(format!(".mcl-dlf-write-test-{}", std::process::id()));
            std::fs::write(&probe, b"").map_err(err)?;
            return std::fs::remove_file(&probe).map_err(err);
        }
        at = p.parent();
    }
    Ok(())
}

/// Makes sure the daemon can keep its state in `dir` before it serves anyone: the folder is checked
/// ([`check_state_dir`], which writes and removes a probe file) and created when missing (with its parents).
/// Returns whether the folder was created. An
/// unusable folder is [`ServiceError::StateDir`] at start, not a lost state file at shutdown.
pub fn prepare_state_dir(dir: &Path) -> Result<bool, ServiceError> {
    check_state_dir(dir)?;
    let created = !dir.exists();
    std::fs::create_dir_all(dir).map_err(|source| ServiceError::StateDir {
        path: dir.to_path_buf(),
        source,
    })?;
    Ok(created)
}

/// Writes the state file atomically: readers see the old file or the new one, never a partial one.
pub fn write_state(dir: &Path, state: &SavedState) -> Result<PathBuf, ServiceError> {
    std::fs::create_dir_all(dir).map_err(|e| state_err(dir, e))?;
    let path = state_path(dir);
    let tmp = dir.join(format!(".{STATE_FILE}.tmp-{}", std::process::id()));
    let json = serde_json::to_vec_pretty(state).map_err(|e| state_err(&path, e))?;
    let write = || -> std::io::Result<()> {
        // Owner-only: the file holds the robots' session tokens.
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .mode(0o600)
            .open(&tmp)?;
        f.write_all(&json)?;
        f.write_all(b"\n")?;
        f.sync_all()?;
        drop(f);
        // The replaced file stays as the previous one: a crash between the renames leaves it to load.
        if path.exists() {
            std::fs::rename(&path, dir.join(PREVIOUS_STATE_FILE))?;
        }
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
    read_state_file(&state_path(dir))
}

/// Reads one state file (see [`read_state`]).
fn read_state_file(path: &Path) -> Result<Option<SavedState>, ServiceError> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(state_err(path, e)),
    };
    let state: SavedState = serde_json::from_str(&text).map_err(|e| state_err(path, e))?;
    if state.version != STATE_VERSION {
        return Err(state_err(
            path,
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
            path,
            format!("robot {:?}: non-finite pose", r.id),
        ));
    }
    Ok(Some(state))
}

/// Which file [`load_state`] resumed from.
#[derive(Debug, Clone, PartialEq)]
pub enum StateSource {
    /// The state file.
    Current,
    /// The previous state file: the current one was missing (a crash between the renames of a write) or
    /// refused (`refused` says why; the file was moved to `kept_as`, or stays where it was when `None`).
    Previous {
        /// Why the current file was not used (`None`: there was none).
        refused: Option<String>,
        /// Where the refused file now is.
        kept_as: Option<PathBuf>,
    },
}

/// The state to resume from at start: the state file, else the previous one. A damaged or unreadable state
/// file is moved aside (so that the next write cannot turn it into the previous file) and the previous one is
/// read instead. `Ok(None)`: neither exists. An error: the state file is refused and no previous one can be
/// read (its error, with the previous file's, if any).
pub fn load_state(dir: &Path) -> Result<Option<(SavedState, StateSource)>, ServiceError> {
    let previous = || read_state_file(&dir.join(PREVIOUS_STATE_FILE));
    let (refused, kept_as) = match read_state(dir) {
        Ok(Some(s)) => return Ok(Some((s, StateSource::Current))),
        Ok(None) => (None, None),
        Err(e) => {
            let path = state_path(dir);
            let unix_ns = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos());
            let aside = dir.join(format!("{STATE_FILE}.bad-{unix_ns}"));
            let kept = std::fs::rename(&path, &aside).ok().map(|_| aside);
            (Some(e), kept)
        }
    };
    match (previous(), refused) {
        (Ok(Some(s)), refused) => Ok(Some((
            s,
            StateSource::Previous {
                refused: refused.map(|e| e.to_string()),
                kept_as,
            },
        ))),
        (Ok(None), None) => Ok(None),
        (Ok(None), Some(e)) => Err(e),
        (Err(p), None) => Err(p),
        (Err(p), Some(e)) => Err(state_err(
            &state_path(dir),
            format!("{e}; the previous state file is refused too: {p}"),
        )),
    }
}

impl SavedState {
    /// The state of `robots` on map `map_id`, saved now.
    pub(crate) fn now(map_id: &str, weights_id: &str, robots: Vec<SavedRobot>) -> Self {
        Self {
            version: STATE_VERSION,
            map_id: map_id.to_string(),
            weights_id: weights_id.to_string(),
            saved_unix_ns: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX)),
            robots,
        }
    }
}

/// What a robot reports of itself for the state file.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct LastState {
    /// The last fused map pose.
    pub(crate) pose: Pose,
    /// Its input's stamp.
    pub(crate) stamp_ns: StampNs,
    /// The status published with it.
    pub(crate) status: Status,
    /// Filter updates run since the robot's localizer started.
    pub(crate) updates: u64,
    /// The pose continues a pose hint or saved pose that is still being verified.
    pub(crate) on_prior: bool,
    /// `T_map_odom` of the fused pose.
    pub(crate) t_map_odom: Pose,
}

/// A pose as the state file's `[x, y, z, qx, qy, qz, qw]`.
pub(crate) fn pose_to_saved(p: &Pose) -> [f64; 7] {
    let w = pose_to_wire(p);
    let ([x, y, z], [qx, qy, qz, qw]) = (w.position, w.orientation);
    [x, y, z, qx, qy, qz, qw]
}

/// The state file's `[x, y, z, qx, qy, qz, qw]` as a pose; `None` when it is not one (zero quaternion, NaN).
pub(crate) fn pose_from_saved(a: &[f64; 7]) -> Option<Pose> {
    let [x, y, z, qx, qy, qz, qw] = *a;
    pose_from_wire(&WirePose {
        position: [x, y, z],
        orientation: [qx, qy, qz, qw],
    })
}

/// The entry of robot `id` for the state file: its own last state, or, while it has run no update since it was
/// resumed, the entry it was resumed from (a stop before its first fix keeps the prior instead of losing it).
pub(crate) fn saved_robot(
    id: &RobotId,
    last: LastState,
    resumed_from: Option<&SavedRobot>,
    session_token: Option<NonZeroU64>,
) -> SavedRobot {
    let LastState {
        pose,
        stamp_ns,
        status,
        updates,
        on_prior,
        t_map_odom,
    } = last;
    let session_token = session_token.map(NonZeroU64::get);
    if updates == 0
        && let Some(old) = resumed_from
    {
        return SavedRobot {
            session_token,
            ..old.clone()
        };
    }
    SavedRobot {
        id: id.as_str().to_string(),
        status: status_to_wire(status).as_str().to_string(),
        pose: pose_to_saved(&pose),
        stamp_ns,
        updates,
        session_token,
        on_prior: on_prior && status == Status::Converging,
        t_map_odom: Some(pose_to_saved(&t_map_odom)),
    }
}

/// What the daemon does with one robot of a state file: register it, and start it from `prior` when there is one.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ResumeStep {
    /// The robot.
    pub(crate) id: RobotId,
    /// The saved pose to start from (the robot was tracking), or `None` (it starts in global localization).
    pub(crate) prior: Option<Pose>,
    /// The entry it comes from (kept until the robot has a fix of its own).
    pub(crate) entry: SavedRobot,
    /// `T_map_odom` at the save, when the entry has a valid one and a prior.
    pub(crate) t_map_odom: Option<Pose>,
    /// Wall-clock time of the save, nanoseconds since the Unix epoch.
    pub(crate) saved_unix_ns: i64,
}

/// The saved statuses of a tracked robot: its pose is a prior at restart. An `unconfirmed` track is one whose last
/// update had no support (off the map, a changed scene, or a contradiction the rules have not yet ruled on); the
/// tracker's rules go on from it after the restart as they would have without one.
const TRACKED: [&str; 2] = ["tracking", "unconfirmed"];

impl ResumeStep {
    /// Whether the robot's track goes on from its saved pose rather than the pose being a hint to verify: it was
    /// tracked (`tracking`, or `unconfirmed`: tracked without support at its last update, as off the map) with a
    /// valid `T_map_odom` (so its client's odometry carries the pose across the gap), and the
    /// save is at most `track_within_s` seconds old at `now_unix_ns` (a crash and restart; after a longer
    /// stop the robot may have been moved). A save from the future (a clock step) is verified too.
    pub(crate) fn resumes_track(&self, now_unix_ns: i64, track_within_s: f64) -> bool {
        let age_ns = i128::from(now_unix_ns) - i128::from(self.saved_unix_ns);
        let within_ns = (track_within_s * 1e9) as i128;
        self.prior.is_some()
            && self.t_map_odom.is_some()
            && TRACKED.contains(&self.entry.status.as_str())
            && (0..=within_ns).contains(&age_ns)
    }
}

/// Why a state file is not used at all.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub(crate) enum NoResume {
    /// The poses are in another map.
    #[error("the state file is for map {saved}, serving {serving}")]
    OtherMap {
        /// The state file's map id.
        saved: String,
        /// The map being served.
        serving: String,
    },
}

/// The robots of `saved` to resume on map `map_id`, in file order: every entry with a valid id (others are
/// logged and skipped), with its pose as the prior where it was tracking with a valid pose. A state file of
/// another map gives none.
pub(crate) fn resume_plan(saved: SavedState, map_id: &str) -> Result<Vec<ResumeStep>, NoResume> {
    if saved.map_id != map_id {
        return Err(NoResume::OtherMap {
            saved: saved.map_id,
            serving: map_id.to_string(),
        });
    }
    let mut seen = BTreeMap::new();
    let mut steps = Vec::new();
    for entry in saved.robots {
        let Ok(id) = RobotId::new(&entry.id) else {
            tracing::warn!("state file: invalid robot id {:?} skipped", entry.id);
            continue;
        };
        if seen.insert(id, ()).is_some() {
            tracing::warn!(
                "state file: robot {:?} listed twice, the first kept",
                entry.id
            );
            continue;
        }
        let prior = match entry.status.as_str() {
            s if TRACKED.contains(&s) => pose_from_saved(&entry.pose),
            "converging" if entry.on_prior => pose_from_saved(&entry.pose),
            _ => None,
        };
        let t_map_odom = prior
            .and(entry.t_map_odom.as_ref())
            .and_then(pose_from_saved);
        steps.push(ResumeStep {
            id,
            prior,
            entry,
            t_map_odom,
            saved_unix_ns: saved.saved_unix_ns,
        });
    }
    Ok(steps)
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
                session_token: Some(0x1234_5678_9abc),
                on_prior: false,
                t_map_odom: Some([0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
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
        // It holds session tokens: readable and writable by its owner only.
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&p).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o600, "{mode:o}");
        // A file of a daemon without sessions (no token) still reads.
        let old = serde_json::to_string(&sample())
            .unwrap()
            .replace(",\"session_token\":20015998343868", "");
        assert!(!old.contains("session_token"), "{old}");
        let read: SavedState = serde_json::from_str(&old).unwrap();
        assert_eq!(read.robots[0].session_token, None);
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
    fn a_damaged_state_file_is_kept_aside_and_the_previous_one_resumes() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        assert_eq!(load_state(d).unwrap(), None);
        let first = sample();
        let mut second = sample();
        second.saved_unix_ns += 1;
        write_state(d, &first).unwrap();
        write_state(d, &second).unwrap();
        assert_eq!(
            read_state_file(&d.join(PREVIOUS_STATE_FILE)).unwrap(),
            Some(first.clone())
        );
        assert_eq!(
            load_state(d).unwrap(),
            Some((second.clone(), StateSource::Current))
        );
        // Truncated mid-way (a disk that lost the tail): refused, moved aside, the previous one resumes.
        let text = std::fs::read(state_path(d)).unwrap();
        std::fs::write(state_path(d), &text[..text.len() / 2]).unwrap();
        let Some((
            s,
            StateSource::Previous {
                refused: Some(why),
                kept_as: Some(kept),
            },
        )) = load_state(d).unwrap()
        else {
            panic!("expected the previous state");
        };
        assert_eq!(s, first);
        assert!(why.contains(STATE_FILE), "{why}");
        assert_eq!(
            std::fs::read(&kept).unwrap(),
            &text[..text.len() / 2],
            "the damaged file is kept"
        );
        assert!(!state_path(d).exists());
        // The next write cannot make the damaged file the previous one.
        write_state(d, &second).unwrap();
        assert_eq!(
            read_state_file(&d.join(PREVIOUS_STATE_FILE)).unwrap(),
            Some(first)
        );
        // A crash between the renames: no state file, the previous one resumes.
        std::fs::remove_file(state_path(d)).unwrap();
        assert!(matches!(
            load_state(d).unwrap(),
            Some((
                _,
                StateSource::Previous {
                    refused: None,
                    kept_as: None
                }
            ))
        ));
        // Both damaged: an error naming both, and nothing resumes.
        std::fs::write(state_path(d), "{").unwrap();
        std::fs::write(d.join(PREVIOUS_STATE_FILE), "[").unwrap();
        let e = load_state(d).unwrap_err().to_string();
        assert!(e.contains("previous state file is refused too"), "{e}");
    }

    #[test]
    fn an_unwritable_state_folder_is_an_error_not_a_panic() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("plain-file");
        std::fs::write(&file, "x").unwrap();
        let e = write_state(&file.join("sub"), &sample()).unwrap_err();
        assert!(matches!(e, ServiceError::State { .. }), "{e}");
    }

    #[test]
    fn a_full_disk_while_saving_keeps_the_previous_state() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        write_state(d, &sample()).unwrap();
        let before = std::fs::read(state_path(d)).unwrap();
        // The temporary file of this process is /dev/full: every write to it fails with ENOSPC, as on a full
        // disk (the open itself succeeds, as it would there).
        let tmp = d.join(format!(".{STATE_FILE}.tmp-{}", std::process::id()));
        std::os::unix::fs::symlink("/dev/full", &tmp).unwrap();
        let mut newer = sample();
        newer.saved_unix_ns += 1;
        let e = write_state(d, &newer).unwrap_err().to_string();
        assert!(e.contains(STATE_FILE), "{e}");
        assert!(e.to_lowercase().contains("space"), "{e}");
        // The state file is the previous one, byte for byte, no previous-file rotation happened, and nothing is
        // left behind.
        assert_eq!(std::fs::read(state_path(d)).unwrap(), before);
        assert!(!d.join(PREVIOUS_STATE_FILE).exists());
        assert!(!tmp.exists() && tmp.symlink_metadata().is_err());
        assert_eq!(
            load_state(d).unwrap(),
            Some((sample(), StateSource::Current))
        );
    }

    fn robot(id: &str, status: &str, pose: [f64; 7]) -> SavedRobot {
        SavedRobot {
            id: id.into(),
            status: status.into(),
            pose,
            stamp_ns: 1,
            updates: 2,
            session_token: None,
            on_prior: false,
            t_map_odom: None,
        }
    }

    #[test]
    fn the_plan_resumes_tracking_robots_on_the_same_map_only() {
        let ok = [3.0, 4.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        let mut s = sample();
        s.robots = vec![
            robot("t", "tracking", ok),
            robot("c", "converging", ok),
            robot(
                "bad id with spaces and far too long to be a robot id",
                "tracking",
                ok,
            ),
            robot("z", "tracking", [0.0; 7]),
            robot("t", "lost", ok),
            robot("u", "unconfirmed", ok),
            robot("l", "lost", ok),
        ];
        let plan = resume_plan(s.clone(), "map:m:0123").unwrap();
        let ids: Vec<_> = plan.iter().map(|p| p.id.as_str().to_string()).collect();
        assert_eq!(ids, ["t", "c", "z", "u", "l"]);
        // A track unconfirmed at the save (off the map, say) resumes as one; a lost robot does not.
        assert!(plan[3].prior.is_some());
        assert_eq!(plan[4].prior, None);
        let prior = plan[0]
            .prior
            .expect("a tracking robot resumes from its pose");
        assert!(
            (prior.translation.x - 3.0).abs() < 1e-12 && (prior.translation.y - 4.0).abs() < 1e-12
        );
        assert_eq!(plan[0].entry.status, "tracking");
        // Not tracking, or no valid pose: registered, no prior.
        assert_eq!((plan[1].prior, plan[2].prior), (None, None));
        assert_eq!(
            resume_plan(s, "map:other"),
            Err(NoResume::OtherMap {
                saved: "map:m:0123".into(),
                serving: "map:other".into()
            })
        );
    }

    fn last(pose: Pose, stamp_ns: StampNs, status: Status, updates: u64) -> LastState {
        LastState {
            pose,
            stamp_ns,
            status,
            updates,
            on_prior: false,
            t_map_odom: Pose::identity(),
        }
    }

    #[test]
    fn a_robot_still_verifying_its_prior_resumes_from_where_it_is() {
        let id = RobotId::new("r1").unwrap();
        let here = crate::geometry::pose_from_xy_yaw(30.0, 4.0, 0.2);
        let on_prior = LastState {
            on_prior: true,
            ..last(here, 9, Status::Converging, 3)
        };
        let saved = saved_robot(&id, on_prior, None, None);
        assert!(saved.on_prior, "{saved:?}");
        // Converging in global localization (no prior) resumes nothing; neither does a flag on another status.
        let global = saved_robot(&id, last(here, 9, Status::Converging, 3), None, None);
        let lost = saved_robot(
            &id,
            LastState {
                status: Status::Lost,
                ..on_prior
            },
            None,
            None,
        );
        assert!(!global.on_prior && !lost.on_prior);
        let mut s = sample();
        s.robots = vec![saved, global, lost];
        for (r, name) in s.robots.iter_mut().zip(["p", "g", "l"]) {
            r.id = name.into();
        }
        let plan = resume_plan(s, "map:m:0123").unwrap();
        let prior = plan[0].prior.expect("resumed from the pose on its prior");
        assert!((prior.translation.x - 30.0).abs() < 1e-9);
        assert_eq!((plan[1].prior, plan[2].prior), (None, None));
    }

    #[test]
    fn the_odometry_frame_is_saved_and_resumed_with_the_prior_only() {
        let id = RobotId::new("r1").unwrap();
        let here = crate::geometry::pose_from_xy_yaw(30.0, 4.0, 0.2);
        let frame = crate::geometry::pose_from_xy_yaw(-2.0, 1.0, 0.5);
        let tracking = LastState {
            t_map_odom: frame,
            ..last(here, 9, Status::Tracking, 3)
        };
        let saved = saved_robot(&id, tracking, None, None);
        let back = pose_from_saved(saved.t_map_odom.as_ref().unwrap()).unwrap();
        assert!((back.translation.vector - frame.translation.vector).norm() < 1e-12);
        let global = saved_robot(&id, last(here, 9, Status::Converging, 3), None, None);
        let unconfirmed = saved_robot(
            &id,
            LastState {
                t_map_odom: frame,
                ..last(here, 9, Status::Unconfirmed, 3)
            },
            None,
            None,
        );
        let mut s = sample();
        s.robots = vec![saved, global, unconfirmed];
        s.robots[1].id = "g".into();
        s.robots[2].id = "u".into();
        let plan = resume_plan(s.clone(), "map:m:0123").unwrap();
        let t = plan[0].t_map_odom.expect("the frame with the prior");
        assert!((t.rotation.angle() - 0.5).abs() < 1e-9);
        assert_eq!(plan[1].t_map_odom, None);
        // The track goes on after a restart within 30 s of the save; after a longer stop, a save "from the
        // future" (a clock step) or without a prior, the pose is verified as a hint.
        let saved_at = s.saved_unix_ns;
        let at = |dt_s: f64| saved_at + (dt_s * 1e9) as i64;
        assert!(plan[0].resumes_track(at(1.0), 30.0));
        assert!(plan[0].resumes_track(at(30.0), 30.0));
        assert!(!plan[0].resumes_track(at(31.0), 30.0));
        assert!(!plan[0].resumes_track(at(-1.0), 30.0));
        assert!(!plan[0].resumes_track(at(1.0), 0.0));
        assert!(!plan[1].resumes_track(at(1.0), 30.0));
        assert!(plan[2].resumes_track(at(1.0), 30.0));
        assert!(!plan[2].resumes_track(at(31.0), 30.0));
        // An older file without the field resumes as before (anchor at the first odometry message), verified.
        s.robots[0].t_map_odom = None;
        let plan = resume_plan(s, "map:m:0123").unwrap();
        assert_eq!(plan[0].t_map_odom, None);
        assert!(!plan[0].resumes_track(at(1.0), 30.0));
    }

    #[test]
    fn a_robot_without_an_update_since_resuming_keeps_its_saved_entry() {
        let id = RobotId::new("r1").unwrap();
        let pose = crate::geometry::pose_from_xy_yaw(5.0, 6.0, 0.5);
        let old = robot("r1", "tracking", [1.0, 2.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        assert_eq!(
            saved_robot(&id, last(pose, 9, Status::Converging, 0), Some(&old), None),
            old
        );
        // The session token is the robot's current one (a new client may have taken it over since).
        let token = NonZeroU64::new(77);
        let kept = saved_robot(&id, last(pose, 9, Status::Converging, 0), Some(&old), token);
        assert_eq!((kept.session_token, kept.pose), (Some(77), old.pose));
        let fresh = saved_robot(&id, last(pose, 9, Status::Tracking, 4), Some(&old), token);
        assert_eq!(
            (
                fresh.status.as_str(),
                fresh.stamp_ns,
                fresh.updates,
                fresh.session_token
            ),
            ("tracking", 9, 4, Some(77))
        );
        let back = pose_from_saved(&fresh.pose).unwrap();
        assert!((back.translation.vector - pose.translation.vector).norm() < 1e-12);
        assert!(back.rotation.angle_to(&pose.rotation) < 1e-12);
        // Never resumed: its own state even before the first update.
        let none = saved_robot(&id, last(pose, 0, Status::Initializing, 0), None, None);
        assert_eq!(none.status, "initializing");
        let s = SavedState::now("m", "w", vec![none]);
        assert_eq!((s.version, s.robots.len()), (STATE_VERSION, 1));
        assert!(s.saved_unix_ns > 0);
    }

    #[test]
    fn an_unusable_state_dir_is_refused_at_start() {
        let dir = tempfile::tempdir().unwrap();
        let sub = dir.path().join("a/b");
        assert!(prepare_state_dir(&sub).unwrap(), "created");
        assert!(!prepare_state_dir(&sub).unwrap(), "already there");
        let file = dir.path().join("f");
        std::fs::write(&file, b"x").unwrap();
        let e = prepare_state_dir(&file).unwrap_err().to_string();
        assert!(
            e.contains("not a directory") && e.contains("--state-dir"),
            "{e}"
        );
        let e = prepare_state_dir(&file.join("under"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("cannot be used"), "{e}");
    }

    #[test]
    fn the_state_dir_is_checked_without_creating_it() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("x/y");
        check_state_dir(&missing).unwrap();
        assert!(!dir.path().join("x").exists(), "the check created a folder");
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            0,
            "a probe was left"
        );
        let file = dir.path().join("f");
        std::fs::write(&file, b"x").unwrap();
        for bad in [file.clone(), file.join("under/deeper")] {
            let e = check_state_dir(&bad).unwrap_err().to_string();
            assert!(
                e.contains("cannot be used") && e.contains("not a directory"),
                "{e}"
            );
        }
        prepare_state_dir(&missing).unwrap();
        check_state_dir(&missing).unwrap();
    }
}
