//! Online equals offline: the same drive localized by the daemon (real `mcl-dlf serve` child process, scans and
//! odometry streamed by `mcl-dlf-replay --rate max` over iceoryx2 in lock-step, the per-scan odometry that `eval`
//! uses) and by `mcl-dlf eval` in continuous operation (`--reinit-every 0`, the same map file), for the fine
//! methods `icp` and `dlf+icp` (tiny Kaiming weights for the local features). Both run the same localizer (fine
//! stage, support, tracking confirmation and relocalization included), so the per-update poses must agree to
//! 1 cm (median) on the scans both updated on, and the statuses must agree. The fine figures received over IPC
//! (fitness, inliers) are non-zero for every accepted registration.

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

/// Starts the daemon with `config` and waits until it serves.
fn serve(
    work: &Path,
    config: &Path,
    map: &Path,
    weights: Option<&Path>,
) -> (common::ChildGuard, Arc<Mutex<Vec<String>>>) {
    let mut cmd = Command::new(bin());
    cmd.arg("serve")
        .arg("--config")
        .arg(config)
        .arg("--map")
        .arg(map)
        .arg("--state-dir")
        .arg(work.join("state"))
        .env("RUST_LOG", "info")
        .stderr(Stdio::piped());
    if let Some(w) = weights {
        cmd.arg("--weights").arg(w);
    }
    let mut daemon = common::ChildGuard::new(cmd.spawn().expect("daemon starts"));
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
    (daemon, log)
}

