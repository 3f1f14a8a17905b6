//! Online equals offline: the same drive localized by the daemon (real `mcl-dlf serve` child process, scans and
//! odometry streamed by `mcl-dlf-replay` over iceoryx2, latest-wins hand-off, Scan Context coarse + ICP fine) and
//! by `mcl-dlf eval` in continuous operation (`--reinit-every 0`, the same map file, the same fine method). The
//! daemon may drop scans and its updates fall on slightly different scans, so the comparison is on the scans
//! both localized: their fixes must agree within 0.2 m median, and the two median errors against ground truth
//! within 0.2 m.

use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

mod common;

const MAP_SESSION: &str = "2025-01-15";
const LIVE_SESSION: &str = "2025-02-04";
const SCANS: &str = "120";

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_mcl-dlf")
}

fn run_ok(args: &[&std::ffi::OsStr]) -> String {
    let out = Command::new(bin())
        .args(args)
        .output()
        .expect("mcl-dlf runs");
    assert!(
        out.status.success(),
        "mcl-dlf {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn median(mut v: Vec<f64>) -> f64 {
    assert!(!v.is_empty(), "median of nothing");
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Rows of a CSV file as maps from column name to text.
fn read_csv(path: &Path) -> Vec<HashMap<String, String>> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .expect("header")
        .split(',')
        .map(str::to_owned)
        .collect();
    lines
        .filter(|l| !l.is_empty())
        .map(|l| {
            header
                .iter()
                .cloned()
                .zip(l.split(',').map(str::to_owned))
                .collect()
        })
        .collect()
}

fn num(row: &HashMap<String, String>, key: &str) -> Option<f64> {
    row.get(key)?.parse().ok()
}

#[test]
fn the_daemon_and_offline_eval_agree_on_the_same_drive() {
    let work = tempfile::tempdir().unwrap();
    let world: PathBuf = work.path().join("world");
    run_ok(&[
        "simulate".as_ref(),
        "--world".as_ref(),
        "tiny".as_ref(),
        "--seed".as_ref(),
        "1".as_ref(),
        "--drives".as_ref(),
        "2".as_ref(),
        "--scan-spacing".as_ref(),
        "1".as_ref(),
        "--out".as_ref(),
        world.as_os_str(),
    ]);
    let map = work.path().join("map.safetensors");
    run_ok(&[
        "map".as_ref(),
        "build".as_ref(),
        "--dataset".as_ref(),
        world.as_os_str(),
        "--sessions".as_ref(),
        MAP_SESSION.as_ref(),
        "--descriptor".as_ref(),
        "scancontext".as_ref(),
        "--out".as_ref(),
        map.as_os_str(),
    ]);
    let config = work.path().join("daemon.toml");
    std::fs::write(
        &config,
        "workers = 2\n[ipc]\nhousekeeping_s = 0.5\n[localizer.fine]\nmethod = \"icp\"\n",
    )
    .unwrap();

    // Offline: the paper's replay without the periodic re-initialisation, as the daemon runs.
    let offline = work.path().join("offline");
    run_ok(&[
        "eval".as_ref(),
        "--map".as_ref(),
        map.as_os_str(),
        "--dataset".as_ref(),
        world.as_os_str(),
        "--sessions".as_ref(),
        LIVE_SESSION.as_ref(),
        "--fine".as_ref(),
        "icp".as_ref(),
        "--reinit-every".as_ref(),
        "0".as_ref(),
        "--max-scans".as_ref(),
        SCANS.as_ref(),
        "--out".as_ref(),
        offline.as_os_str(),
        "--json".as_ref(),
    ]);

    // Online: the daemon and one replay client.
    let mut daemon = common::ChildGuard::new(
        Command::new(bin())
            .arg("serve")
            .arg("--config")
            .arg(&config)
            .arg("--map")
            .arg(&map)
            .arg("--state-dir")
            .arg(work.path().join("state"))
            .env("RUST_LOG", "info")
            .stderr(Stdio::piped())
            .spawn()
            .expect("daemon starts"),
    );
    let log = Arc::new(Mutex::new(Vec::<String>::new()));
    let stderr = daemon.child().stderr.take().unwrap();
    let sink = log.clone();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            sink.lock().unwrap().push(line);
        }
    });
    let t0 = Instant::now();
    while !log.lock().unwrap().iter().any(|l| l.contains("serving")) {
        if let Ok(Some(s)) = daemon.child().try_wait() {
            panic!("daemon exited ({s}): {:?}", log.lock().unwrap());
        }
        assert!(t0.elapsed() < Duration::from_secs(120), "daemon not ready");
        std::thread::sleep(Duration::from_millis(100));
    }
    let online = work.path().join("online");
    let out = Command::new(env!("CARGO_BIN_EXE_mcl-dlf-replay"))
        .arg("--dataset")
        .arg(&world)
        .args([
            "--session",
            LIVE_SESSION,
            "--robot",
            "parity",
            "--rate",
            "3",
        ])
        .args(["--max-scans", SCANS, "--json", "--out"])
        .arg(&online)
        .output()
        .expect("replay runs");
    let log_text = log.lock().unwrap().join("\n");
    assert!(
        out.status.success(),
        "replay failed: {}\n--- daemon ---\n{log_text}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(!log_text.contains("panicked"), "{log_text}");

    // Offline fixes by scan: the fine pose where the registration was accepted, else the coarse one.
    let offline_rows = read_csv(&offline.join("results.csv"));
    let mut offline_by_scan: HashMap<u64, (f64, f64, f64)> = HashMap::new();
    let mut offline_errors = Vec::new();
    for r in &offline_rows {
        let scan = num(r, "scan_index").expect("scan_index") as u64;
        let (x, y, err) = match (num(r, "fine_x"), num(r, "fine_y"), num(r, "fine_error_m")) {
            (Some(x), Some(y), Some(e)) => (x, y, e),
            _ => (
                num(r, "coarse_x").unwrap(),
                num(r, "coarse_y").unwrap(),
                num(r, "coarse_error_m").unwrap(),
            ),
        };
        offline_by_scan.insert(scan, (x, y, err));
        offline_errors.push(err);
    }
    let online_rows = read_csv(&online.join("results.csv"));
    assert!(
        online_rows.len() >= 30,
        "only {} online fixes\n{log_text}",
        online_rows.len()
    );
    assert!(
        online_rows.iter().any(|r| r["source"] == "fine"),
        "no fine fix online"
    );
    // The fine stage's figures reach the client over IPC: non-zero for every accepted registration.
    for r in online_rows.iter().filter(|r| r["source"] == "fine") {
        assert_eq!(r["fine_result"], "accepted", "{r:?}");
        assert_eq!(r["fine_method"], "icp", "{r:?}");
        assert!(num(r, "fitness").unwrap() > 0.0, "{r:?}");
        assert!(num(r, "inlier_rmse_m").unwrap() > 0.0, "{r:?}");
        assert!(num(r, "inliers").unwrap() > 0.0, "{r:?}");
    }
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).expect("replay --json");
    let accepted = &summary["fine_accepted"];
    assert!(accepted["fixes"].as_u64().unwrap() > 0, "{summary}");
    assert!(
        accepted["fitness"]["min"].as_f64().unwrap() > 0.0,
        "{summary}"
    );
    assert!(
        accepted["inliers"]["min"].as_f64().unwrap() > 0.0,
        "{summary}"
    );
    let online_errors: Vec<f64> = online_rows
        .iter()
        .map(|r| num(r, "error_m").unwrap())
        .collect();
    let mut gaps = Vec::new();
    for r in &online_rows {
        let scan = num(r, "scan_index").unwrap() as u64;
        if let Some(&(x, y, _)) = offline_by_scan.get(&scan) {
            gaps.push(
                ((num(r, "x").unwrap() - x).powi(2) + (num(r, "y").unwrap() - y).powi(2)).sqrt(),
            );
        }
    }
    assert!(
        gaps.len() >= online_rows.len() / 3,
        "only {} of {} online fixes fall on scans the offline run updated on",
        gaps.len(),
        online_rows.len()
    );
    let (m_on, m_off, m_gap) = (
        median(online_errors),
        median(offline_errors),
        median(gaps.clone()),
    );
    eprintln!(
        "online median error {m_on:.3} m ({} fixes), offline {m_off:.3} m ({} updates), \
         same-scan gap median {m_gap:.3} m over {} scans",
        online_rows.len(),
        offline_rows.len(),
        gaps.len()
    );
    assert!(
        (m_on - m_off).abs() <= 0.2,
        "median errors differ: online {m_on} m, offline {m_off} m"
    );
    assert!(
        m_gap <= 0.2,
        "online and offline fixes {m_gap} m apart (median)"
    );
    // Both really localize (not two identical failures).
    assert!(m_off < 0.5, "offline median error {m_off} m");
}
