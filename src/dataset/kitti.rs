//! The KITTI odometry layout (docs/formats.md §2): `sequences/NN/velodyne/XXXXXX.bin`, `sequences/NN/calib.txt`
//! (`Tr:` velodyne → camera 0), optional `sequences/NN/times.txt` (seconds) and `poses/NN.txt` (camera-0 poses,
//! one 3×4 row-major line per frame). A subset of frames is fine: frame index XXXXXX selects pose line XXXXXX.
//! Ground truth is returned in the LiDAR frame, `Tr⁻¹ · P_i · Tr`.
//!
//! Without `times.txt` the stamp of frame i is i × 100 ms (the 10 Hz scan rate). KITTI points are already
//! REP-103-like (x forward, y left, z up), so no frame change is applied. No scan contents are read at open time.

use super::{DatasetError, DatasetKind, OpenOptions, Parts, ScanFrame, ScanRecord, Session};
use crate::cloud::CloudFormat;
use crate::geometry::{Pose, Trajectory, kitti_lidar_pose, pose_from_3x4};
use std::path::{Path, PathBuf};

/// Nominal scan period used when `times.txt` is absent, nanoseconds.
pub const KITTI_DEFAULT_PERIOD_NS: i64 = 100_000_000;

fn numbers(s: &str, path: &Path, line: usize) -> Result<Vec<f64>, DatasetError> {
    s.split_whitespace()
        .map(|t| {
            t.parse::<f64>()
                .map_err(|_| DatasetError::malformed(path, line, format!("{t:?} is not a number")))
        })
        .collect()
}

fn twelve(v: &[f64], path: &Path, line: usize) -> Result<Pose, DatasetError> {
    let arr: [f64; 12] = v.try_into().map_err(|_| {
        DatasetError::malformed(path, line, format!("{} numbers, expected 12", v.len()))
    })?;
    pose_from_3x4(&arr).map_err(|source| DatasetError::BadPose {
        path: path.to_path_buf(),
        line,
        source,
    })
}

/// Reads `Tr` (velodyne → camera 0) from a `calib.txt`.
pub fn read_calib_tr(path: &Path) -> Result<Pose, DatasetError> {
    let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
    for (i, line) in text.lines().enumerate() {
        if let Some(rest) = line.trim().strip_prefix("Tr:") {
            return twelve(&numbers(rest, path, i + 1)?, path, i + 1);
        }
    }
    Err(DatasetError::malformed(
        path,
        0,
        "no 'Tr:' line (the calib.txt of the image archives lacks it; use data_odometry_calib)",
    ))
}

/// Reads a `poses/NN.txt` file: camera-0 poses, one per line (blank lines are errors: they would shift indices).
pub fn read_poses(path: &Path) -> Result<Vec<Pose>, DatasetError> {
    let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
    text.lines()
        .enumerate()
        .map(|(i, line)| twelve(&numbers(line, path, i + 1)?, path, i + 1))
        .collect()
}

/// Reads `times.txt`: seconds since the sequence start, one per frame, as nanoseconds.
pub fn read_times(path: &Path) -> Result<Vec<i64>, DatasetError> {
    let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            let v: f64 = l.trim().parse().map_err(|_| {
                DatasetError::malformed(path, i + 1, format!("{l:?} is not a time in seconds"))
            })?;
            if !v.is_finite() {
                return Err(DatasetError::malformed(path, i + 1, "time is not finite"));
            }
            Ok((v * 1e9).round() as i64)
        })
        .collect()
}

/// If `path` is `sequences/NN` or a KITTI root with exactly one sequence, returns `(root, "NN")`.
pub fn locate(path: &Path) -> Result<Option<(PathBuf, String)>, DatasetError> {
    if path.join("velodyne").is_dir() {
        let parent = path.parent();
        if parent.and_then(|p| p.file_name()).and_then(|n| n.to_str()) == Some("sequences") {
            let seq = path
                .file_name()
                .and_then(|n| n.to_str())
                .unwrap_or("")
                .to_string();
            let root = parent.and_then(|p| p.parent()).unwrap_or(Path::new("."));
            return Ok(Some((root.to_path_buf(), seq)));
        }
    }
    let seqs_dir = path.join("sequences");
    if !seqs_dir.is_dir() {
        return Ok(None);
    }
    let seqs: Vec<String> = super::list_dir(&seqs_dir, |_| true)?
        .into_iter()
        .filter(|p| p.join("velodyne").is_dir())
        .filter_map(|p| p.file_name()?.to_str().map(String::from))
        .collect();
    match seqs.as_slice() {
        [] => Ok(None),
        [one] => Ok(Some((path.to_path_buf(), one.clone()))),
        many => Err(DatasetError::UnknownLayout {
            path: path.to_path_buf(),
            reason: format!(
                "KITTI root with several sequences ({}); open sequences/NN",
                many.join(", ")
            ),
        }),
    }
}

