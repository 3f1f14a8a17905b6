//! Compatibility with a reader no one here wrote: a small NCLT-layout session written by
//! `dataset::nclt::write_session` is read by the PyPI package `nclt-dataloader` (tests/python/test_nclt_dataloader.py,
//! in the venv made by tests/python/nclt_env.sh); points must agree within 5 mm, intensity and laser ids exactly, and
//! the interpolated ground-truth poses within 1e-6.

use mcl_dlf::cloud::PointCloud;
use mcl_dlf::cloud::nclt::rep103_to_nclt_points;
use mcl_dlf::dataset::nclt::{NcltOptions, open_session_with, write_session};
use mcl_dlf::geometry::{Pose, pose_from_xyz_rpy};
use nalgebra::Point3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use std::process::Command;

const DATE: &str = "2012-05-26";

fn random_scan(rng: &mut ChaCha8Rng, n: usize) -> PointCloud {
    PointCloud {
        points: (0..n)
            .map(|_| {
                Point3::new(
                    rng.random_range(-95.0..95.0f32),
                    rng.random_range(-95.0..95.0f32),
                    rng.random_range(-20.0..20.0f32),
                )
            })
            .collect(),
        intensity: Some((0..n).map(|_| rng.random_range(0..=255u8) as f32).collect()),
        ring: Some((0..n).map(|_| rng.random_range(0..32u16)).collect()),
    }
}

#[test]
fn nclt_dataloader_reads_our_session() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let mut rng = ChaCha8Rng::seed_from_u64(26);
    // REP-103 inputs; the writer converts them to the files' NED-style frames.
    let scans: Vec<(i64, PointCloud)> = (0..3)
        .map(|k| {
            (
                1_338_000_000_050_000 + k * 100_000,
                random_scan(&mut rng, 3000),
            )
        })
        .collect();
    let gt: Vec<(i64, Pose)> = (0..6)
        .map(|k| {
            let t = k as f64;
            (
                1_338_000_000_000_000 + k * 60_000,
                pose_from_xyz_rpy(10.0 + t, -3.0 * t, 0.5, 0.0, 0.0, 0.4 * t - 1.0),
            )
        })
        .collect();
    write_session(root, DATE, &scans, &gt, &NcltOptions::default()).unwrap();
    // nclt-dataloader looks for the ground truth next to the date folder.
    std::fs::copy(
        root.join(format!("ground_truth/groundtruth_{DATE}.csv")),
        root.join(format!("groundtruth_{DATE}.csv")),
    )
    .unwrap();
    // Expected values in the files' frame, from the inputs (not from our reader).
    let raw = open_session_with(
        root,
        DATE,
        &NcltOptions {
            convert_to_rep103: false,
            require_ground_truth: true,
        },
    )
    .unwrap();
    assert_eq!(raw.len(), 3);
    let expected_scans: Vec<_> = scans
        .iter()
        .zip(&raw.ground_truth)
        .map(|((utime, c), pose)| {
            let f = rep103_to_nclt_points(c);
            let pts: Vec<[f64; 5]> = (0..f.len())
                .map(|i| {
                    let p = f.points[i];
                    let (it, l) = (
                        c.intensity.as_ref().unwrap()[i],
                        c.ring.as_ref().unwrap()[i],
                    );
                    [p.x as f64, p.y as f64, p.z as f64, it as f64, l as f64]
                })
                .collect();
            let m = pose.to_homogeneous();
            let rows: Vec<Vec<f64>> = (0..4)
                .map(|r| (0..4).map(|c| m[(r, c)]).collect())
                .collect();
            serde_json::json!({"utime": utime, "points": pts, "pose_ned": rows})
        })
        .collect();
    let expected = root.join("expected.json");
    std::fs::write(
        &expected,
        serde_json::json!({"scans": expected_scans}).to_string(),
    )
    .unwrap();

    let manifest = Path::new(env!("CARGO_MANIFEST_DIR"));
    let env = Command::new(manifest.join("tests/python/nclt_env.sh"))
        .output()
        .unwrap();
    assert!(
        env.status.success(),
        "could not create the nclt-dataloader venv: {}",
        String::from_utf8_lossy(&env.stderr)
    );
    let python = String::from_utf8(env.stdout).unwrap().trim().to_string();
    let out = Command::new(python)
        .arg(manifest.join("tests/python/test_nclt_dataloader.py"))
        .arg(root.join(DATE))
        .arg(&expected)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "nclt-dataloader check failed: {stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(stdout.trim().lines().last().unwrap()).unwrap();
    assert_eq!(v["scans"], 3);
    // 2.5 mm quantisation plus nclt-dataloader's float32 decoding.
    assert!(
        v["max_point_error_m"].as_f64().unwrap() <= 0.0025 + 3e-5,
        "{v}"
    );
    eprintln!("nclt-dataloader agreement: {v}");
}
