//! The daemon's resource bounds over real IPC: `mcl-dlf serve` on the tiny world with one worker, a scan queue of
//! 2 per robot and 8 MiB for all waiting scans. From this test process, robot `flood` sends 60k-point scans in
//! bursts of 5 (its odometry moves 2 m per scan, so every scan asks for an update) while robot `steady`
//! is replayed by `mcl-dlf-replay` at its normal pace. Then:
//! - a scan too large for the scan memory is answered `memory_limit`;
//! - flood's full queue answers every scan it pushes out with `scan_dropped`, one answer per dropped scan, and the
//!   daemon's counters account for every scan flood sent;
//! - steady is still served: it ends tracking near the ground truth with no rejection, and gets at least 80 % of
//!   the fixes that the same replay got alone before the flood;
//! - after a SIGHUP that sets `max_resident_mib = 1`, a new robot's register is refused with `memory_limit`
//!   while flood's scans are still processed.
//!
//! iceoryx2 service names are machine-wide, so everything runs in one test function.

use mcl_dlf_client::{Client, ClientError};
use mcl_dlf_proto::{ErrorCode, LidarPoint, PoseEstimate, PoseSource, WirePose};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

mod common;

const MAP_SESSION: &str = "2025-01-15";
const LIVE_SESSION: &str = "2025-02-04";
const FLOOD_POINTS: usize = 60_000;

fn config(resident_mib: usize) -> String {
    format!(
        "workers = 1\n[ipc]\nmax_points = 600000\nscan_queue_depth = 2\nmax_queued_mib = 8\n\
         max_resident_mib = {resident_mib}\nhousekeeping_s = 0.25\n"
    )
}

