//! Recorded sessions: a [`Session`] is the ordered scans of one drive (timestamp + file), with ground-truth and
//! odometry poses interpolated at the scan times, read from the NCLT ([`nclt`]), KITTI odometry ([`kitti`]) or
//! UMH/ARVC ([`umh`]) folder layouts; [`open`] recognises which one a folder is.
//!
//! Scans are read lazily through [`Session::read_scan`], which applies the session's frame convention (NCLT files
//! are converted to REP-103 by default). This layer reads files and aligns time; it does no filtering, mapping or
//! localization.

pub mod csv;
pub mod kitti;
pub mod nclt;
pub mod umh;

use crate::cloud::{CloudError, CloudFormat, PointCloud, ReadReport, read_cloud};
use crate::geometry::{GeometryError, Pose, StampNs, Trajectory};
use std::path::{Path, PathBuf};
use thiserror::Error;

/// Errors while opening or reading a session. Every variant names the file or folder.
#[derive(Debug, Error)]
pub enum DatasetError {
    /// The operating system refused a read or write.
    #[error("{path}: {}", crate::errors::io_reason(.source))]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A required file or folder is missing; `tried` lists the places looked at.
    #[error("{what} not found; tried: {}", tried.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "))]
    NotFound { what: String, tried: Vec<PathBuf> },
    /// The folder matches no known layout.
    #[error("{path}: not a recognised session folder ({reason})")]
    UnknownLayout { path: PathBuf, reason: String },
    /// A text file (CSV, calib, poses) has a bad line.
    #[error("{path}:{line}: {reason}")]
    Malformed {
        path: PathBuf,
        line: usize,
        reason: String,
    },
    /// A pose in a file is not a valid rigid transform.
    #[error("{path}:{line}: {source}")]
    BadPose {
        path: PathBuf,
        line: usize,
        #[source]
        source: GeometryError,
    },
    /// The session has no scan inside the ground-truth span.
    #[error("{path}: no scans ({reason})")]
    NoScans { path: PathBuf, reason: String },
    /// A scan index past the end.
    #[error("scan index {index} out of range (session has {len} scans)")]
    IndexOutOfRange { index: usize, len: usize },
    /// Reading a scan file failed.
    #[error(transparent)]
    Cloud(#[from] CloudError),
}

impl DatasetError {
    /// Shorthand for an I/O error on `path`.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    /// Shorthand for a malformed line.
    pub fn malformed(path: &Path, line: usize, reason: impl Into<String>) -> Self {
        Self::Malformed {
            path: path.to_path_buf(),
            line,
            reason: reason.into(),
        }
    }
}

/// Which layout a session came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DatasetKind {
    /// NCLT (velodyne_sync + groundtruth CSV).
    Nclt,
    /// KITTI odometry (sequences/NN/velodyne + poses/NN.txt).
    Kitti,
    /// UMH/ARVC (robot0/lidar/data/*.pcd + ground_truth/data.csv).
    Umh,
}

impl DatasetKind {
    /// Lower-case name, as printed by `inspect`.
    pub fn name(self) -> &'static str {
        match self {
            DatasetKind::Nclt => "nclt",
            DatasetKind::Kitti => "kitti",
            DatasetKind::Umh => "umh",
        }
    }
}

/// One scan of a session.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ScanRecord {
    /// Acquisition time, nanoseconds (NCLT µs × 1000; KITTI from times.txt; UMH file stem).
    pub stamp_ns: StampNs,
    /// The scan file.
    pub path: PathBuf,
}

/// Per-point frame change applied by [`Session::read_scan`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ScanFrame {
    /// Points as stored in the file.
    #[default]
    AsStored,
    /// NCLT NED-style → REP-103: (x, y, z) → (x, −y, −z).
    NcltToRep103,
}

/// An ordered recording: scans with ground truth (and odometry, indoor flags) aligned one-to-one.
#[derive(Debug, Clone)]
pub struct Session {
    /// Session name (NCLT date, KITTI sequence, UMH trajectory folder).
    pub name: String,
    /// The layout it was read from.
    pub kind: DatasetKind,
    /// The folder it was opened from.
    pub root: PathBuf,
    /// Scans in time order.
    pub scans: Vec<ScanRecord>,
    /// Ground-truth pose of each scan (LiDAR/body frame in the world), aligned with `scans`; empty when the layout
    /// had no ground truth and it was not required.
    pub ground_truth: Vec<Pose>,
    /// Odometry pose of each scan, aligned with `scans`, when the layout has odometry.
    pub odometry: Option<Vec<Pose>>,
    /// Indoor flag of each scan, aligned with `scans`, when the layout has a `segments.csv`.
    pub segments: Option<Vec<bool>>,
    /// Scans dropped because their time lies outside the ground-truth span.
    pub skipped_outside_ground_truth: usize,
    /// Ground-truth rows dropped (NaN values, duplicated stamps).
    pub dropped_gt_rows: usize,
    /// Number of ground-truth rows kept (before interpolation at scan times).
    pub gt_rows: usize,
    /// Format of the scan files.
    pub scan_format: CloudFormat,
    /// Frame change applied to every scan read.
    pub scan_frame: ScanFrame,
}

