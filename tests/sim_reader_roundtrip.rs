//! The simulator's NCLT-layout output read back through the foundation's session reader: ground truth and
//! odometry at scan times agree with the simulator's own poses within 1 mm / 0.01°, scans come back in REP-103
//! (z up, ground below the sensor), and `mcl-dlf inspect` reports the session.

use mcl_dlf::dataset;
use mcl_dlf::geometry::{planar_error, yaw_of};
use mcl_dlf::sim::{self, ScanTrigger, SimOptions, World, WorldPreset, plan_drives, sample_drive};
use std::process::Command;

#[test]
fn session_reader_recovers_simulator_poses_and_inspect_reports_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("tiny");
    let opts = SimOptions {
        scan_spacing: 4.0,
        max_drives: Some(1),
        ..SimOptions::default()
    };
    let summary = sim::generate(WorldPreset::Tiny, 11, &opts, &out).unwrap();
    let date = &summary.drives[0].date;

    let world = World::generate(WorldPreset::Tiny, 11);
    let drives = plan_drives(&world);
    let samples = sample_drive(&world, &drives[0], 0, ScanTrigger::Spacing(4.0));

    let session = dataset::open(&out.join(date)).unwrap();
    assert_eq!(session.len(), samples.scan_ticks.len());
    let odom = session
        .odometry
        .as_ref()
        .expect("odometry_mu_100hz.csv is read");
    for (k, &tick) in samples.scan_ticks.iter().enumerate() {
        assert_eq!(session.scans[k].stamp_ns, samples.utimes[tick] * 1000);
        for (got, want) in [
            (&session.ground_truth[k], &samples.gt[tick]),
            (&odom[k], &samples.odom[tick]),
        ] {
            let d = (got.translation.vector - want.translation.vector).norm();
            let angle = got.rotation.angle_to(&want.rotation).to_degrees();
            assert!(d < 1e-3 && angle < 0.01, "scan {k}: {d} m, {angle}°");
            assert!(
                planar_error(got, want).yaw_deg < 0.01
                    && (yaw_of(got) - yaw_of(want)).abs() < 1e-3 + 1e-9
            );
        }
    }
    // Scans come back z-up: most returns lie below the sensor (the ground), none far above the buildings.
    let cloud = session.read_scan(0).unwrap();
    let below = cloud.points.iter().filter(|p| p.z < 0.0).count();
    assert!(
        below * 2 > cloud.len(),
        "{below} of {} below the sensor",
        cloud.len()
    );

    let exe = env!("CARGO_BIN_EXE_mcl-dlf");
    let o = Command::new(exe)
        .args(["inspect", "--json"])
        .arg(out.join(date))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["scans"].as_u64().unwrap() as usize, session.len());
    assert_eq!(v["poses"].as_u64().unwrap() as usize, session.len());
}
