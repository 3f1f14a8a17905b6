//! The NCLT layout (docs/formats.md §1): `velodyne_sync/<utime>.bin` scans, `groundtruth_<date>.csv` (utime, x, y,
//! z, roll, pitch, heading; no header; NaN rows dropped), optional `odometry_mu_100hz.csv` and `segments.csv`
//! (utime, indoor 0/1), found under any of the folder layouts of §1.2; and a writer of the canonical layout.
//!
//! Frames: the files are NED-style (world x north, y east, z down; body x forward, y right, z down). By default
//! points and poses are converted to REP-103 on read — points (x, y, z) → (x, −y, −z), poses T → F·T·F with
//! F = diag(1, −1, −1) — through the one pair of functions in `cloud::nclt`; [`NcltOptions::convert_to_rep103`]
//! turns it off. The writer applies the same map in reverse when its input is REP-103.
//! Malformed GT rows are errors naming file and line (see `dataset::csv`). No scan contents are read at open time.

use super::csv::{read_stamped_csv, trajectory_from_rows};
use super::{DatasetError, DatasetKind, OpenOptions, Parts, ScanFrame, ScanRecord, Session};
use crate::cloud::nclt::{nclt_to_rep103_points, nclt_to_rep103_pose, write_velodyne_sync};
use crate::cloud::{CloudFormat, PointCloud};
use crate::geometry::{Pose, Trajectory, pose_from_xyz_rpy, xyz_rpy_from_pose};
use std::path::{Path, PathBuf};

/// Options of the NCLT reader and writer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NcltOptions {
    /// Convert points and poses between the files' NED-style frames and REP-103. Default true.
    pub convert_to_rep103: bool,
    /// Fail when no ground-truth CSV is found (otherwise every scan is kept, with no poses). Default true.
    pub require_ground_truth: bool,
}

impl Default for NcltOptions {
    fn default() -> Self {
        OpenOptions::default().into()
    }
}

impl From<OpenOptions> for NcltOptions {
    fn from(o: OpenOptions) -> Self {
        Self {
            convert_to_rep103: o.convert_to_rep103,
            require_ground_truth: o.require_ground_truth,
        }
    }
}

fn is_date(s: &str) -> bool {
    let b = s.as_bytes();
    b.len() == 10
        && b[4] == b'-'
        && b[7] == b'-'
        && b.iter()
            .enumerate()
            .all(|(i, c)| i == 4 || i == 7 || c.is_ascii_digit())
}

/// Candidate `velodyne_sync` folders for `date` under `root`, in the order tried.
pub fn scan_dir_candidates(root: &Path, date: &str) -> Vec<PathBuf> {
    let vel = format!("{date}_vel");
    vec![
        root.join(date).join("velodyne_sync"),
        root.join(date).join(&vel).join(date).join("velodyne_sync"),
        root.join(&vel).join(date).join("velodyne_sync"),
        root.join(&vel).join("velodyne_sync"),
        root.join("velodyne_data").join(&vel).join("velodyne_sync"),
        root.join("velodyne_data")
            .join(&vel)
            .join(date)
            .join("velodyne_sync"),
        root.join(date)
            .join("velodyne_data")
            .join(date)
            .join("velodyne_sync"),
    ]
}

/// Candidate ground-truth CSVs for `date` under `root`.
pub fn ground_truth_candidates(root: &Path, date: &str) -> Vec<PathBuf> {
    let f = format!("groundtruth_{date}.csv");
    vec![
        root.join("ground_truth").join(&f),
        root.join(&f),
        root.join(date).join(&f),
        root.join(date).join("ground_truth").join(&f),
    ]
}

/// Candidate `odometry_mu_100hz.csv` files for `date` under `root`.
pub fn odometry_candidates(root: &Path, date: &str) -> Vec<PathBuf> {
    let f = "odometry_mu_100hz.csv";
    vec![
        root.join(date).join(f),
        root.join("sensor_data").join(date).join(f),
        root.join("sensor_data").join(format!("{date}_sen")).join(f),
        root.join(date).join("sensor_data").join(date).join(f),
    ]
}

