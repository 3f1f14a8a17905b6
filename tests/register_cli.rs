//! `mcl-dlf register` end to end: JSON keys and values on the real small_gicp pair, text output, and bad input
//! (missing file, malformed --init, too few points) failing with a message instead of a panic.

use nalgebra::Matrix4;
use std::path::Path;
use std::process::Command;

const REAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/data/samples");

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mcl-dlf"))
}

fn truth() -> Matrix4<f64> {
    let text = std::fs::read_to_string(Path::new(REAL).join("small_gicp/T_target_source.txt"))
        .expect("truth");
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|s| s.parse().expect("number"))
        .collect();
    Matrix4::from_row_slice(&v)
}

#[test]
fn json_output_on_small_gicp_matches_the_truth() {
    let dir = Path::new(REAL).join("small_gicp");
    for method in ["fpfh+icp", "icp"] {
        let out = bin()
            .args([
                "register",
                "--json",
                "--method",
                method,
                "--init",
                "0.3,0.1,0,-3",
            ])
            .arg(dir.join("source.ply"))
            .arg(dir.join("target.ply"))
            .output()
            .expect("runs");
        assert!(
            out.status.success(),
            "{method}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
        let t: Vec<f64> = v["transform"]
            .as_array()
            .expect("transform")
            .iter()
            .filter_map(|x| x.as_f64())
            .collect();
        assert_eq!(t.len(), 16);
        let m = Matrix4::from_row_slice(&t);
        let d = m.try_inverse().expect("invertible") * truth();
        let trans = d.fixed_view::<3, 1>(0, 3).norm();
        assert!(trans < 0.05, "{method}: {trans} m");
        for key in ["fitness", "rmse", "time_ms"] {
            assert!(v[key].as_f64().is_some(), "{key}");
        }
        assert!(v["inliers"].as_u64().expect("inliers") > 1000);
        assert!(v["fitness"].as_f64().unwrap_or(0.0) > 0.5);
    }
}

#[test]
fn text_output_names_the_fields() {
    let k = Path::new(REAL).join("kitti/sequences/00/velodyne");
    let out = bin()
        .args(["register", "--method", "icp", "--voxel", "0.5"])
        .arg(k.join("000094.bin"))
        .arg(k.join("000095.bin"))
        .output()
        .expect("runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = String::from_utf8_lossy(&out.stdout);
    for word in ["T_target_source", "fitness", "rmse", "inliers", "time"] {
        assert!(s.contains(word), "{word} missing in {s}");
    }
}

#[test]
fn bad_input_fails_with_a_message() {
    let dir = tempfile::tempdir().expect("tmp");
    let tiny = dir.path().join("tiny.xyz32");
    let bytes: Vec<u8> = [0.0f32, 0.0, 0.0, 1.0, 0.0, 0.0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    std::fs::write(&tiny, bytes).expect("write");
    let cases: Vec<(Vec<String>, &str)> = vec![
        (
            vec![
                "register".into(),
                "/nonexistent/a.bin".into(),
                "/nonexistent/b.bin".into(),
            ],
            "a.bin",
        ),
        (
            vec![
                "register".into(),
                tiny.display().to_string(),
                tiny.display().to_string(),
                "--method".into(),
                "icp".into(),
            ],
            "at least 3",
        ),
        (
            vec![
                "register".into(),
                tiny.display().to_string(),
                tiny.display().to_string(),
                "--init".into(),
                "1,2".into(),
            ],
            "x,y,z,yaw_deg",
        ),
        (
            vec![
                "register".into(),
                tiny.display().to_string(),
                tiny.display().to_string(),
                "--method".into(),
                "dlf".into(),
            ],
            "network",
        ),
    ];
    for (args, needle) in cases {
        let out = bin().args(&args).output().expect("runs");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} succeeded");
        assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
    }
}

#[test]
fn dlf_and_dlf_icp_run_with_weights() {
    // Kaiming-initialised weights: the pipeline must run end to end; untrained features need not align the pair,
    // so the answer is either a transform (JSON keys) or a specific registration failure.
    let tmp = tempfile::tempdir().expect("tmp");
    let w = tmp.path().join("w.safetensors");
    let out = bin()
        .args(["weights", "init", "--config", "tiny", "--out"])
        .arg(&w)
        .output()
        .expect("runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let dir = Path::new(REAL).join("small_gicp");
    for method in ["dlf", "dlf+icp"] {
        let out = bin()
            .args(["register", "--json", "--method", method, "--weights"])
            .arg(&w)
            .arg(dir.join("source.ply"))
            .arg(dir.join("target.ply"))
            .output()
            .expect("runs");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!err.contains("panicked"), "{method}: {err}");
        if out.status.success() {
            let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
            assert_eq!(v["method"], method);
            assert_eq!(v["transform"].as_array().map(|a| a.len()), Some(16));
            assert!(
                v["timings"]["features_ms"].as_f64().unwrap_or(0.0) > 0.0,
                "{v}"
            );
        } else {
            assert!(
                err.contains("registration failed") || err.contains("inliers"),
                "{method}: {err}"
            );
        }
    }
    // --weights with a method that does not use it, and a bad layer name, are refused by name.
    let out = bin()
        .args(["register", "--method", "fpfh", "--weights"])
        .arg(&w)
        .arg(dir.join("source.ply"))
        .arg(dir.join("target.ply"))
        .output()
        .expect("runs");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--weights"));
    let out = bin()
        .args([
            "register",
            "--method",
            "dlf",
            "--layer",
            "relu99",
            "--weights",
        ])
        .arg(&w)
        .arg(dir.join("source.ply"))
        .arg(dir.join("target.ply"))
        .output()
        .expect("runs");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("relu99"));
}
