//! `mcl-dlf demo --quick` end to end, as a new user runs it: the tiny world, a map, the daemon as a child process,
//! two replay clients over iceoryx2 (one kidnapped mid-drive), the offline comparison and the report.
//! Wall time: about 150 s on 2 cores (test profile), most of it building the map and the online replay.

use std::path::Path;
use std::process::Command;

#[test]
fn quick_demo_localizes_both_robots_and_recovers_the_kidnapped_one() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let output = Command::new(env!("CARGO_BIN_EXE_mcl-dlf"))
        .args(["demo", "--quick", "--out"])
        .arg(&out)
        .output()
        .expect("the demo starts");
    let stdout = String::from_utf8_lossy(&output.stdout);
    let log = |name: &str| std::fs::read_to_string(out.join("logs").join(name)).unwrap_or_default();
    assert!(
        output.status.success(),
        "demo failed\n--- stdout ---\n{stdout}\n--- stderr ---\n{}\n--- daemon ---\n{}",
        String::from_utf8_lossy(&output.stderr),
        log("daemon.log")
    );
    for f in [
        "report.md",
        "summary.json",
        "trajectories.png",
        "error_over_distance.png",
        "offline/tables.md",
        "robots/alpha/results.csv",
        "robots/bravo/results.csv",
    ] {
        assert!(Path::new(&out.join(f)).is_file(), "missing {f}");
    }
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let median = summary["online_overall"]["position_m"]["median"]
        .as_f64()
        .unwrap();
    assert!(
        median <= 0.2,
        "online MCL-DLF+ICP median {median} m > 0.2 m"
    );
    let robots = summary["robots"].as_array().unwrap();
    assert_eq!(robots.len(), 2);
    for r in robots {
        assert!(r["fixes"].as_u64().unwrap() >= 40, "{r}");
        assert!(r["tracking_share"].as_f64().unwrap() >= 0.5, "{r}");
        let tracking = r["position_tracking"]["median"].as_f64().unwrap();
        assert!(tracking <= 0.2, "median while tracking {tracking} m: {r}");
    }
    let bravo = &robots[1];
    // Noticed: the daemon withdrew `tracking` (lost, converging or unconfirmed) before it recovered, and claimed
    // `tracking` at the wrong place for a few fixes at most (it notices at its next updates).
    assert_eq!(bravo["kidnap_detected"], serde_json::json!(true), "{bravo}");
    let wrong = bravo["kidnap_wrong_tracking"].as_u64().unwrap();
    assert!(
        wrong <= 5,
        "{wrong} wrong tracking fixes after the kidnapping: {bravo}"
    );
    let recovery = bravo["kidnap_recovery_m"]
        .as_f64()
        .expect("the kidnapped robot recovers");
    // The bar: tracking again within 20 m of travel after the kidnapping (7 m measured).
    assert!(recovery <= 20.0, "recovery after {recovery} m");
    // The same schema as `mcl-dlf eval --json`, plus the demo's entries.
    assert!(summary.get("fine_methods").is_some(), "{summary}");
    assert!(stdout.contains("demo finished"), "{stdout}");
    // The terminal gets a short summary and the report's path, not the report.
    assert!(stdout.contains("report.md"), "{stdout}");
    assert!(!stdout.contains("| Robot |"), "{stdout}");
    // One document: one H1, the verdict, the files used, every plot embedded with its caption.
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert_eq!(
        md.lines().filter(|l| l.starts_with("# ")).count(),
        1,
        "{md}"
    );
    assert!(md.contains("**Result: every robot localized**"), "{md}");
    assert!(
        md.contains("world-tiny") && md.contains("map-scancontext.safetensors"),
        "{md}"
    );
    for png in [
        "trajectories.png",
        "error_over_distance.png",
        "offline/error_cdf.png",
    ] {
        assert!(
            md.contains(&format!("]({png})")),
            "{png} not embedded: {md}"
        );
    }
    assert!(md.matches("*Figure ").count() >= 4, "{md}");
    assert_eq!(summary["failures"], serde_json::json!([]), "{summary}");
}
