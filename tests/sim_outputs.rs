//! Simulator output tests on the tiny world: byte-identical determinism, the NCLT layout and conventions (checked
//! with a small CSV parser of our own), atomic output folders and argument errors.

use mcl_dlf::cloud::nclt::read_velodyne_sync;
use mcl_dlf::geometry::{pose_from_xyz_rpy, xyz_rpy_from_pose};
use mcl_dlf::sim::{
    self, ScanTrigger, SimError, SimOptions, World, WorldPreset, nclt_from_rep103_pose,
    plan_drives, sample_drive,
};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn quick() -> SimOptions {
    SimOptions {
        scan_spacing: 2.0,
        max_drives: Some(2),
        ..SimOptions::default()
    }
}

/// Every file under `root` (relative path → bytes), in sorted order.
fn tree(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(
                    p.strip_prefix(root).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    out
}

fn parse_rows(path: &Path, cols: usize) -> Vec<(i64, Vec<f64>)> {
    let text = std::fs::read_to_string(path).unwrap();
    text.lines()
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), cols, "{}: {l}", path.display());
            (
                f[0].parse().unwrap(),
                f[1..].iter().map(|v| v.parse().unwrap()).collect(),
            )
        })
        .collect()
}

#[test]
fn same_seed_same_bytes_and_nclt_layout() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b, c) = (
        tmp.path().join("a"),
        tmp.path().join("b"),
        tmp.path().join("c"),
    );
    let sa = sim::generate(WorldPreset::Tiny, 7, &quick(), &a).unwrap();
    sim::generate(WorldPreset::Tiny, 7, &quick(), &b).unwrap();
    let (ta, tb) = (tree(&a), tree(&b));
    assert!(ta.len() > 100, "only {} files", ta.len());
    assert_eq!(ta.keys().collect::<Vec<_>>(), tb.keys().collect::<Vec<_>>());
    for (k, v) in &ta {
        assert!(tb[k] == *v, "{} differs between runs", k.display());
    }
    // a different seed gives a different world
    let sparse = SimOptions {
        scan_spacing: 20.0,
        max_drives: Some(1),
        ..SimOptions::default()
    };
    sim::generate(WorldPreset::Tiny, 8, &sparse, &c).unwrap();
    assert_ne!(
        ta.get(Path::new("world.json")),
        tree(&c).get(Path::new("world.json"))
    );
    // no temporary folders left next to the outputs
    let names: Vec<String> = std::fs::read_dir(tmp.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), 3, "{names:?}");

    // --- layout and conventions, checked against the simulator's own poses
    let world = World::generate(WorldPreset::Tiny, 7);
    let plan = plan_drives(&world);
    assert!(a.join("world.png").is_file());
    let json: serde_json::Value = serde_json::from_slice(&ta[Path::new("world.json")]).unwrap();
    assert_eq!(json["seed"], 7);
    assert_eq!(json["drives"].as_array().unwrap().len(), 2);
    for (k, drive) in plan.iter().take(2).enumerate() {
        let samples = sample_drive(&world, drive, k, ScanTrigger::Spacing(2.0));
        let gt = parse_rows(
            &a.join(format!("ground_truth/groundtruth_{}.csv", drive.date)),
            7,
        );
        let od = parse_rows(
            &a.join(drive.date.as_str()).join("odometry_mu_100hz.csv"),
            7,
        );
        let seg = parse_rows(&a.join(drive.date.as_str()).join("segments.csv"), 2);
        assert_eq!(gt.len(), samples.gt.len());
        assert_eq!(od.len(), gt.len());
        assert!(
            gt.windows(2).all(|w| w[1].0 - w[0].0 == 10_000),
            "GT not at 100 Hz"
        );
        assert!(
            od[0].1.iter().all(|v| v.abs() < 1e-9),
            "odometry does not start at identity"
        );
        // the session date is the utime's day
        let day = gt[0].0 / 1_000_000 / 86_400;
        let (y, m, d) = (&drive.date[0..4], &drive.date[5..7], &drive.date[8..10]);
        let expect =
            sim::world::days_from_civil(y.parse().unwrap(), m.parse().unwrap(), d.parse().unwrap());
        assert_eq!(day, expect as i64);
        // scans: one file per segments row, named by a GT utime; poses within 1 mm / 0.01°
        let vdir = a.join(drive.date.as_str()).join("velodyne_sync");
        let mut files: Vec<i64> = std::fs::read_dir(&vdir)
            .unwrap()
            .map(|e| {
                e.unwrap()
                    .path()
                    .file_stem()
                    .unwrap()
                    .to_string_lossy()
                    .parse()
                    .unwrap()
            })
            .collect();
        files.sort();
        assert_eq!(files, seg.iter().map(|r| r.0).collect::<Vec<_>>());
        assert_eq!(files.len(), samples.scan_ticks.len());
        for (&u, &tick) in files.iter().zip(&samples.scan_ticks) {
            let row = gt
                .binary_search_by_key(&u, |r| r.0)
                .expect("scan utime not a GT row");
            let v = &gt[row].1;
            let truth = nclt_from_rep103_pose(&samples.gt[tick]);
            let read = pose_from_xyz_rpy(v[0], v[1], v[2], v[3], v[4], v[5]);
            assert!((read.translation.vector - truth.translation.vector).norm() < 1e-3);
            assert!(read.rotation.angle_to(&truth.rotation).to_degrees() < 0.01);
        }
        // NCLT axes: z down, so the path surface near the robot is at +0.3 m (the axle height) in the body frame
        let scan =
            read_velodyne_sync(&vdir.join(format!("{}.bin", files[files.len() / 2]))).unwrap();
        let mut near: Vec<f32> = scan
            .points
            .iter()
            // on the (snow-free) path just ahead and behind
            .filter(|p| p.y.abs() < 0.8 && (2.0..6.0).contains(&p.x.abs()) && p.z > 0.0)
            .map(|p| p.z)
            .collect();
        near.sort_by(f32::total_cmp);
        let median = near[near.len() / 2];
        assert!(
            (median - 0.3).abs() < 0.15,
            "ground at z = {median} in the body frame"
        );
        assert!(scan.ring.as_ref().unwrap().iter().all(|&r| r < 32));
    }
    // heading convention: NCLT heading = −(REP-103 yaw) for a level pose
    let [.., h] = xyz_rpy_from_pose(&nclt_from_rep103_pose(&pose_from_xyz_rpy(
        0.0, 0.0, 0.0, 0.0, 0.0, 0.4,
    )));
    assert!((h + 0.4).abs() < 1e-12);
    let _ = sa;
}