/// One method online and offline; returns the median same-scan gap, metres.
fn compare(work: &Path, world: &Path, map: &Path, method: &str, weights: Option<&Path>) -> f64 {
    let dir = work.join(method.replace('+', "_"));
    std::fs::create_dir_all(&dir).unwrap();
    let config = dir.join("daemon.toml");
    std::fs::write(
        &config,
        format!(
            "workers = 2\n[ipc]\nhousekeeping_s = 0.5\n[localizer.fine]\nmethod = \"{method}\"\n"
        ),
    )
    .unwrap();
    // Offline: the paper's replay without the periodic re-initialisation, as the daemon runs.
    let offline = dir.join("offline");
    let mut args: Vec<&std::ffi::OsStr> = vec![
        "eval".as_ref(),
        "--map".as_ref(),
        map.as_os_str(),
        "--dataset".as_ref(),
        world.as_os_str(),
        "--sessions".as_ref(),
        LIVE_SESSION.as_ref(),
        "--fine".as_ref(),
        method.as_ref(),
        "--reinit-every".as_ref(),
        "0".as_ref(),
        "--max-scans".as_ref(),
        SCANS.as_ref(),
        "--out".as_ref(),
        offline.as_os_str(),
        "--json".as_ref(),
    ];
    if let Some(w) = weights {
        args.extend(["--weights".as_ref(), w.as_os_str()]);
    }
    let eval_json: serde_json::Value = serde_json::from_str(&run_ok(&args)).unwrap();
    let on_map = &eval_json["fine_methods"][method]["overall"]["on_map"];
    assert!(
        on_map["position_m"]["median"].is_number(),
        "{method}: {eval_json}"
    );

    // Online: the daemon and one replay client in lock-step.
    let (mut daemon, log) = serve(&dir, &config, map, weights);
    let online = dir.join("online");
    let out = Command::new(env!("CARGO_BIN_EXE_mcl-dlf-replay"))
        .arg("--dataset")
        .arg(world)
        .args([
            "--session",
            LIVE_SESSION,
            "--robot",
            "parity",
            "--rate",
            "max",
        ])
        .args([
            "--odometry-per-scan",
            "--max-scans",
            SCANS,
            "--json",
            "--out",
        ])
        .arg(&online)
        .output()
        .expect("replay runs");
    let log_text = log.lock().unwrap().join("\n");
    assert!(
        out.status.success(),
        "{method}: replay failed: {}\n--- daemon ---\n{log_text}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(!log_text.contains("panicked"), "{log_text}");
    daemon.child().kill().unwrap();
    let _ = daemon.child().wait();
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).expect("replay --json");
    assert_eq!(summary["lockstep_timeouts"], 0, "{method}: {summary}");
    assert_eq!(
        summary["scans_dropped"], 0,
        "{method}: lock-step drops nothing: {summary}"
    );

    // Offline output poses by scan: the fine pose where accepted, else the coarse one; and the status.
    let mut offline_by_scan: HashMap<u64, (f64, f64, String)> = HashMap::new();
    for r in &read_csv(&offline.join("results.csv")) {
        let scan = num(r, "scan_index").expect("scan_index") as u64;
        let (x, y) = match (num(r, "fine_x"), num(r, "fine_y")) {
            (Some(x), Some(y)) => (x, y),
            _ => (num(r, "coarse_x").unwrap(), num(r, "coarse_y").unwrap()),
        };
        offline_by_scan.insert(scan, (x, y, r["status"].clone()));
    }
    let online_rows = read_csv(&online.join("results.csv"));
    assert!(
        online_rows.len() >= 30,
        "{method}: only {} online fixes\n{log_text}",
        online_rows.len()
    );
    // The fine stage's figures reach the client over IPC: non-zero for every accepted registration.
    for r in online_rows.iter().filter(|r| r["source"] == "fine") {
        assert_eq!(r["fine_result"], "accepted", "{r:?}");
        assert_eq!(r["fine_method"], method, "{r:?}");
        assert!(num(r, "fitness").unwrap() > 0.0, "{r:?}");
        assert!(num(r, "inlier_rmse_m").unwrap() > 0.0, "{r:?}");
        assert!(num(r, "inliers").unwrap() > 0.0, "{r:?}");
    }
    let accepted = &summary["fine_accepted"];
    if accepted["fixes"].as_u64().unwrap() > 0 {
        assert!(
            accepted["fitness"]["min"].as_f64().unwrap() > 0.0,
            "{summary}"
        );
        assert!(
            accepted["inliers"]["min"].as_f64().unwrap() > 0.0,
            "{summary}"
        );
    }
    let mut gaps = Vec::new();
    let mut same_status = 0;
    for r in &online_rows {
        let scan = num(r, "scan_index").unwrap() as u64;
        if let Some((x, y, status)) = offline_by_scan.get(&scan) {
            gaps.push(
                ((num(r, "x").unwrap() - x).powi(2) + (num(r, "y").unwrap() - y).powi(2)).sqrt(),
            );
            same_status += usize::from(&r["status"] == status);
        }
    }
    assert!(
        gaps.len() * 10 >= online_rows.len() * 9,
        "{method}: only {} of {} online fixes fall on scans the offline run updated on",
        gaps.len(),
        online_rows.len()
    );
    assert!(
        same_status * 10 >= gaps.len() * 9,
        "{method}: statuses agree on {same_status} of {} updates",
        gaps.len()
    );
    let tracking = online_rows
        .iter()
        .filter(|r| r["status"] == "tracking")
        .count();
    assert!(tracking > 0, "{method}: never tracking online");
    let m_gap = median(gaps.clone());
    eprintln!(
        "{method}: {} online fixes, {} offline updates, same-scan gap median {m_gap:.4} m over {} scans, \
         statuses agree on {same_status}",
        online_rows.len(),
        offline_by_scan.len(),
        gaps.len()
    );
    m_gap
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
    let weights = work.path().join("tiny.safetensors");
    run_ok(&[
        "weights".as_ref(),
        "init".as_ref(),
        "--config".as_ref(),
        "tiny".as_ref(),
        "--out".as_ref(),
        weights.as_os_str(),
    ]);
    let icp = compare(work.path(), &world, &map, "icp", None);
    let dlf_icp = compare(work.path(), &world, &map, "dlf+icp", Some(&weights));
    assert!(
        icp <= 0.01,
        "icp: online and offline poses {icp} m apart (median)"
    );
    assert!(
        dlf_icp <= 0.01,
        "dlf+icp: online and offline poses {dlf_icp} m apart (median)"
    );
}
