//! The daemon's process lifecycle with real processes on the tiny world, served from a map file: systemd
//! notifications (READY, WATCHDOG, RELOADING, STOPPING) on a test socket, SIGHUP reload keeping the robot,
//! the metrics endpoint, SIGTERM → exit 0 with the state file written, and a restart that resumes the robot from
//! its saved pose (its track goes on: `unconfirmed` at once; the replay that follows is a new client, whose
//! odometry is another stream, so the pose becomes a prior, `converging`, then `tracking` on the rest of the drive). Also: a corrupt map file at
//! start exits non-zero with a clear message and writes nothing, and the shipped systemd unit passes
//! `systemd-analyze verify`.
//!
//! iceoryx2 service names are machine-wide, so the daemon cases run in one test function.
//! Wall time: about 45 s on 2 busy cores (debug profile), most of it the two replays.

use mcl_dlf_client::Client;
use mcl_dlf_proto::{ErrorCode, WireStatus};
use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

mod common;

const MAP_SESSION: &str = "2025-01-15";
const LIVE_SESSION: &str = "2025-02-04";

/// A running daemon with its log lines.
struct Daemon {
    child: common::ChildGuard,
    log: Arc<Mutex<Vec<String>>>,
}

impl Daemon {
    fn start(args: &[&std::ffi::OsStr], env: &[(&str, &std::ffi::OsStr)]) -> Self {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_mcl-dlf"));
        cmd.arg("serve").args(args).env("RUST_LOG", "info");
        for (k, v) in env {
            cmd.env(k, v);
        }
        let mut child = cmd.stderr(Stdio::piped()).spawn().expect("daemon starts");
        let log = Arc::new(Mutex::new(Vec::new()));
        let stderr = child.stderr.take().unwrap();
        let sink = log.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                sink.lock().unwrap().push(line);
            }
        });
        let d = Self {
            child: common::ChildGuard::new(child),
            log,
        };
        d.wait_log("serving", Duration::from_secs(120));
        d
    }

    fn text(&self) -> String {
        self.log.lock().unwrap().join("\n")
    }

    fn wait_log(&self, needle: &str, timeout: Duration) -> String {
        let t0 = Instant::now();
        loop {
            if let Some(l) = self.log.lock().unwrap().iter().find(|l| l.contains(needle)) {
                return l.clone();
            }
            assert!(
                t0.elapsed() < timeout,
                "no log line {needle:?}:\n{}",
                self.text()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    fn signal(&mut self, sig: &str) {
        let pid = self.child.child().id().to_string();
        assert!(
            Command::new("kill")
                .args([sig, &pid])
                .status()
                .unwrap()
                .success()
        );
    }

    fn wait_exit(&mut self, timeout: Duration) -> std::process::ExitStatus {
        let t0 = Instant::now();
        loop {
            if let Some(s) = self.child.child().try_wait().unwrap() {
                return s;
            }
            assert!(
                t0.elapsed() < timeout,
                "daemon did not exit:\n{}",
                self.text()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

/// Streams `count` scans from `start` as robot r1; returns the summary and the first fix's status (the
/// `status` column of `results.csv`).
fn replay(world: &Path, out: &Path, start: usize, count: usize) -> (serde_json::Value, String) {
    let out_run = Command::new(common::replay_binary())
        .arg("--dataset")
        .arg(world)
        .args([
            "--session",
            LIVE_SESSION,
            "--robot",
            "r1",
            "--rate",
            "6",
            "--json",
        ])
        .args(["--settle-s", "2"])
        .args([
            "--start-scan",
            &start.to_string(),
            "--max-scans",
            &count.to_string(),
        ])
        .arg("--out")
        .arg(out)
        .output()
        .expect("replay runs");
    assert!(
        out_run.status.success(),
        "replay failed: {}",
        String::from_utf8_lossy(&out_run.stderr)
    );
    let summary: serde_json::Value = serde_json::from_slice(&out_run.stdout).unwrap();
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    let first = csv
        .lines()
        .nth(1)
        .and_then(|l| l.split(',').nth(3))
        .unwrap_or("")
        .to_string();
    (summary, first)
}

fn r1_status(c: &mut Client) -> mcl_dlf_proto::RobotStatus {
    let st = c.status().unwrap();
    assert_eq!(st.error, ErrorCode::Ok as u32);
    st.robot_entries()[0]
}

fn scrape(addr: &str) -> String {
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n")
        .unwrap();
    let mut text = String::new();
    s.read_to_string(&mut text).unwrap();
    text
}

#[test]
fn sigterm_saves_poses_sighup_keeps_robots_and_a_restart_resumes_them() {
    let world = common::service_world();
    let work = tempfile::tempdir().unwrap();
    let map = work.path().join("tiny.map.safetensors");
    let built = Command::new(env!("CARGO_BIN_EXE_mcl-dlf"))
        .args(["map", "build", "--dataset"])
        .arg(&world)
        .args(["--sessions", MAP_SESSION, "--spacing", "2", "--out"])
        .arg(&map)
        .output()
        .unwrap();
    assert!(
        built.status.success(),
        "{}",
        String::from_utf8_lossy(&built.stderr)
    );
    let config = work.path().join("daemon.toml");
    std::fs::write(
        &config,
        "workers = 2\n[ipc]\nhousekeeping_s = 0.25\n[metrics]\nlisten = \"127.0.0.1:0\"\n",
    )
    .unwrap();
    let state = work.path().join("state");
    let sock_path = work.path().join("notify.sock");
    let sock = UnixDatagram::bind(&sock_path).unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    let notes = Arc::new(Mutex::new(Vec::<String>::new()));
    let sink = notes.clone();
    std::thread::spawn(move || {
        let mut buf = [0u8; 1024];
        loop {
            match sock.recv(&mut buf) {
                Ok(n) => sink
                    .lock()
                    .unwrap()
                    .push(String::from_utf8_lossy(&buf[..n]).into_owned()),
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(_) => return,
            }
        }
    });
    let args = [
        "--config".as_ref(),
        config.as_os_str(),
        "--map".as_ref(),
        map.as_os_str(),
        "--state-dir".as_ref(),
        state.as_os_str(),
    ];
    let env = [
        ("NOTIFY_SOCKET", sock_path.as_os_str()),
        ("WATCHDOG_USEC", "2000000".as_ref()),
    ];
    let noted = |prefix: &str| notes.lock().unwrap().iter().any(|n| n.starts_with(prefix));

    // 1. Serve, localize r1 on the first 60 scans.
    let mut d = Daemon::start(&args, &env);
    let (s1, _) = replay(&world, &work.path().join("run1"), 0, 60);
    assert_eq!(s1["final_status"], "tracking", "{s1}\n{}", d.text());
    assert!(s1["final_error_m"].as_f64().unwrap() < 3.0, "{s1}");
    assert!(
        noted("READY=1\nSTATUS=serving"),
        "{:?}",
        notes.lock().unwrap()
    );
    let t0 = Instant::now();
    while !noted("WATCHDOG=1") {
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "no watchdog keep-alive"
        );
        std::thread::sleep(Duration::from_millis(50));
    }

    // Metrics: the update-latency histogram of r1 and its counters.
    let line = d.wait_log("metrics on http://", Duration::from_secs(1));
    let addr = line
        .split("http://")
        .nth(1)
        .and_then(|s| s.split('/').next())
        .unwrap()
        .to_string();
    let m = scrape(&addr);
    assert!(m.starts_with("HTTP/1.1 200 OK"), "{m}");
    assert!(
        m.contains("mcl_dlf_update_latency_seconds_count{robot=\"r1\"}"),
        "{m}"
    );
    assert!(
        m.contains("mcl_dlf_scans_received_total{robot=\"r1\"} 60"),
        "{m}"
    );

    // While serving, the state file is checkpointed (every 5 s by default), so a crash resumes r1 too.
    let t0 = Instant::now();
    loop {
        let saved = std::fs::read_to_string(state.join("robots.json")).unwrap_or_default();
        if saved.contains("\"r1\"") && saved.contains("\"tracking\"") {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(15),
            "no checkpoint: {saved:?}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }

    // 2. SIGHUP: same map, r1 keeps tracking.
    let mut c = Client::connect("r1").unwrap();
    d.signal("-HUP");
    d.wait_log("reloaded; same map", Duration::from_secs(20));
    let r1 = r1_status(&mut c);
    assert_eq!(r1.status, WireStatus::Tracking as u32, "{r1:?}");
    assert!(noted("RELOADING=1\nMONOTONIC_USEC="));

    // 3. SIGTERM: exit 0, state file with r1 tracking near its last ground-truth pose.
    d.signal("-TERM");
    let status = d.wait_exit(Duration::from_secs(20));
    assert!(status.success(), "exit {status}:\n{}", d.text());
    assert!(noted("STOPPING=1"));
    let saved: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(state.join("robots.json")).unwrap()).unwrap();
    let r = &saved["robots"][0];
    assert_eq!(r["id"], "r1", "{saved}");
    assert_eq!(r["status"], "tracking", "{saved}");
    let (x, y) = (
        r["pose"][0].as_f64().unwrap(),
        r["pose"][1].as_f64().unwrap(),
    );
    drop(d);

    // 4. Restart within seconds: r1 is back before any client speaks, its track going on from the saved pose
    // (`unconfirmed` until an update supports it), and confirms it.
    let d = Daemon::start(&args, &env);
    d.wait_log("resumed from the saved pose", Duration::from_secs(5));
    assert!(
        d.text()
            .contains("tracking, unconfirmed until an update supports it"),
        "{}",
        d.text()
    );
    let r1 = r1_status(&mut Client::connect("r1").unwrap());
    assert_eq!(r1.status, WireStatus::Unconfirmed as u32, "{r1:?}");
    assert!((r1.pose.position[0] - x).abs() < 1e-6 && (r1.pose.position[1] - y).abs() < 1e-6);
    // The replay is a new client (no saved token): its odometry does not continue the last one's, so the saved
    // pose becomes a prior to verify (`converging`), not a track to go on with, and the filter confirms it.
    let (s2, first) = replay(&world, &work.path().join("run2"), 60, 30);
    assert_eq!(first, "converging", "{s2}");
    assert_eq!(s2["final_status"], "tracking", "{s2}\n{}", d.text());
    assert!(s2["final_error_m"].as_f64().unwrap() < 3.0, "{s2}");
    assert!(!d.text().contains("panicked"), "{}", d.text());
}

#[test]
fn a_corrupt_map_file_stops_the_start_with_a_clear_error_and_writes_nothing() {
    let work = tempfile::tempdir().unwrap();
    let map = work.path().join("corrupt.safetensors");
    std::fs::write(&map, b"\x10\x00\x00\x00\x00\x00\x00\x00{\"broken\": tr").unwrap();
    let state = work.path().join("state");
    let out = Command::new(env!("CARGO_BIN_EXE_mcl-dlf"))
        .arg("serve")
        .arg("--map")
        .arg(&map)
        .arg("--state-dir")
        .arg(&state)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("cannot load the map file") && err.contains("corrupt.safetensors"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    assert!(!state.exists(), "the state folder was created");
    let entries: Vec<_> = std::fs::read_dir(work.path()).unwrap().collect();
    assert_eq!(entries.len(), 1, "files were written next to the map");
}

#[test]
fn the_systemd_unit_passes_systemd_analyze_verify() {
    let tool = Command::new("systemd-analyze").arg("--version").output();
    if !matches!(&tool, Ok(o) if o.status.success()) {
        println!("SKIPPED: systemd-analyze is not installed (apt-get install systemd)");
        return;
    }
    let unit = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/systemd/mcl-dlf.service");
    let text = std::fs::read_to_string(&unit).unwrap();
    assert!(text.contains("Type=notify") && text.contains("WatchdogSec="));
    // iceoryx2's folder is inside the unit's own runtime directory, which only its group may enter.
    assert!(
        text.contains("Environment=MCL_DLF_IPC_ROOT=/run/mcl-dlf/iceoryx2")
            && text.contains("RuntimeDirectory=mcl-dlf\n")
            && text.contains("RuntimeDirectoryMode=0750")
    );
    // verify checks that ExecStart's binary exists: point it at the one just built, change nothing else.
    let dir = tempfile::tempdir().unwrap();
    let copy = dir.path().join("mcl-dlf.service");
    let bin = env!("CARGO_BIN_EXE_mcl-dlf");
    std::fs::write(&copy, text.replace("/usr/bin/mcl-dlf ", &format!("{bin} "))).unwrap();
    let out = Command::new("systemd-analyze")
        .arg("verify")
        .arg(&copy)
        .output()
        .unwrap();
    let msg = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "systemd-analyze verify failed:\n{msg}"
    );
    assert!(
        !msg.contains("mcl-dlf.service"),
        "warnings about the unit:\n{msg}"
    );
}