/// Opens sequence `seq` of the KITTI root `root` (the folder holding `sequences/` and `poses/`).
pub fn open_sequence(root: &Path, seq: &str, opts: &OpenOptions) -> Result<Session, DatasetError> {
    let seq_dir = root.join("sequences").join(seq);
    let vel = seq_dir.join("velodyne");
    if !vel.is_dir() {
        return Err(DatasetError::NotFound {
            what: format!("KITTI sequence {seq} velodyne folder"),
            tried: vec![vel],
        });
    }
    let mut frames = Vec::new();
    for p in super::list_dir(&vel, |n| n.ends_with(".bin"))? {
        let stem = p.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        let idx = stem
            .parse::<usize>()
            .map_err(|_| DatasetError::UnknownLayout {
                path: p.clone(),
                reason: "KITTI scan name is not <frame index>.bin".into(),
            })?;
        frames.push((idx, p));
    }
    let times_path = seq_dir.join("times.txt");
    let times = if times_path.is_file() {
        Some(read_times(&times_path)?)
    } else {
        None
    };
    let stamp = |i: usize| -> Result<i64, DatasetError> {
        match &times {
            Some(t) => t.get(i).copied().ok_or_else(|| {
                DatasetError::malformed(&times_path, t.len(), format!("no time for frame {i}"))
            }),
            None => Ok(i as i64 * KITTI_DEFAULT_PERIOD_NS),
        }
    };
    let poses_path = root.join("poses").join(format!("{seq}.txt"));
    let mut ground_truth = None;
    let mut skipped = 0;
    if poses_path.is_file() {
        let calib = seq_dir.join("calib.txt");
        let tr = read_calib_tr(&calib)?;
        let cam = read_poses(&poses_path)?;
        // Frames without a pose line are skipped (counted); the rest get exact, not interpolated, poses.
        let mut stamps = Vec::new();
        let mut poses = Vec::new();
        let before = frames.len();
        frames.retain(|(i, _)| *i < cam.len());
        skipped = before - frames.len();
        for (i, _) in &frames {
            stamps.push(stamp(*i)?);
            poses.push(kitti_lidar_pose(&cam[*i], &tr));
        }
        ground_truth =
            Some(
                Trajectory::new(stamps, poses).map_err(|source| DatasetError::BadPose {
                    path: times_path.clone(),
                    line: 0,
                    source,
                })?,
            );
    } else if opts.require_ground_truth {
        return Err(DatasetError::NotFound {
            what: format!("KITTI poses for sequence {seq}"),
            tried: vec![poses_path],
        });
    }
    let scans = frames
        .iter()
        .map(|(i, p)| {
            Ok(ScanRecord {
                stamp_ns: stamp(*i)?,
                path: p.clone(),
            })
        })
        .collect::<Result<Vec<_>, DatasetError>>()?;
    let mut s = super::align(Parts {
        name: seq.to_string(),
        kind: DatasetKind::Kitti,
        root: root.to_path_buf(),
        scans,
        ground_truth,
        odometry: None,
        segments: None,
        dropped_gt_rows: 0,
        scan_format: CloudFormat::Kitti,
        scan_frame: ScanFrame::AsStored,
    })?;
    s.skipped_outside_ground_truth += skipped;
    Ok(s)
}

#[cfg(test)]
mod tests {

    #[test]
    fn synthetic_sequence_subset_and_errors() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let seq = root.join("sequences/03");
        std::fs::create_dir_all(seq.join("velodyne")).unwrap();
        std::fs::create_dir_all(root.join("poses")).unwrap();
        std::fs::write(
            seq.join("calib.txt"),
            "P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: 0 -1 0 0 0 0 -1 0 1 0 0 0\n",
        )
        .unwrap();
        // Camera moves 1 m along its z (forward) per frame.
        let lines: Vec<String> = (0..3)
            .map(|i| format!("1 0 0 0 0 1 0 0 0 0 1 {i}"))
            .collect();
        std::fs::write(root.join("poses/03.txt"), lines.join("\n")).unwrap();
        for i in [1usize, 2, 7] {
            std::fs::write(seq.join(format!("velodyne/{i:06}.bin")), [0u8; 16]).unwrap();
        }
        let s = super::super::open(&seq).unwrap();
        assert_eq!((s.len(), s.skipped_outside_ground_truth), (2, 1));
        assert_eq!(s.scans[1].stamp_ns, 200_000_000);
        // In the LiDAR frame that is +x.
        let t = s.ground_truth[1].translation.vector;
        assert!(
            (t - nalgebra::Vector3::new(2.0, 0.0, 0.0)).norm() < 1e-12,
            "{t}"
        );
        assert_eq!(super::super::open(root).unwrap().name, "03");
        std::fs::write(root.join("poses/03.txt"), "1 0 0 0 0 1 0 0 0 0 1\n").unwrap();
        let e = super::super::open(root).unwrap_err();
        assert!(e.to_string().contains("03.txt:1") && e.to_string().contains("expected 12"));
        std::fs::write(seq.join("calib.txt"), "P0: 1 0 0 0 0 1 0 0 0 0 1 0\n").unwrap();
        assert!(super::super::open(root).is_err());
    }
}
