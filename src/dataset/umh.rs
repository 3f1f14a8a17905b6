//! The UMH/ARVC trajectory layout (docs/formats.md §4.1): `<traj>/robot0/lidar/data/<ns>.pcd` scans,
//! `robot0/ground_truth/data.csv` and `robot0/odom/data.csv` with `#timestamp [ns],x,y,z,qx,qy,qz,qw`.
//! Ground truth and odometry are interpolated at the scan stamps (file stems, integer nanoseconds); scans outside
//! the ground-truth span are skipped and counted. Points are kept as stored (the ARVC clouds are already z-up).

use super::csv::{read_stamped_csv, trajectory_from_rows};
use super::{DatasetError, DatasetKind, OpenOptions, Parts, ScanFrame, ScanRecord, Session};
use crate::cloud::CloudFormat;
use crate::geometry::{GeometryError, Trajectory, pose_from_xyz_quat};
use std::path::Path;

/// True when `path` looks like a UMH trajectory folder (it has `robot0/lidar/data`).
pub fn is_trajectory(path: &Path) -> bool {
    path.join("robot0/lidar/data").is_dir()
}

/// Reads a UMH pose CSV (`#timestamp [ns],x,y,z,qx,qy,qz,qw`); returns the trajectory and the rows dropped.
pub fn read_pose_csv(path: &Path) -> Result<(Trajectory, usize), DatasetError> {
    let rows = read_stamped_csv(path, 7)?;
    let (traj, dup) = trajectory_from_rows(&rows, 1, path, |v| {
        let q = [v[3], v[4], v[5], v[6]];
        // A quaternion whose norm overflows (finite parts of ~1e155 or more) would normalise to zero.
        if !q.iter().map(|c| c * c).sum::<f64>().is_finite() {
            return Err(GeometryError::NonFinite(format!(
                "quaternion {q:?} is too large to normalise"
            )));
        }
        pose_from_xyz_quat([v[0], v[1], v[2]], q)
    })?;
    Ok((traj, dup + rows.non_finite_dropped))
}

/// Opens a UMH trajectory folder.
pub fn open_trajectory(path: &Path, opts: &OpenOptions) -> Result<Session, DatasetError> {
    let data = path.join("robot0/lidar/data");
    if !data.is_dir() {
        return Err(DatasetError::NotFound {
            what: "UMH robot0/lidar/data folder".into(),
            tried: vec![data],
        });
    }
    let mut scans = Vec::new();
    for p in super::list_dir(&data, |n| n.to_ascii_lowercase().ends_with(".pcd"))? {
        let stem = p.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        let ns = stem
            .parse::<i64>()
            .map_err(|_| DatasetError::UnknownLayout {
                path: p.clone(),
                reason: "UMH scan name is not <ns>.pcd".into(),
            })?;
        scans.push(ScanRecord {
            stamp_ns: ns,
            path: p,
        });
    }
    let gt_path = path.join("robot0/ground_truth/data.csv");
    let (ground_truth, dropped_gt_rows) = if gt_path.is_file() {
        let (t, d) = read_pose_csv(&gt_path)?;
        (Some(t), d)
    } else if opts.require_ground_truth {
        return Err(DatasetError::NotFound {
            what: "UMH ground truth".into(),
            tried: vec![gt_path],
        });
    } else {
        (None, 0)
    };
    let odom_path = path.join("robot0/odom/data.csv");
    let odometry = if odom_path.is_file() {
        Some(read_pose_csv(&odom_path)?.0)
    } else {
        None
    };
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("")
        .to_string();
    super::align(Parts {
        name,
        kind: DatasetKind::Umh,
        root: path.to_path_buf(),
        scans,
        ground_truth,
        odometry,
        segments: None,
        dropped_gt_rows,
        scan_format: CloudFormat::Pcd,
        scan_frame: ScanFrame::AsStored,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cloud::PointCloud;
    use crate::cloud::pcd::{PcdEncoding, write_pcd};
    use nalgebra::Point3;

    #[test]
    fn synthetic_trajectory() {
        let dir = tempfile::tempdir().unwrap();
        let t = dir.path().join("2024-04-24-12-47-35");
        let data = t.join("robot0/lidar/data");
        std::fs::create_dir_all(&data).unwrap();
        std::fs::create_dir_all(t.join("robot0/ground_truth")).unwrap();
        std::fs::create_dir_all(t.join("robot0/odom")).unwrap();
        let base: i64 = 1_670_422_966_055_838_464;
        let c = PointCloud::from_points(vec![Point3::new(1.0, 2.0, 3.0)]);
        for k in [0i64, 1, 2, 5] {
            write_pcd(
                &data.join(format!("{}.pcd", base + k * 100_000_000)),
                &c,
                PcdEncoding::Binary,
            )
            .unwrap();
        }
        let q = "0,0,0.7071067811865476,0.7071067811865476";
        std::fs::write(
            t.join("robot0/ground_truth/data.csv"),
            format!(
                "#timestamp [ns],x,y,z,qx,qy,qz,qw\n{base},0,0,0,{q}\n{},1,0,0,{q}\n{},nan,0,0,{q}\n",
                base + 200_000_000,
                base + 300_000_000
            ),
        )
        .unwrap();
        std::fs::write(
            t.join("robot0/odom/data.csv"),
            format!("#timestamp [ns],x,y,z,qx,qy,qz,qw\n{base},5,5,0,0,0,0,1\n"),
        )
        .unwrap();
        let s = super::super::open(&t).unwrap();
        assert_eq!(s.kind, DatasetKind::Umh);
        assert_eq!(
            (s.len(), s.skipped_outside_ground_truth, s.dropped_gt_rows),
            (3, 1, 1)
        );
        assert!((s.ground_truth[1].translation.x - 0.5).abs() < 1e-9);
        assert!(
            (crate::geometry::yaw_of(&s.ground_truth[1]) - std::f64::consts::FRAC_PI_2).abs()
                < 1e-9
        );
        assert_eq!(s.odometry.as_ref().unwrap()[2].translation.x, 5.0);
        assert_eq!(s.read_scan(2).unwrap(), c);
        std::fs::write(
            t.join("robot0/ground_truth/data.csv"),
            format!("#timestamp [ns],x,y,z,qx,qy,qz,qw\n{base},0,0,0,0,0,0\n"),
        )
        .unwrap();
        let e = super::super::open(&t).unwrap_err();
        assert!(
            e.to_string().contains("data.csv:2") && e.to_string().contains("columns"),
            "{e}"
        );
    }
}
