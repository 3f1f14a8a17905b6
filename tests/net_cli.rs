//! `mcl-dlf weights init` and `mcl-dlf describe --json` end to end on a real KITTI scan.

use std::process::Command;

const SCAN: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/data/samples/kitti/sequences/00/velodyne/000094.bin"
);

#[test]
fn weights_init_then_describe_json() {
    let dir = tempfile::tempdir().unwrap();
    let w = dir.path().join("tiny.safetensors");
    let bin = env!("CARGO_BIN_EXE_mcl-dlf");
    let init = Command::new(bin)
        .args([
            "weights", "init", "--config", "tiny", "--seed", "4", "--out",
        ])
        .arg(&w)
        .output()
        .unwrap();
    assert!(
        init.status.success(),
        "{}",
        String::from_utf8_lossy(&init.stderr)
    );
    let out = Command::new(bin)
        .args(["describe", "--json", "--weights"])
        .arg(&w)
        .arg(SCAN)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["descriptor_dim"], 128);
    assert_eq!(v["descriptor"].as_array().unwrap().len(), 128);
    let voxels = v["voxels"].as_object().unwrap();
    assert_eq!(voxels.keys().count(), 5);
    assert!(voxels["1"].as_u64().unwrap() > voxels["16"].as_u64().unwrap());
    assert!(v["timing_ms"]["total"].as_f64().unwrap() > 0.0);

    // A missing weights file is a clear error, not a panic.
    let bad = Command::new(bin)
        .args(["describe", "--weights", "/nonexistent.safetensors", SCAN])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("/nonexistent.safetensors"));
}
