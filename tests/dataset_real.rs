//! Sessions on the real samples: KITTI 00 (poses through calib.txt, LiDAR-frame relative motion) and the NCLT scan
//! (REP-103 conversion puts the ground below the sensor).

use mcl_dlf::cloud::filters::{PlaneRansacParams, crop_range, fit_plane_ransac};
use mcl_dlf::dataset::{self, DatasetKind, OpenOptions};
use mcl_dlf::geometry::yaw_of;
use std::path::Path;

const REAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/data/samples");

#[test]
fn kitti00_poses_via_calib_give_lidar_motion() {
    let s = dataset::open(&Path::new(REAL).join("kitti")).unwrap();
    assert_eq!(s.kind, DatasetKind::Kitti);
    assert_eq!((s.name.as_str(), s.len()), ("00", 4));
    assert_eq!(s.skipped_outside_ground_truth, 0);
    let frames: Vec<_> = s
        .scans
        .iter()
        .map(|r| r.path.file_stem().unwrap().to_owned())
        .collect();
    assert_eq!(frames, ["000094", "000095", "000198", "000199"]);
    // No times.txt: 10 Hz nominal stamps from the frame index.
    assert_eq!(s.scans[0].stamp_ns, 94 * 100_000_000);
    let rel = s.ground_truth[0].inverse() * s.ground_truth[1];
    let t = rel.translation.vector;
    assert!((t.x - 0.47).abs() < 0.05, "forward {t}");
    assert!(t.y.abs() < 0.05 && t.z.abs() < 0.05, "{t}");
    // The official poses give a 1.24° yaw change between these frames (checked independently from poses/00.txt in
    // the camera frame); "sub-degree" in the issue text was a rounding of that.
    let yaw = yaw_of(&rel).to_degrees();
    assert!((yaw.abs() - 1.24).abs() < 0.05, "yaw {yaw}°");
    let rel2 = s.ground_truth[2].inverse() * s.ground_truth[3];
    assert!(rel2.translation.vector.x > 0.0);
    let c = s.read_scan(1).unwrap();
    assert!(c.len() > 100_000);
}

#[test]
fn nclt_sample_converted_to_rep103_has_ground_below() {
    let opts = OpenOptions {
        require_ground_truth: false,
        ..Default::default()
    };
    let root = Path::new(REAL).join("nclt");
    let s = dataset::open_with(&root, &opts).unwrap();
    assert_eq!(
        (s.kind, s.name.as_str(), s.len()),
        (DatasetKind::Nclt, "2012-01-15", 1)
    );
    assert_eq!(s.scans[0].stamp_ns, 1_326_652_795_280_148_000);
    assert!(s.ground_truth.is_empty());
    // The ground is a horizontal plane close to the origin; tall structures (trees, buildings) go up in REP-103.
    let check = |c: &mcl_dlf::cloud::PointCloud, up: f32| {
        let near = crop_range(c, 5.0, 25.0);
        let fit = fit_plane_ransac(&near, &PlaneRansacParams::default()).unwrap();
        assert!(fit.normal.z.abs() > 0.99, "{}", fit.normal);
        assert!(
            (fit.d / fit.normal.z).abs() < 0.3,
            "ground plane height {}",
            -fit.d / fit.normal.z
        );
        let mut z: Vec<f32> = c.points.iter().map(|p| p.z * up).collect();
        z.sort_by(f32::total_cmp);
        let (p1, p99) = (z[z.len() / 100], z[z.len() * 99 / 100]);
        assert!(
            p1 > -3.0 && p99 > 5.0,
            "z percentiles {p1} {p99} (up = {up})"
        );
    };
    check(&s.read_scan(0).unwrap(), 1.0);
    let raw = dataset::open_with(
        &root.join("2012-01-15"),
        &OpenOptions {
            convert_to_rep103: false,
            ..opts
        },
    )
    .unwrap();
    check(&raw.read_scan(0).unwrap(), -1.0);
    // Without the opt-out, a missing ground truth is an error naming the places tried.
    let e = dataset::open(&root).unwrap_err().to_string();
    assert!(e.contains("groundtruth_2012-01-15.csv"), "{e}");
}