impl Session {
    /// Number of scans.
    pub fn len(&self) -> usize {
        self.scans.len()
    }

    /// True when there are no scans.
    pub fn is_empty(&self) -> bool {
        self.scans.is_empty()
    }

    /// First and last scan stamp.
    pub fn time_span(&self) -> Option<(StampNs, StampNs)> {
        Some((self.scans.first()?.stamp_ns, self.scans.last()?.stamp_ns))
    }

    /// The ground truth at the scan stamps as a [`Trajectory`] (for interpolation between scans), if any.
    pub fn ground_truth_trajectory(&self) -> Option<Trajectory> {
        if self.ground_truth.len() != self.scans.len() || self.scans.is_empty() {
            return None;
        }
        Trajectory::new(
            self.scans.iter().map(|s| s.stamp_ns).collect(),
            self.ground_truth.clone(),
        )
        .ok()
    }

    /// Ground-truth pose of scan `i`, if the session has ground truth.
    pub fn ground_truth_at(&self, i: usize) -> Option<&Pose> {
        self.ground_truth.get(i)
    }

    /// Reads scan `i` with the session's frame change applied, dropping (and counting) non-finite points.
    pub fn read_scan_report(&self, i: usize) -> Result<ReadReport, DatasetError> {
        let rec = self.scans.get(i).ok_or(DatasetError::IndexOutOfRange {
            index: i,
            len: self.len(),
        })?;
        let mut report = read_cloud(&rec.path, Some(self.scan_format))?;
        if self.scan_frame == ScanFrame::NcltToRep103 {
            report.cloud = crate::cloud::nclt::nclt_to_rep103_points(&report.cloud);
        }
        Ok(report)
    }

    /// Reads scan `i` (see [`Session::read_scan_report`]).
    pub fn read_scan(&self, i: usize) -> Result<PointCloud, DatasetError> {
        Ok(self.read_scan_report(i)?.cloud)
    }
}

/// Scans, trajectories and counts that [`align`] turns into a [`Session`].
pub(crate) struct Parts {
    pub name: String,
    pub kind: DatasetKind,
    pub root: PathBuf,
    pub scans: Vec<ScanRecord>,
    pub ground_truth: Option<Trajectory>,
    pub odometry: Option<Trajectory>,
    pub segments: Option<Vec<(StampNs, bool)>>,
    pub dropped_gt_rows: usize,
    pub scan_format: CloudFormat,
    pub scan_frame: ScanFrame,
}

/// Pose of `traj` at `t`, clamped to the ends outside its span.
fn at_clamped(traj: &Trajectory, t: StampNs) -> Option<Pose> {
    let (a, b) = traj.span()?;
    traj.interpolate(t.clamp(a, b))
}

/// Keeps the scans inside the ground-truth span (when there is ground truth) and interpolates every trajectory at
/// the scan stamps. Odometry outside its own span is clamped to its end poses.
pub(crate) fn align(p: Parts) -> Result<Session, DatasetError> {
    let mut scans = p.scans;
    scans.sort_by_key(|s| s.stamp_ns);
    let total = scans.len();
    let mut ground_truth = Vec::new();
    if let Some(gt) = &p.ground_truth {
        let mut kept = Vec::with_capacity(total);
        for s in scans {
            if let Some(pose) = gt.interpolate(s.stamp_ns) {
                ground_truth.push(pose);
                kept.push(s);
            }
        }
        scans = kept;
    }
    if scans.is_empty() {
        return Err(DatasetError::NoScans {
            path: p.root.clone(),
            reason: if total == 0 {
                "no scan files found".into()
            } else {
                format!("all {total} scans lie outside the ground-truth time span")
            },
        });
    }
    let odometry = p.odometry.as_ref().map(|o| {
        scans
            .iter()
            .filter_map(|s| at_clamped(o, s.stamp_ns))
            .collect::<Vec<_>>()
    });
    let segments = p.segments.as_ref().filter(|s| !s.is_empty()).map(|seg| {
        scans
            .iter()
            .map(|s| {
                let i = seg.partition_point(|(t, _)| *t <= s.stamp_ns);
                seg[i.saturating_sub(1)].1
            })
            .collect()
    });
    Ok(Session {
        name: p.name,
        kind: p.kind,
        root: p.root,
        skipped_outside_ground_truth: total - scans.len(),
        scans,
        ground_truth,
        odometry: odometry.filter(|o| !o.is_empty()),
        segments,
        dropped_gt_rows: p.dropped_gt_rows,
        gt_rows: p.ground_truth.as_ref().map_or(0, Trajectory::len),
        scan_format: p.scan_format,
        scan_frame: p.scan_frame,
    })
}