#[test]
fn existing_output_is_refused_or_replaced_atomically() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    std::fs::create_dir(&out).unwrap();
    std::fs::write(out.join("keep.txt"), b"precious").unwrap();
    let opts = SimOptions {
        max_drives: Some(1),
        scan_spacing: 8.0,
        ..SimOptions::default()
    };
    let err = sim::generate(WorldPreset::Tiny, 1, &opts, &out).unwrap_err();
    assert!(matches!(err, SimError::OutputExists(_)), "{err}");
    assert_eq!(std::fs::read(out.join("keep.txt")).unwrap(), b"precious");
    let replace = SimOptions {
        replace: true,
        ..opts.clone()
    };
    sim::generate(WorldPreset::Tiny, 1, &replace, &out).unwrap();
    assert!(!out.join("keep.txt").exists());
    assert!(out.join("world.json").is_file());
    assert_eq!(
        std::fs::read_dir(tmp.path()).unwrap().count(),
        1,
        "temporary folders left behind"
    );
    // an empty folder is filled
    let empty = tmp.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    sim::generate(WorldPreset::Tiny, 1, &opts, &empty).unwrap();
    assert!(empty.join("world.json").is_file());
}

#[test]
fn bad_arguments_get_clear_errors() {
    let e = sim::parse_preset("huge").unwrap_err();
    assert!(
        e.to_string().contains("unknown world preset \"huge\""),
        "{e}"
    );
    for spacing in [0.0, -1.0, f64::NAN] {
        let opts = SimOptions {
            scan_spacing: spacing,
            ..SimOptions::default()
        };
        let e = opts.validate().unwrap_err();
        assert!(e.to_string().contains("--scan-spacing"), "{e}");
    }
    let e = SimOptions {
        scan_rate: Some(0.0),
        ..SimOptions::default()
    }
    .validate()
    .unwrap_err();
    assert!(e.to_string().contains("--scan-rate"), "{e}");
    // an output folder whose parent is a regular file cannot be written
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("file");
    std::fs::write(&file, b"x").unwrap();
    let e = sim::generate(
        WorldPreset::Tiny,
        1,
        &SimOptions::default(),
        &file.join("out"),
    )
    .unwrap_err();
    assert!(matches!(e, SimError::Io { .. }), "{e}");
    assert!(e.to_string().contains("file"), "{e}");
}

#[test]
fn cli_reports_bad_arguments() {
    let exe = env!("CARGO_BIN_EXE_mcl-dlf");
    let tmp = tempfile::tempdir().unwrap();
    let run = |args: &[&str]| {
        let o = std::process::Command::new(exe).args(args).output().unwrap();
        (
            o.status.success(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    };
    let out = tmp.path().join("o");
    let out = out.to_str().unwrap();
    let (ok, err) = run(&["simulate", "--world", "moon", "--out", out]);
    assert!(!ok && err.contains("unknown world preset"), "{err}");
    let (ok, err) = run(&[
        "simulate",
        "--world",
        "tiny",
        "--scan-spacing",
        "0",
        "--out",
        out,
    ]);
    assert!(!ok && err.contains("scan-spacing"), "{err}");
    let (ok, err) = run(&[
        "simulate", "--world", "tiny", "--sensor", "vlp-32c", "--out", out,
    ]);
    assert!(!ok && err.contains("unknown sensor"), "{err}");
    let png = tmp.path().join("scan.png");
    let (ok, err) = run(&[
        "simulate",
        "--world",
        "tiny",
        "--preview",
        "--month",
        "1",
        "--out",
        png.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert_eq!(&std::fs::read(&png).unwrap()[..4], b"\x89PNG");
}
