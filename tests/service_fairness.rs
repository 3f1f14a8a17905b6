//! Fair service between robots over real IPC: `mcl-dlf serve` with ONE worker thread on the tiny world, a robot
//! streamed alone, then four robots streamed at once by four `mcl-dlf-replay` processes while this test process
//! runs busy-loop hog threads on every core. Robots take turns on the run queue, so each of the four gets at
//! least 80 % of the fixes the robot alone got (a robot that kept the worker to itself would leave the others
//! with almost none, as in the demo where one robot got 0 fixes for 761 scans).

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

mod common;

const MAP_SESSION: &str = "2025-01-15";
const LIVE_SESSION: &str = "2025-02-04";

fn replay(world: &Path, out: &Path, robot: &str) -> common::ChildGuard {
    let child = Command::new(common::replay_binary())
        .arg("--dataset")
        .arg(world)
        .args(["--session", LIVE_SESSION, "--robot", robot, "--rate", "2"])
        .args([
            "--max-scans",
            "50",
            "--wait-daemon-s",
            "60",
            "--json",
            "--out",
        ])
        .arg(out.join(robot))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("replay starts");
    common::ChildGuard::new(child)
}

fn fixes(robot: &str, child: common::ChildGuard, log: &Arc<Mutex<Vec<String>>>) -> u64 {
    let out = child.take().wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "replay of {robot} failed: {}\n--- daemon ---\n{}",
        String::from_utf8_lossy(&out.stderr),
        log.lock().unwrap().join("\n")
    );
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    s["fixes"].as_u64().unwrap()
}

#[test]
fn four_robots_on_one_worker_each_get_their_share_while_a_hog_runs() {
    let world = common::service_world();
    let work = tempfile::tempdir().unwrap();
    let config = work.path().join("daemon.toml");
    std::fs::write(&config, "workers = 1\n[ipc]\nhousekeeping_s = 0.5\n").unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_mcl-dlf"))
        .arg("serve")
        .arg("--config")
        .arg(&config)
        .arg("--map")
        .arg(world.join(MAP_SESSION))
        .arg("--state-dir")
        .arg(work.path().join("state"))
        .env("RUST_LOG", "info")
        .stderr(Stdio::piped())
        .spawn()
        .expect("daemon starts");
    let log = Arc::new(Mutex::new(Vec::<String>::new()));
    let stderr = child.stderr.take().unwrap();
    let sink = log.clone();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            sink.lock().unwrap().push(line);
        }
    });
    let mut daemon = common::ChildGuard::new(child);
    let t0 = Instant::now();
    while !log.lock().unwrap().iter().any(|l| l.contains("serving")) {
        assert!(
            daemon.child().try_wait().unwrap().is_none(),
            "daemon exited early"
        );
        assert!(t0.elapsed() < Duration::from_secs(120), "daemon not ready");
        std::thread::sleep(Duration::from_millis(50));
    }

    let alone = fixes("solo", replay(&world, work.path(), "solo"), &log);
    assert!(alone >= 20, "the robot alone got only {alone} fixes");

    let stop = Arc::new(AtomicBool::new(false));
    let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
    let hogs: Vec<_> = (0..cores)
        .map(|_| {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let mut x = 0u64;
                while !stop.load(Ordering::Relaxed) {
                    x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
                }
            })
        })
        .collect();
    let robots = ["f1", "f2", "f3", "f4"];
    let children: Vec<_> = robots
        .iter()
        .map(|r| replay(&world, work.path(), r))
        .collect();
    let got: Vec<u64> = robots
        .iter()
        .zip(children)
        .map(|(r, c)| fixes(r, c, &log))
        .collect();
    stop.store(true, Ordering::Relaxed);
    for h in hogs {
        h.join().unwrap();
    }
    eprintln!("alone {alone} fixes; four at once with {cores} hog threads: {got:?}");
    for (r, n) in robots.iter().zip(&got) {
        assert!(
            *n * 10 >= alone * 8,
            "robot {r}: {n} fixes, alone {alone} (all: {got:?})"
        );
    }
    assert!(daemon.child().try_wait().unwrap().is_none(), "daemon died");
}