/// Options common to every reader.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OpenOptions {
    /// Convert NCLT points and poses to REP-103 (x forward, y left, z up). Default true.
    pub convert_to_rep103: bool,
    /// Fail when the layout has no ground-truth file. Default true; `inspect` turns it off.
    pub require_ground_truth: bool,
}

impl Default for OpenOptions {
    fn default() -> Self {
        Self {
            convert_to_rep103: true,
            require_ground_truth: true,
        }
    }
}

/// Recognises the layout of `path` and opens it with default options.
pub fn open(path: &Path) -> Result<Session, DatasetError> {
    open_with(path, &OpenOptions::default())
}

/// Recognises the layout of `path` (UMH trajectory folder, KITTI root or `sequences/NN`, NCLT root or date
/// folder) and opens it.
pub fn open_with(path: &Path, opts: &OpenOptions) -> Result<Session, DatasetError> {
    let meta = std::fs::metadata(path).map_err(|e| DatasetError::io(path, e))?;
    if !meta.is_dir() {
        return Err(DatasetError::UnknownLayout {
            path: path.to_path_buf(),
            reason: "a file, not a folder".into(),
        });
    }
    if umh::is_trajectory(path) {
        return umh::open_trajectory(path, opts);
    }
    if let Some((root, seq)) = kitti::locate(path)? {
        return kitti::open_sequence(&root, &seq, opts);
    }
    if let Some((root, date)) = nclt::locate(path)? {
        return nclt::open_session_with(&root, &date, &nclt::NcltOptions::from(*opts));
    }
    Err(DatasetError::UnknownLayout {
        path: path.to_path_buf(),
        reason: "expected robot0/lidar/data (UMH), sequences/NN/velodyne (KITTI) or <date>/velodyne_sync (NCLT)"
            .into(),
    })
}

/// Sorted entries of a folder whose name passes `keep`.
pub(crate) fn list_dir(
    dir: &Path,
    keep: impl Fn(&str) -> bool,
) -> Result<Vec<PathBuf>, DatasetError> {
    let rd = std::fs::read_dir(dir).map_err(|e| DatasetError::io(dir, e))?;
    let mut out = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| DatasetError::io(dir, e))?;
        let name = entry.file_name();
        if name.to_str().is_some_and(&keep) {
            out.push(entry.path());
        }
    }
    out.sort();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose_from_xy_yaw;

    fn parts(scans: &[i64], gt: Option<(&[i64], &[f64])>) -> Parts {
        Parts {
            name: "t".into(),
            kind: DatasetKind::Umh,
            root: PathBuf::from("/t"),
            scans: scans
                .iter()
                .map(|&s| ScanRecord {
                    stamp_ns: s,
                    path: PathBuf::from(format!("/t/{s}.pcd")),
                })
                .collect(),
            ground_truth: gt.map(|(t, x)| {
                Trajectory::new(
                    t.to_vec(),
                    x.iter().map(|&x| pose_from_xy_yaw(x, 0.0, 0.0)).collect(),
                )
                .unwrap()
            }),
            odometry: None,
            segments: Some(vec![(0, false), (25, true)]),
            dropped_gt_rows: 0,
            scan_format: CloudFormat::Pcd,
            scan_frame: ScanFrame::AsStored,
        }
    }

    #[test]
    fn align_skips_outside_and_interpolates() {
        let s = align(parts(&[30, 5, 10, 20, 50], Some((&[10, 40], &[0.0, 3.0])))).unwrap();
        assert_eq!(
            s.scans.iter().map(|r| r.stamp_ns).collect::<Vec<_>>(),
            vec![10, 20, 30]
        );
        assert_eq!(s.skipped_outside_ground_truth, 2);
        assert!((s.ground_truth[1].translation.x - 1.0).abs() < 1e-12);
        let traj = s.ground_truth_trajectory().unwrap();
        assert!((traj.interpolate(25).unwrap().translation.x - 1.5).abs() < 1e-12);
        assert_eq!(s.segments, Some(vec![false, false, true]));
        let e = align(parts(&[1, 2], Some((&[10, 40], &[0.0, 3.0])))).unwrap_err();
        assert!(e.to_string().contains("outside the ground-truth"));
        let s = align(parts(&[1, 2], None)).unwrap();
        assert!(s.ground_truth.is_empty() && s.len() == 2);
        assert!(matches!(
            s.read_scan(7),
            Err(DatasetError::IndexOutOfRange { index: 7, len: 2 })
        ));
    }
}
