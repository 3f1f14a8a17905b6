//! The daemon with real processes over real iceoryx2 services: `mcl-dlf serve` on a tiny simulated world (map from
//! one drive), three `mcl-dlf-replay` clients streaming the other drive at once (r1 from the start, r2 kidnapped
//! mid-drive, r3 with a wrong initial-pose hint), a fourth client SIGKILLed mid-stream, and — at the same time,
//! from this test process — a burst of bad input for robot `bad` and garbage control requests. Each bad input
//! must be answered with its specific error code, every replayed robot must reach `tracking` within 3 m of the
//! ground truth, and the daemon must still be running and answering afterwards.
//!
//! iceoryx2 service names are machine-wide, so everything runs in one test function.

use mcl_dlf_client::{Client, ClientError};
use mcl_dlf_proto::{
    ControlRequest, ErrorCode, Header, LidarPoint, Odometry, PROTOCOL_VERSION, PoseEstimate,
    PoseSource, RequestKind, RobotId, ScanHeader, WirePose,
};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

mod common;

const MAP_SESSION: &str = "2025-01-15";
const LIVE_SESSION: &str = "2025-02-04";

fn start_daemon(world: &Path, work: &Path) -> (common::ChildGuard, Arc<Mutex<Vec<String>>>) {
    let config = work.join("daemon.toml");
    std::fs::write(
        &config,
        // A short session lease, so that the SIGKILLed client's robot can be taken over within the test.
        "workers = 2\n[ipc]\nmax_points = 100000\nhousekeeping_s = 0.5\nsession_lease_s = 2.0\n",
    )
    .unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_mcl-dlf"))
        .arg("serve")
        .arg("--config")
        .arg(&config)
        .arg("--map")
        .arg(world.join(MAP_SESSION))
        .arg("--state-dir")
        .arg(work.join("state"))
        .env("RUST_LOG", "info")
        .stderr(Stdio::piped())
        .spawn()
        .expect("daemon starts");
    let log = Arc::new(Mutex::new(Vec::new()));
    let stderr = child.stderr.take().unwrap();
    let sink = log.clone();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            sink.lock().unwrap().push(line);
        }
    });
    let mut guard = common::ChildGuard::new(child);
    let t0 = Instant::now();
    loop {
        if log.lock().unwrap().iter().any(|l| l.contains("serving")) {
            break;
        }
        if let Ok(Some(status)) = guard.child().try_wait() {
            panic!("daemon exited early ({status}): {:?}", log.lock().unwrap());
        }
        assert!(
            t0.elapsed() < Duration::from_secs(300),
            "daemon not ready: {:?}",
            log.lock().unwrap()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    (guard, log)
}

/// Every estimate answering odometry message `seq` within `wait` (odometry poses and rejections).
fn odometry_answers(client: &mut Client, seq: u64, wait: Duration) -> Vec<PoseEstimate> {
    let t0 = Instant::now();
    let mut out = Vec::new();
    while t0.elapsed() < wait {
        out.extend(client.receive_poses().unwrap().into_iter().filter(|p| {
            p.input_seq == seq
                && (p.source == PoseSource::Odometry as u32
                    || p.source == PoseSource::Rejection as u32)
        }));
        std::thread::sleep(Duration::from_millis(5));
    }
    out
}

fn point(i: usize) -> LidarPoint {
    let a = i as f32 * 0.01;
    LidarPoint {
        x: 10.0 * a.cos(),
        y: 10.0 * a.sin(),
        z: 0.5,
        intensity: 1.0,
    }
}

/// Another client can speak neither for `c`'s robot (no token) nor, with `c`'s valid token, for r1, a replayed
/// robot that is being localized meanwhile (the caller checks that r1 ends tracking).
fn sessions(c: &mut Client) {
    let refused = |r: Result<_, ClientError>| match r {
        Err(ClientError::Refused { code, .. }) => code,
        other => panic!("expected a refusal: {other:?}"),
    };
    let mut intruder = Client::connect("bad").unwrap();
    assert_eq!(refused(intruder.register()), Some(ErrorCode::SessionHeld));
    assert_eq!(intruder.session_token(), 0);
    assert_eq!(
        refused(intruder.reset_global()),
        Some(ErrorCode::WrongSessionToken)
    );
    assert_eq!(
        refused(intruder.unregister()),
        Some(ErrorCode::WrongSessionToken)
    );
    // Its ports open (it is in the group), but what it publishes is refused, and the holder sees why.
    intruder.open_ports().unwrap();
    intruder
        .publish_odometry(2_400_000_000, &WirePose::IDENTITY)
        .unwrap();
    common::expect_rejection(c, ErrorCode::WrongSessionToken);
    intruder
        .publish_scan(2_400_000_000, 100, &WirePose::IDENTITY, point)
        .unwrap();
    common::expect_rejection(c, ErrorCode::WrongSessionToken);

    // With c's own token, for r1: an odometry jump and a reset, both refused.
    let r1 = RobotId::new("r1").unwrap();
    let mut spoof = Client::connect("r1").unwrap();
    spoof.open_ports().unwrap();
    let before = spoof.robot_status().unwrap();
    let mut far = WirePose::IDENTITY;
    far.position[0] = -500.0;
    let header = Header::new(r1, u64::MAX / 2, i64::MAX / 2).with_token(c.session_token());
    spoof
        .publish_odometry_msg(&Odometry::new(header, far))
        .unwrap();
    let mut reset = ControlRequest::new(RequestKind::ResetGlobal, r1, 0);
    reset.session_token = c.session_token();
    let r = c.request_raw(reset).unwrap();
    assert_eq!(r.error, ErrorCode::WrongSessionToken as u32);
    let t0 = Instant::now();
    let after = loop {
        let st = spoof.robot_status().unwrap();
        if st.odometry_rejected > before.odometry_rejected {
            break st;
        }
        assert!(t0.elapsed() < Duration::from_secs(10), "{st:?}");
        std::thread::sleep(Duration::from_millis(10));
    };
    assert_eq!(
        after.last_error,
        ErrorCode::WrongSessionToken as u32,
        "{after:?}"
    );
    assert!(
        (after.pose.position[0] - far.position[0]).abs() > 100.0,
        "{after:?}"
    );
}

fn bad_input_burst() {
    let mut c = Client::connect("bad").unwrap();
    c.register().unwrap();
    let id = *c.robot();
    // Odometry first, so later checks have a reference.
    let s1 = c
        .publish_odometry(1_000_000_000, &WirePose::IDENTITY)
        .unwrap();
    assert!(s1 > 0);
    // NaN point.
    c.publish_scan(1_000_000_000, 500, &WirePose::IDENTITY, |i| {
        let mut p = point(i);
        if i == 77 {
            p.z = f32::NAN;
        }
        p
    })
    .unwrap();
    common::expect_rejection(&mut c, ErrorCode::NonFinitePoint);
    // Infinite point.
    c.publish_scan(1_000_000_001, 500, &WirePose::IDENTITY, |i| {
        let mut p = point(i);
        if i == 3 {
            p.x = f32::INFINITY;
        }
        p
    })
    .unwrap();
    common::expect_rejection(&mut c, ErrorCode::NonFinitePoint);
    // Empty scan.
    c.publish_scan(1_000_000_002, 0, &WirePose::IDENTITY, point)
        .unwrap();
    common::expect_rejection(&mut c, ErrorCode::EmptyScan);
    // Over max_points (100000 in the test config).
    c.publish_scan(1_000_000_003, 100_001, &WirePose::IDENTITY, point)
        .unwrap();
    common::expect_rejection(&mut c, ErrorCode::TooManyPoints);
    // Protocol version mismatch.
    let mut h = ScanHeader {
        header: Header::new(id, 1000, 1_000_000_004).with_token(c.session_token()),
        sensor_pose: WirePose::IDENTITY,
    };
    h.header.protocol_version = PROTOCOL_VERSION + 7;
    c.publish_scan_with_header(h, 100, point).unwrap();
    common::expect_rejection(&mut c, ErrorCode::ProtocolVersionMismatch);
    // Another robot's id on this robot's service.
    let mut h2 = h;
    h2.header.protocol_version = PROTOCOL_VERSION;
    h2.header.robot_id = RobotId::new("r1").unwrap();
    c.publish_scan_with_header(h2, 100, point).unwrap();
    common::expect_rejection(&mut c, ErrorCode::RobotMismatch);
    // Timestamps backwards.
    c.publish_odometry(500_000_000, &WirePose::IDENTITY)
        .unwrap();
    common::expect_rejection(&mut c, ErrorCode::TimestampBackwards);
    // Duplicated seq.
    let dup = Odometry::new(
        Header::new(id, s1, 2_000_000_000).with_token(c.session_token()),
        WirePose::IDENTITY,
    );
    c.publish_odometry_msg(&dup).unwrap();
    common::expect_rejection(&mut c, ErrorCode::DuplicateSeq);
    // Non-finite odometry pose.
    let mut nan = WirePose::IDENTITY;
    nan.position[0] = f64::NAN;
    c.publish_odometry(2_100_000_000, &nan).unwrap();
    common::expect_rejection(&mut c, ErrorCode::InvalidPose);
    // Odometry jump: 100 m in 0.1 s. Exactly one answer, a rejection carrying the last good pose; the jumped
    // pose is never published (the IPC side runs the localizer's odometry gate before it fuses anything).
    c.publish_odometry(2_200_000_000, &WirePose::IDENTITY)
        .unwrap();
    let mut far = WirePose::IDENTITY;
    far.position[0] = 100.0;
    let jump_seq = c.publish_odometry(2_300_000_000, &far).unwrap();
    let answers = odometry_answers(&mut c, jump_seq, Duration::from_secs(2));
    assert_eq!(answers.len(), 1, "one answer to the jump: {answers:?}");
    assert_eq!(answers[0].source, PoseSource::Rejection as u32);
    assert_eq!(answers[0].error, ErrorCode::OdometryJump as u32);
    assert!(
        answers[0].pose.position[0].abs() < 1.0,
        "{:?}",
        answers[0].pose
    );
    // An equal stamp is refused as the localizer refuses it.
    let same = c.publish_odometry(2_300_000_000, &far).unwrap();
    let answers = odometry_answers(&mut c, same, Duration::from_secs(1));
    assert_eq!(answers.len(), 1, "{answers:?}");
    assert_eq!(answers[0].error, ErrorCode::TimestampBackwards as u32);

    sessions(&mut c);

    // Control: unknown robot, garbage bytes, bad kind, bad id bytes, bad hint.
    let mut ghost = Client::connect("ghost").unwrap();
    match ghost.status() {
        Err(ClientError::Refused { code, .. }) => assert_eq!(code, Some(ErrorCode::UnknownRobot)),
        other => panic!("status of an unknown robot: {other:?}"),
    }
    match ghost.reset_global() {
        Err(ClientError::Refused { code, .. }) => assert_eq!(code, Some(ErrorCode::UnknownRobot)),
        other => panic!("reset of an unknown robot: {other:?}"),
    }
    let mut seed = 0x9e37_79b9_7f4a_7c15u64;
    for _ in 0..20 {
        let mut bytes = [0u8; size_of::<ControlRequest>()];
        for b in bytes.iter_mut() {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            *b = seed as u8;
        }
        // SAFETY: ControlRequest holds only integers and floats, so every byte pattern is a valid value.
        let garbage: ControlRequest = unsafe { std::ptr::read_unaligned(bytes.as_ptr().cast()) };
        let r = c.request_raw(garbage).unwrap();
        assert_eq!(r.error, ErrorCode::ProtocolVersionMismatch as u32);
    }
    let mut req = ControlRequest::new(RequestKind::Status, id, 0);
    req.kind = 0xdead_beef;
    assert_eq!(
        c.request(req).unwrap().error,
        ErrorCode::UnknownRequest as u32
    );
    let mut req = ControlRequest::new(RequestKind::ResetGlobal, id, 0);
    req.robot_id.bytes = [0xfe; 32];
    assert_eq!(
        c.request(req).unwrap().error,
        ErrorCode::InvalidRobotId as u32
    );
    let mut hint = ControlRequest::new(RequestKind::SetPoseHint, id, 0);
    hint.sigma_xy = -1.0;
    hint.sigma_yaw = 0.5;
    assert_eq!(
        c.request(hint).unwrap().error,
        ErrorCode::InvalidArgument as u32
    );
    hint.sigma_xy = 1.0;
    hint.pose.orientation = [0.0; 4];
    assert_eq!(
        c.request(hint).unwrap().error,
        ErrorCode::InvalidPose as u32
    );

    // The daemon counted it all and still answers.
    let st = c.status().unwrap();
    let me = st.robot_entries()[0];
    assert_eq!(me.robot_id, id);
    assert!(me.scans_rejected >= 6, "{me:?}");
    assert!(me.odometry_rejected >= 5, "{me:?}");
    assert!(st.inputs_rejected >= 34, "{st:?}");
    assert_eq!(c.unregister().unwrap().error, ErrorCode::Ok as u32);
    match c.status() {
        Err(ClientError::Refused { code, .. }) => assert_eq!(code, Some(ErrorCode::UnknownRobot)),
        other => panic!("status after unregister: {other:?}"),
    }
}

#[test]
fn daemon_localizes_a_replayed_drive_and_survives_bad_input() {
    let world = common::service_world();
    let replay = common::replay_binary();
    let work = tempfile::tempdir().unwrap();
    let (mut daemon, log) = start_daemon(&world, work.path());

    // Three robots at once: r1 from the start, r2 kidnapped (mid-drive, reset to global), r3 with a wrong
    // initial-pose hint 50 m off; plus a client SIGKILLed mid-stream and the bad-input burst.
    let spawn = |robot: &str, extra: &[&str]| {
        let child = Command::new(&replay)
            .arg("--dataset")
            .arg(&world)
            .args([
                "--session",
                LIVE_SESSION,
                "--robot",
                robot,
                "--rate",
                "3",
                "--json",
            ])
            .args(extra)
            .arg("--out")
            .arg(work.path().join(format!("report-{robot}")))
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("replay starts");
        common::ChildGuard::new(child)
    };
    let r1 = spawn("r1", &["--max-scans", "110"]);
    let r2 = spawn(
        "r2",
        &["--start-scan", "60", "--max-scans", "110", "--reset"],
    );
    let r3 = spawn("r3", &["--max-scans", "110", "--hint", "40,-30,1.0"]);
    let mut victim = spawn("victim", &[]);
    std::thread::sleep(Duration::from_secs(4));
    victim.child().kill().unwrap();
    let _ = victim.child().wait();

    bad_input_burst();

    // The killed client's robot can be served again by a new client, whose streams start afresh: its first
    // odometry message (seq 1, an early stamp) is accepted and fused, not refused as a repeat of the dead
    // client's stream.
    let mut c = Client::connect("victim").unwrap();
    c.register().unwrap();
    c.publish_odometry(1, &WirePose::IDENTITY).unwrap();
    let t0 = Instant::now();
    loop {
        let poses = c.receive_poses().unwrap();
        if let Some(p) = poses.iter().find(|p| p.input_seq == 1) {
            assert_eq!(
                (p.source, p.error),
                (PoseSource::Odometry as u32, ErrorCode::Ok as u32),
                "{p:?}"
            );
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "no pose for the re-opened robot"
        );
        std::thread::sleep(Duration::from_millis(10));
    }

    for (name, child) in [("r1", r1), ("r2", r2), ("r3", r3)] {
        let out = child.take().wait_with_output().unwrap();
        let log_text = log.lock().unwrap().join("\n");
        assert!(
            out.status.success(),
            "{name} replay failed: {}\n--- daemon log ---\n{log_text}",
            String::from_utf8_lossy(&out.stderr)
        );
        let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let report = work.path().join(format!("report-{name}"));
        let on_disk: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(report.join("summary.json")).unwrap())
                .unwrap();
        assert_eq!(summary, on_disk);
        assert!(report.join("results.csv").is_file());
        assert_eq!(
            summary["final_status"], "tracking",
            "{name}: {summary}\n{log_text}"
        );
        let err = summary["final_error_m"].as_f64().unwrap();
        assert!(err < 3.0, "{name}: final error {err} m: {summary}");
        // r1's client saw the one odometry message spoofed on its service refused (`sessions`); no other.
        let expected = u64::from(name == "r1");
        assert_eq!(
            summary["rejections"].as_u64(),
            Some(expected),
            "{name}: {summary}"
        );
    }
    let log_text = log.lock().unwrap().join("\n");
    assert!(log_text.contains("pose hint rejected"), "{log_text}");

    // Still serving after everything.
    assert!(
        daemon.child().try_wait().unwrap().is_none(),
        "daemon died:\n{log_text}"
    );
    let mut c = Client::connect("r1").unwrap();
    let st = c.status_all().unwrap();
    assert_eq!(st.error, ErrorCode::Ok as u32);
    let r1 = st
        .robot_entries()
        .iter()
        .find(|r| r.robot_id.as_str() == "r1")
        .copied()
        .unwrap();
    assert!(r1.updates > 10, "{r1:?}");
    assert!(st.map_id_str().contains(MAP_SESSION), "{}", st.map_id_str());
    assert!(!log_text.contains("panicked"), "{log_text}");

    // SIGTERM ends it with status 0.
    let pid = daemon.child().id().to_string();
    assert!(
        Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success()
    );
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = daemon.child().try_wait().unwrap() {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "daemon ignores SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "exit status {status}");
}