fn wait_log(log: &Arc<Mutex<Vec<String>>>, needle: &str, timeout: Duration) {
    let t0 = Instant::now();
    while !log.lock().unwrap().iter().any(|l| l.contains(needle)) {
        assert!(
            t0.elapsed() < timeout,
            "no log line {needle:?}:\n{}",
            log.lock().unwrap().join("\n")
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A point of a 20 m-radius wall ring with some height, so the scan is not degenerate.
fn point(i: usize) -> LidarPoint {
    let a = i as f32 * (std::f32::consts::TAU / FLOOD_POINTS as f32) * 7.0;
    LidarPoint {
        x: 20.0 * a.cos(),
        y: 20.0 * a.sin(),
        z: (i % 16) as f32 * 0.25 - 1.0,
        intensity: 1.0,
    }
}

fn pose_at(x: f64) -> WirePose {
    WirePose {
        position: [x, 0.0, 0.0],
        ..WirePose::IDENTITY
    }
}

/// Flood's answers so far, split into drop notices, memory-limit rejections and fixes.
#[derive(Debug, Default)]
struct Answers {
    dropped: Vec<u64>,
    memory: usize,
    fixes: usize,
    other_rejections: Vec<u32>,
}

impl Answers {
    fn take(&mut self, poses: Vec<PoseEstimate>) {
        for p in poses {
            if p.source == PoseSource::Rejection as u32 {
                match ErrorCode::from_u32(p.error) {
                    Some(ErrorCode::ScanDropped) => self.dropped.push(p.input_seq),
                    Some(ErrorCode::MemoryLimit) => self.memory += 1,
                    _ => self.other_rejections.push(p.error),
                }
            } else if p.source == PoseSource::Coarse as u32 || p.source == PoseSource::Fine as u32 {
                self.fixes += 1;
            }
        }
    }
}

/// Sends flood's scans in bursts of 5 until `stop`, each 1 s of stamps after the last and with odometry 2 m
/// ahead before it; returns the scans sent.
fn flood(c: &mut Client, answers: &mut Answers, stop: &AtomicBool, stamp: &mut i64) -> u64 {
    let mut sent = 0;
    while !stop.load(Ordering::Relaxed) {
        *stamp += 1_000_000_000;
        let x = (*stamp / 1_000_000_000) as f64 * 2.0;
        c.publish_odometry(*stamp, &pose_at(x)).unwrap();
        c.publish_scan(*stamp, FLOOD_POINTS, &WirePose::IDENTITY, point)
            .unwrap();
        sent += 1;
        answers.take(c.receive_poses().unwrap());
        // Bursts of 5 scans, then a pause: a burst is more than one update, the worker's turn and a queue of 2.
        if sent % 5 == 0 {
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    sent
}

/// Robot `robot` replayed from the live drive at twice real time, 60 scans.
fn steady(world: &Path, out: &Path, robot: &str) -> common::ChildGuard {
    let child = Command::new(common::replay_binary())
        .arg("--dataset")
        .arg(world)
        .args(["--session", LIVE_SESSION, "--robot", robot])
        .args(["--rate", "2", "--max-scans", "60", "--settle-s", "2"])
        .args(["--wait-daemon-s", "60", "--json", "--out"])
        .arg(out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("replay starts");
    common::ChildGuard::new(child)
}

fn summary(out: std::process::Output, log: &str) -> serde_json::Value {
    assert!(
        out.status.success(),
        "a replay failed: {}\n{log}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn bounds_answer_with_specific_rejections_and_the_other_robot_is_served() {
    let world = common::service_world();
    let work = tempfile::tempdir().unwrap();
    let cfg = work.path().join("daemon.toml");
    std::fs::write(&cfg, config(0)).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_mcl-dlf"))
        .arg("serve")
        .arg("--config")
        .arg(&cfg)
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
    wait_log(&log, "serving", Duration::from_secs(120));

    let mut c = Client::connect("flood").unwrap();
    c.register().unwrap();
    let mut answers = Answers::default();
    let mut stamp = 1_000_000_000;
    c.publish_odometry(1_000_000_000, &pose_at(0.0)).unwrap();

    // 1. More points than the whole scan memory (8 MiB = 524,288 points of 16 bytes): memory_limit.
    c.publish_scan(1_000_000_000, 600_000, &WirePose::IDENTITY, point)
        .unwrap();
    let t0 = Instant::now();
    while answers.memory == 0 {
        assert!(t0.elapsed() < Duration::from_secs(10), "{answers:?}");
        answers.take(c.receive_poses().unwrap());
        std::thread::sleep(Duration::from_millis(5));
    }

    // 2. Steady alone, then again while flood floods.
    let text = || log.lock().unwrap().join("\n");
    let alone = steady(&world, &work.path().join("alone"), "alone").take();
    let alone = summary(alone.wait_with_output().unwrap(), &text());
    let stop = AtomicBool::new(false);
    let steady = steady(&world, &work.path().join("steady"), "steady");
    let (sent, steady_out) = std::thread::scope(|s| {
        let waiter = s.spawn(|| {
            let out = steady.take().wait_with_output().unwrap();
            stop.store(true, Ordering::Relaxed);
            out
        });
        let sent = flood(&mut c, &mut answers, &stop, &mut stamp);
        (sent, waiter.join().unwrap())
    });
    let s = summary(steady_out, &text());
    eprintln!(
        "flood sent {sent} scans: {} fixes, {} dropped; steady alone: {alone}; steady beside flood: {s}",
        answers.fixes,
        answers.dropped.len()
    );
    for s in [&alone, &s] {
        assert_eq!(s["final_status"], "tracking", "{s}\n{}", text());
        assert!(s["final_error_m"].as_f64().unwrap() < 3.0, "{s}");
        assert_eq!(s["rejections"].as_u64(), Some(0), "{s}");
    }
    // Its fair share: the run queue gives steady a turn between flood's updates.
    let fixes = |s: &serde_json::Value| s["fixes"].as_u64().unwrap();
    assert!(fixes(&alone) >= 20, "{alone}");
    assert!(
        fixes(&s) * 10 >= fixes(&alone) * 8,
        "alone {alone}\nbeside flood {s}"
    );

    // Every scan flood sent is accounted for, and every drop was answered once.
    let t0 = Instant::now();
    let me = loop {
        answers.take(c.receive_poses().unwrap());
        let me = c.robot_status().unwrap();
        let settled =
            me.scans_received == me.scans_processed + me.scans_dropped + me.scans_rejected;
        if settled && me.scans_dropped == answers.dropped.len() as u64 {
            break me;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "{me:?} {answers:?}");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(sent >= 50, "flood sent {sent}");
    assert!(me.scans_dropped >= 1, "no scan dropped: {me:?}");
    assert!(answers.fixes >= 1, "{answers:?}");
    assert!(answers.other_rejections.is_empty(), "{answers:?}");
    // The memory-limit scan, plus flood's: received counts what reached the daemon (iceoryx2's own two-slot
    // buffer overwrites a scan the IPC thread had not read yet, unanswered). Flood's four 0.96 MB scans (one in
    // an update, two waiting, one arriving) and steady's fit in 8 MiB, so the only rejection is the big scan's.
    assert!(me.scans_received <= sent + 1, "{me:?}");
    assert_eq!((me.scans_rejected, answers.memory), (1, 1), "{me:?}");
    let mut seqs = answers.dropped.clone();
    seqs.dedup();
    assert_eq!(seqs.len(), answers.dropped.len(), "one notice per drop");
    assert!(text().contains("scan_dropped"), "logged once");

    // 3. Over the resident-memory bound: no new robot, flood still served.
    std::fs::write(&cfg, config(1)).unwrap();
    let pid = daemon.child().id().to_string();
    assert!(
        Command::new("kill")
            .args(["-HUP", &pid])
            .status()
            .unwrap()
            .success()
    );
    wait_log(&log, "new robots are refused", Duration::from_secs(20));
    let refused = Client::connect("late").unwrap().register();
    match refused {
        Err(ClientError::Refused { code, .. }) => assert_eq!(code, Some(ErrorCode::MemoryLimit)),
        other => panic!("expected memory_limit: {other:?}"),
    }
    let before = c.robot_status().unwrap().scans_processed;
    let stop = AtomicBool::new(false);
    std::thread::scope(|s| {
        s.spawn(|| {
            std::thread::sleep(Duration::from_secs(2));
            stop.store(true, Ordering::Relaxed);
        });
        flood(&mut c, &mut answers, &stop, &mut stamp);
    });
    let t0 = Instant::now();
    while c.robot_status().unwrap().scans_processed <= before {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "flood no longer served"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(
        daemon.child().try_wait().unwrap().is_none(),
        "daemon died:\n{}",
        text()
    );
}