/// If `path` is an NCLT root holding exactly one date, or a date folder, returns `(root, date)`.
pub fn locate(path: &Path) -> Result<Option<(PathBuf, String)>, DatasetError> {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
    if let Some(root) = path.parent()
        && is_date(name)
        && scan_dir_candidates(root, name).iter().any(|d| d.is_dir())
    {
        return Ok(Some((root.to_path_buf(), name.to_string())));
    }
    let mut dates = dates(path)?;
    match dates.len() {
        0 => Ok(None),
        1 => Ok(Some((path.to_path_buf(), dates.remove(0)))),
        _ => Err(DatasetError::UnknownLayout {
            path: path.to_path_buf(),
            reason: format!(
                "NCLT root with several dates ({}); open one date folder",
                dates.join(", ")
            ),
        }),
    }
}

/// The date folders of an NCLT root that hold scans, sorted (empty for a folder that is no NCLT root).
pub fn dates(root: &Path) -> Result<Vec<String>, DatasetError> {
    let mut dates: Vec<String> = super::list_dir(root, is_date)?
        .iter()
        .filter_map(|p| p.file_name()?.to_str().map(String::from))
        .filter(|d| scan_dir_candidates(root, d).iter().any(|c| c.is_dir()))
        .collect();
    dates.sort();
    dates.dedup();
    Ok(dates)
}

/// Opens the session `date` under `root` with default options (REP-103 conversion on, ground truth required).
pub fn open_session(root: &Path, date: &str) -> Result<Session, DatasetError> {
    open_session_with(root, date, &NcltOptions::default())
}

fn first_existing(c: &[PathBuf]) -> Option<PathBuf> {
    c.iter().find(|p| p.is_file()).cloned()
}

/// Reads an NCLT pose CSV (ground truth or odometry): utime µs, x, y, z, roll, pitch, heading.
pub fn read_pose_csv(
    path: &Path,
    convert_to_rep103: bool,
) -> Result<(Trajectory, usize), DatasetError> {
    let rows = read_stamped_csv(path, 6)?;
    let (traj, dup) = trajectory_from_rows(&rows, 1000, path, |v| {
        let p = pose_from_xyz_rpy(v[0], v[1], v[2], v[3], v[4], v[5]);
        Ok(if convert_to_rep103 {
            nclt_to_rep103_pose(&p)
        } else {
            p
        })
    })?;
    Ok((traj, dup + rows.non_finite_dropped))
}

/// Opens the session `date` under `root`, trying every layout of docs/formats.md §1.2.
pub fn open_session_with(
    root: &Path,
    date: &str,
    opts: &NcltOptions,
) -> Result<Session, DatasetError> {
    let dirs = scan_dir_candidates(root, date);
    let Some(scan_dir) = dirs.iter().find(|d| d.is_dir()).cloned() else {
        return Err(DatasetError::NotFound {
            what: format!("NCLT velodyne_sync folder for {date}"),
            tried: dirs,
        });
    };
    let mut scans = Vec::new();
    for p in super::list_dir(&scan_dir, |n| n.ends_with(".bin"))? {
        let stem = p.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        let Ok(utime) = stem.parse::<i64>() else {
            return Err(DatasetError::UnknownLayout {
                path: p.clone(),
                reason: "velodyne_sync file name is not <utime>.bin".into(),
            });
        };
        scans.push(ScanRecord {
            stamp_ns: utime * 1000,
            path: p,
        });
    }
    let gt_tried = ground_truth_candidates(root, date);
    let (ground_truth, dropped_gt_rows) = match first_existing(&gt_tried) {
        Some(p) => {
            let (t, d) = read_pose_csv(&p, opts.convert_to_rep103)?;
            (Some(t), d)
        }
        None if opts.require_ground_truth => {
            return Err(DatasetError::NotFound {
                what: format!("NCLT ground truth for {date}"),
                tried: gt_tried,
            });
        }
        None => (None, 0),
    };
    let odometry = match first_existing(&odometry_candidates(root, date)) {
        Some(p) => Some(read_pose_csv(&p, opts.convert_to_rep103)?.0),
        None => None,
    };
    let seg_path = root.join(date).join("segments.csv");
    let segments = if seg_path.is_file() {
        let rows = read_stamped_csv(&seg_path, 1)?;
        let mut s: Vec<(i64, bool)> = rows
            .rows
            .iter()
            .map(|(_, t, v)| (t * 1000, v[0] != 0.0))
            .collect();
        s.sort_by_key(|x| x.0);
        Some(s)
    } else {
        None
    };
    super::align(Parts {
        name: date.to_string(),
        kind: DatasetKind::Nclt,
        root: root.to_path_buf(),
        scans,
        ground_truth,
        odometry,
        segments,
        dropped_gt_rows,
        scan_format: CloudFormat::Nclt,
        scan_frame: if opts.convert_to_rep103 {
            ScanFrame::NcltToRep103
        } else {
            ScanFrame::AsStored
        },
    })
}

