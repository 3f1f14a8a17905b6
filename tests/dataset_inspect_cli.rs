//! `mcl-dlf inspect --json` on a real scan file and a real session folder, and its errors on bad input.

use std::process::Command;

const REAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/data/samples");

fn inspect(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_mcl-dlf"))
        .arg("inspect")
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn json_for_a_scan_and_a_session() {
    let scan = format!("{REAL}/nclt/2012-01-15/velodyne_sync/1326652795280148.bin");
    let (ok, out, err) = inspect(&["--json", &scan]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["format"], "nclt");
    assert_eq!(v["points"], 23_546);
    assert_eq!(v["ring"], serde_json::json!([0, 31]));
    assert!(v["range_max"].as_f64().unwrap() < 120.0);
    let (ok, out, err) = inspect(&["--json", &format!("{REAL}/kitti")]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(
        (
            v["format"].as_str(),
            v["scans"].as_u64(),
            v["poses"].as_u64()
        ),
        (Some("kitti"), Some(4), Some(4))
    );
    assert!((v["duration_s"].as_f64().unwrap() - 10.5).abs() < 1e-9);
    let key = format!("{REAL}/kitti07_keyframes/000002/points.bin");
    let (ok, out, _) = inspect(&["--json", "--format", "xyz32", &key]);
    assert!(ok);
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(
        (v["format"].as_str(), v["points"].as_u64()),
        (Some("xyz32"), Some(24_573))
    );
    let (ok, out, _) = inspect(&[&format!("{REAL}/small_gicp/target.ply")]);
    assert!(ok && out.contains("69088 points"), "{out}");
}

#[test]
fn bad_input_is_a_clean_error() {
    let (ok, _, err) = inspect(&[&format!("{REAL}/README.md")]);
    assert!(!ok && err.contains("unknown point-cloud format"), "{err}");
    let (ok, _, err) = inspect(&["--format", "las", "x.bin"]);
    assert!(!ok && err.contains("unknown format"), "{err}");
    let dir = tempfile::tempdir().unwrap();
    let (ok, _, err) = inspect(&[dir.path().to_str().unwrap()]);
    assert!(
        !ok && err.contains("not a recognised session folder"),
        "{err}"
    );
    assert!(!err.contains("panicked"));
}
