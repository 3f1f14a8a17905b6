//! Scan Context on real KITTI scans (sequence 00, HDL-64E): consecutive scans 94/95 (≈1 m apart) must be closer
//! than 94/198 (another place), and a scan rotated about z by whole sectors must match itself at the right yaw;
//! with heights from the ground (the default) and from the sensor's origin + 2 m (the reference implementation's).

use mcl_dlf::cloud::PointCloud;
use mcl_dlf::net::descriptor::{DescriptorKind, PlaceDescriptor};
use mcl_dlf::net::scancontext::{RingKeyIndex, ScanContext, ScanContextConfig};
use nalgebra::{Point3, Rotation3, Vector3};

/// Reads a KITTI velodyne `.bin` (little-endian float32 x, y, z, reflectance per point).
fn read_kitti_bin(frame: &str) -> PointCloud {
    let path = format!(
        "{}/data/samples/kitti/sequences/00/velodyne/{frame}.bin",
        env!("CARGO_MANIFEST_DIR")
    );
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    assert_eq!(bytes.len() % 16, 0, "{path}: not float32 x4 records");
    let f = |chunk: &[u8]| f32::from_le_bytes([chunk[0], chunk[1], chunk[2], chunk[3]]);
    let points = bytes
        .chunks_exact(16)
        .map(|r| Point3::new(f(&r[0..4]), f(&r[4..8]), f(&r[8..12])))
        .collect();
    PointCloud::from_points(points)
}

fn rotated(cloud: &PointCloud, yaw_deg: f32) -> PointCloud {
    let r = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians());
    PointCloud::from_points(cloud.points.iter().map(|p| r * p).collect())
}

/// Both height references.
fn configs() -> [ScanContext; 2] {
    [ScanContextConfig::default(), ScanContextConfig::reference()]
        .map(|c| ScanContext::new(c).unwrap())
}

#[test]
fn consecutive_kitti_scans_are_closer_than_different_places() {
    for sc in configs() {
        consecutive_scans_are_closer(&sc);
    }
}

fn consecutive_scans_are_closer(sc: &ScanContext) {
    assert_eq!(sc.kind(), DescriptorKind::Scancontext);
    assert_eq!(sc.dim(), 1200);
    let [d94, d95, d198, d199] =
        ["000094", "000095", "000198", "000199"].map(|f| sc.describe(&read_kitti_bin(f)).unwrap());
    let same = sc.distance(&d94, &d95);
    let other = sc.distance(&d94, &d198);
    eprintln!(
        "scan context distance 94-95 {same:.4}, 94-198 {other:.4}, 198-199 {:.4}",
        sc.distance(&d198, &d199)
    );
    assert!(
        same < other,
        "94-95 {same} should be closer than 94-198 {other}"
    );
    assert!(sc.distance(&d198, &d199) < sc.distance(&d198, &d95));
    // Consecutive frames of a car driving on: nearly no yaw change.
    let m = sc.align(&d94, &d95).unwrap();
    assert!(m.yaw_deg.abs() <= 6.0, "{m:?}");
    // Deterministic and symmetric in distance.
    assert_eq!(sc.describe(&read_kitti_bin("000094")).unwrap(), d94);
    assert!((sc.distance(&d95, &d94) - same).abs() < 1e-6);
}

#[test]
fn rotating_a_real_scan_by_whole_sectors_is_recovered() {
    for sc in configs() {
        rotation_is_recovered(&sc);
    }
}

fn rotation_is_recovered(sc: &ScanContext) {
    let cloud = read_kitti_bin("000094");
    let base = sc.describe(&cloud).unwrap();
    let other_place = sc.describe(&read_kitti_bin("000198")).unwrap();
    // Rotating by whole sectors moves the few points that sit within rounding of a sector edge across it, so
    // the distance is small, not exactly zero.
    for k in [1i32, 5, 17, 30, -12] {
        let yaw = k as f32 * 6.0;
        let d = sc.describe(&rotated(&cloud, yaw)).unwrap();
        let m = sc.align(&base, &d).unwrap();
        let want = if yaw > 180.0 { yaw - 360.0 } else { yaw };
        eprintln!("rotated by {yaw}°: {m:?}");
        assert!((m.yaw_deg - want).abs() < 1e-3, "k={k}: {m:?}");
        assert!((0.0..0.05).contains(&m.distance), "k={k}: {m:?}");
        assert!(m.distance < sc.distance(&base, &other_place) / 4.0);
        // The ring key is rotation invariant up to the few points that change sector.
        let (ka, kb) = (sc.ring_key(&base).unwrap(), sc.ring_key(&d).unwrap());
        let diff: f32 = ka.iter().zip(&kb).map(|(a, b)| (a - b).abs()).sum();
        let norm: f32 = ka.iter().map(|a| a.abs()).sum();
        assert!(
            diff < 0.05 * norm,
            "k={k}: ring keys differ by {diff} of {norm}"
        );
    }
}

#[test]
fn ring_key_prefilter_retrieves_the_right_place() {
    for sc in configs() {
        prefilter_retrieves(&sc);
    }
}

fn prefilter_retrieves(sc: &ScanContext) {
    let map: Vec<Vec<f32>> = ["000094", "000198"]
        .map(|f| sc.describe(&read_kitti_bin(f)).unwrap())
        .into();
    let mut index = RingKeyIndex::new(20);
    for d in &map {
        index.push(&sc.ring_key(d).unwrap()).unwrap();
    }
    for (query, want) in [("000095", 0usize), ("000199", 1)] {
        let q = sc.describe(&rotated(&read_kitti_bin(query), 42.0)).unwrap();
        let (i, m) = sc.search(&q, &map, &index, 2).unwrap().unwrap();
        assert_eq!(i, want, "{query}: {m:?}");
        // The query was turned by +42°, so it is the map scan rotated by ≈ +42°: its yaw relative to the map
        // node is ≈ −42° (one sector of resolution plus the small true yaw change between frames).
        assert!((m.yaw_deg + 42.0).abs() <= 9.0, "{query}: {m:?}");
    }
}