/// Writes an NCLT session in the canonical layout: `<root>/<date>/velodyne_sync/<utime>.bin` and
/// `<root>/ground_truth/groundtruth_<date>.csv` (full-precision values). With `opts.convert_to_rep103` the inputs
/// are REP-103 and are converted to the files' NED-style frames. Returns the paths of the scan files.
pub fn write_session(
    root: &Path,
    date: &str,
    scans: &[(i64, PointCloud)],
    ground_truth: &[(i64, Pose)],
    opts: &NcltOptions,
) -> Result<Vec<PathBuf>, DatasetError> {
    let dir = root.join(date).join("velodyne_sync");
    std::fs::create_dir_all(&dir).map_err(|e| DatasetError::io(&dir, e))?;
    let mut paths = Vec::with_capacity(scans.len());
    for (utime, cloud) in scans {
        let p = dir.join(format!("{utime}.bin"));
        let c = if opts.convert_to_rep103 {
            nclt_to_rep103_points(cloud)
        } else {
            cloud.clone()
        };
        write_velodyne_sync(&p, &c)?;
        paths.push(p);
    }
    let gt_dir = root.join("ground_truth");
    std::fs::create_dir_all(&gt_dir).map_err(|e| DatasetError::io(&gt_dir, e))?;
    write_pose_csv(
        &gt_dir.join(format!("groundtruth_{date}.csv")),
        ground_truth,
        opts.convert_to_rep103,
    )?;
    Ok(paths)
}

/// Writes an NCLT pose CSV (utime, x, y, z, roll, pitch, heading; no header; full precision) — ground truth or
/// `odometry_mu_100hz.csv`. With `from_rep103` the poses are REP-103 and are converted to the NED-style frames.
pub fn write_pose_csv(
    path: &Path,
    poses: &[(i64, Pose)],
    from_rep103: bool,
) -> Result<(), DatasetError> {
    let mut text = String::new();
    for (utime, pose) in poses {
        let p = if from_rep103 {
            nclt_to_rep103_pose(pose)
        } else {
            *pose
        };
        let [x, y, z, r, pi, h] = xyz_rpy_from_pose(&p);
        text.push_str(&format!("{utime},{x},{y},{z},{r},{pi},{h}\n"));
    }
    std::fs::write(path, text).map_err(|e| DatasetError::io(path, e))
}

