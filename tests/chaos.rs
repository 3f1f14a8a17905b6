//! The chaos run as a test: `scripts/chaos.sh` on the tiny world with this build's binaries, 4 daemon SIGKILLs
//! (each followed by a restart) and one client SIGKILLed mid-publish and replaced, while 2 robots are replayed.
//! Every restart must hold every bound: a valid state file, the daemon serving again, each robot tracking again
//! within 20 m of driving, no hung client; and the replaced client's robot must be taken over by the new one.
//!
//! A few minutes of real time, so it is `--ignored`: `cargo test --test chaos -- --ignored`. The full run (20
//! kills, 3 robots, the demo world) is the script itself, and docs/RELIABILITY.md has its table.

use std::process::Command;

#[test]
#[ignore = "minutes of real-time replay; run with --ignored (the full run is scripts/chaos.sh)"]
fn robots_track_again_after_every_sigkill_of_the_daemon() {
    let work = tempfile::tempdir().unwrap();
    let out = Command::new("bash")
        .arg("scripts/chaos.sh")
        .env("BIN", env!("CARGO_BIN_EXE_mcl-dlf"))
        .env("REPLAY", env!("CARGO_BIN_EXE_mcl-dlf-replay"))
        .envs([
            ("WORLD", "tiny"),
            ("SPACING", "1"),
            ("KILLS", "4"),
            ("ROBOTS", "2"),
            ("RATE", "1.5"),
            ("MIN_S", "8"),
            ("MAX_S", "12"),
            // ICP as the fine stage: the network is too slow in a debug build for real time.
            ("WEIGHTS", ""),
        ])
        .env("WORK", work.path())
        .output()
        .expect("bash runs the chaos script");
    let text = format!(
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "{text}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(work.path().join("chaos.json")).unwrap())
            .unwrap();
    assert_eq!(summary["restarts"], 4, "{summary}");
    assert_eq!(summary["restarts_ok"], 4, "{summary}");
    assert_eq!(summary["client_killed"].as_array().map(Vec::len), Some(1));
    assert!(
        summary["sessions_taken_over"].as_u64() >= Some(1),
        "{summary}"
    );
    // Robots were tracking at the kills (so the bound was tested), and each came back within 20 m.
    assert!(summary["tracking_at_kill"].as_u64() >= Some(4), "{summary}");
    assert!(
        summary["max_metres_to_tracking"]
            .as_f64()
            .is_some_and(|m| m <= 20.0),
        "{summary}"
    );
}