/// Writes `<root>/<date>/segments.csv` rows `utime,indoor` (0/1), read back as per-scan indoor flags.
pub fn write_segments_csv(
    root: &Path,
    date: &str,
    rows: &[(i64, bool)],
) -> Result<(), DatasetError> {
    let dir = root.join(date);
    std::fs::create_dir_all(&dir).map_err(|e| DatasetError::io(&dir, e))?;
    let path = dir.join("segments.csv");
    let text: String = rows
        .iter()
        .map(|(t, indoor)| format!("{t},{}\n", u8::from(*indoor)))
        .collect();
    std::fs::write(&path, text).map_err(|e| DatasetError::io(&path, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    fn cloud(k: f32) -> PointCloud {
        PointCloud {
            points: vec![
                Point3::new(1.0 + k, 2.0, -0.5),
                Point3::new(-3.0, 4.0 * k, 1.25),
            ],
            intensity: Some(vec![10.0, 20.0]),
            ring: Some(vec![1, 2]),
        }
    }

    #[test]
    fn write_then_read_in_both_frames() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let gt: Vec<(i64, Pose)> = (0..5)
            .map(|i| {
                (
                    1_000_000 + i * 100_000,
                    pose_from_xyz_rpy(i as f64, 0.5 * i as f64, 0.1, 0.01, -0.02, 0.3 * i as f64),
                )
            })
            .collect();
        let scans = vec![
            (900_000, cloud(0.0)),
            (1_050_000, cloud(1.0)),
            (1_250_000, cloud(2.0)),
        ];
        let opts = NcltOptions::default();
        write_session(root, "2012-01-08", &scans, &gt, &opts).unwrap();
        let s = open_session(root, "2012-01-08").unwrap();
        assert_eq!((s.len(), s.skipped_outside_ground_truth), (2, 1));
        assert_eq!(s.scans[0].stamp_ns, 1_050_000_000);
        let back = s.read_scan(0).unwrap();
        for (a, b) in back.points.iter().zip(&scans[1].1.points) {
            assert!((a - b).abs().max() <= 0.0025 + 1e-5);
        }
        let want = crate::geometry::interpolate_pose(&gt[0].1, &gt[1].1, 0.5);
        assert!(
            (s.ground_truth[0].to_homogeneous() - want.to_homogeneous())
                .abs()
                .max()
                < 1e-9
        );
        // Raw frame: the file's own coordinates and the NED pose.
        let raw = open_session_with(
            root,
            "2012-01-08",
            &NcltOptions {
                convert_to_rep103: false,
                ..opts
            },
        )
        .unwrap();
        let p = raw.read_scan(0).unwrap().points[0];
        assert!((p - Point3::new(2.0, -2.0, 0.5)).abs().max() <= 0.0025 + 1e-5);
        let f = nclt_to_rep103_pose(&raw.ground_truth[0]);
        assert!((f.to_homogeneous() - want.to_homogeneous()).abs().max() < 1e-9);
        // Odometry and segments written by the writers are read back aligned.
        write_pose_csv(&root.join("2012-01-08/odometry_mu_100hz.csv"), &gt, true).unwrap();
        write_segments_csv(root, "2012-01-08", &[(0, true), (1_200_000, false)]).unwrap();
        let s = open_session(root, "2012-01-08").unwrap();
        let odo = s.odometry.as_ref().unwrap();
        assert!(
            (odo[0].to_homogeneous() - want.to_homogeneous())
                .abs()
                .max()
                < 1e-9
        );
        assert_eq!(s.segments, Some(vec![true, false]));
        // The same session found by detection, from the root and from the date folder.
        assert_eq!(super::super::open(root).unwrap().len(), 2);
        assert_eq!(
            super::super::open(&root.join("2012-01-08")).unwrap().len(),
            2
        );
    }

    #[test]
    fn layouts_odometry_segments_and_bad_rows() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let date = "2012-02-04";
        // MCL-DLF layout with the nclt-dataloader GT location.
        let sync = root
            .join(date)
            .join(format!("{date}_vel"))
            .join(date)
            .join("velodyne_sync");
        std::fs::create_dir_all(&sync).unwrap();
        for t in [100, 200, 300] {
            write_velodyne_sync(&sync.join(format!("{t}.bin")), &cloud(0.0)).unwrap();
        }
        std::fs::write(
            root.join(format!("groundtruth_{date}.csv")),
            "50,0,0,0,0,0,0\n60,nan,nan,nan,nan,nan,nan\n350,3,0,0,0,0,0\n",
        )
        .unwrap();
        std::fs::write(
            root.join(date).join("odometry_mu_100hz.csv"),
            "100,1,0,0,0,0,0\n300,3,0,0,0,0,0\n",
        )
        .unwrap();
        std::fs::write(root.join(date).join("segments.csv"), "0,0\n250,1\n").unwrap();
        let s = open_session(root, date).unwrap();
        assert_eq!((s.len(), s.dropped_gt_rows), (3, 1));
        assert_eq!(s.segments, Some(vec![false, false, true]));
        let odo = s.odometry.as_ref().unwrap();
        assert!((odo[1].translation.x - 2.0).abs() < 1e-12);
        assert!((s.ground_truth[2].translation.x - 2.5).abs() < 1e-12);
        std::fs::write(
            root.join(format!("groundtruth_{date}.csv")),
            "50,0,0,0,0,0,0\n60,1,2,x,0,0,0\n",
        )
        .unwrap();
        let e = open_session(root, date).unwrap_err();
        assert!(
            e.to_string().contains(&format!("groundtruth_{date}.csv:2")),
            "{e}"
        );
        std::fs::remove_file(root.join(format!("groundtruth_{date}.csv"))).unwrap();
        assert!(matches!(
            open_session(root, date),
            Err(DatasetError::NotFound { .. })
        ));
        let no_gt = open_session_with(
            root,
            date,
            &NcltOptions {
                require_ground_truth: false,
                ..Default::default()
            },
        )
        .unwrap();
        assert!(no_gt.ground_truth.is_empty() && no_gt.len() == 3);
        assert!(matches!(
            open_session(root, "2012-09-09"),
            Err(DatasetError::NotFound { .. })
        ));
    }
}
