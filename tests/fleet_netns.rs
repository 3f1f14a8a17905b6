//! The fleet over zenoh between "hosts" that this test makes: network namespaces joined by veth pairs to a
//! bridge, with only addresses inside them (10.77.0.0/24). A zenoh router (`mcl-dlf router`) in one, daemon A and
//! daemon B (`mcl-dlf serve` with `[zenoh]`, each with its own iceoryx2 folder) in two more, and a robot host in
//! the fourth, whose clients reach the daemons only through the router. `mcl-dlf watch` records every status the
//! daemons publish.
//!
//! 1. A remote robot streams a drive through A over zenoh, in lock-step, while the same drive goes into A over
//!    iceoryx2 on A's host: the two median errors agree within 1 cm.
//! 2. Bad input over the network (wrong version, truncated payload, unknown robot, wrong session token) gets the
//!    same specific codes as over iceoryx2 (this test binary, run again inside the robot host's namespace).
//! 3. A robot starts driving through A at its recorded pace, and tracks.
//! 4. B joins. 20 remote robots register and stream: they split across A and B by load.
//! 5. A is SIGKILLed. B takes the driving robot over and publishes its first fix within 5 s of the kill, with no
//!    change on the client, and is tracking afterwards; every robot A held is B's.
//! 6. From the statuses: no robot was ever published by two daemons at once.
//!
//! Needs root (namespaces); CI runs as root. Without root the test says so and does nothing.

use mcl_dlf_client::{Client, ClientError, ZenohOptions};
use mcl_dlf_proto::{
    ControlRequest, ErrorCode, Header, LidarPoint, PROTOCOL_VERSION, PointEncoding, RequestKind,
    RobotId, ScanHeader, WirePose, from_bytes, to_bytes,
};
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

mod common;

const MAP_SESSION: &str = "2025-01-15";
const LIVE_SESSION: &str = "2025-02-04";
const PREFIX: &str = "fleet-test";
const ROUTER: &str = "tcp/10.77.0.1:7447";
/// The environment variable that makes [`robot_host_bad_input`] run (inside the robot host's namespace).
const HELPER_ENV: &str = "MCL_DLF_FLEET_HELPER_CONNECT";

fn unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_millis() as u64
}

fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions.
    unsafe { libc::geteuid() == 0 }
}

fn sh(args: &[&str]) {
    let out = Command::new(args[0]).args(&args[1..]).output().unwrap();
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The namespaces: `<p>br` holds the bridge, `<p>rt`, `<p>a`, `<p>b`, `<p>h` one host each. Removed at drop.
struct Net {
    prefix: String,
}

impl Net {
    const HOSTS: [(&'static str, u8); 4] = [("rt", 1), ("a", 2), ("b", 3), ("h", 4)];

    fn new() -> Self {
        let prefix = format!("mdl{}", std::process::id() % 100_000);
        let net = Net { prefix };
        let br = net.ns("br");
        sh(&["ip", "netns", "add", &br]);
        sh(&["ip", "-n", &br, "link", "add", "br0", "type", "bridge"]);
        sh(&["ip", "-n", &br, "link", "set", "br0", "up"]);
        for (host, octet) in Self::HOSTS {
            let ns = net.ns(host);
            let (inner, outer) = (
                format!("{}{host}0", net.prefix),
                format!("{}{host}1", net.prefix),
            );
            sh(&["ip", "netns", "add", &ns]);
            sh(&[
                "ip", "link", "add", &inner, "type", "veth", "peer", "name", &outer,
            ]);
            sh(&["ip", "link", "set", &inner, "netns", &ns]);
            sh(&["ip", "link", "set", &outer, "netns", &br]);
            sh(&["ip", "-n", &ns, "link", "set", &inner, "name", "eth0"]);
            let addr = format!("10.77.0.{octet}/24");
            sh(&["ip", "-n", &ns, "addr", "add", &addr, "dev", "eth0"]);
            sh(&["ip", "-n", &ns, "link", "set", "eth0", "up"]);
            sh(&["ip", "-n", &ns, "link", "set", "lo", "up"]);
            sh(&["ip", "-n", &br, "link", "set", &outer, "master", "br0"]);
            sh(&["ip", "-n", &br, "link", "set", &outer, "up"]);
        }
        net
    }

    fn ns(&self, host: &str) -> String {
        format!("{}{host}", self.prefix)
    }

    /// `program args…` run inside `host`'s namespace.
    fn command(&self, host: &str, program: &Path) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.ns(host)]).arg(program);
        c
    }
}

impl Drop for Net {
    fn drop(&mut self) {
        for host in ["br", "rt", "a", "b", "h"] {
            let _ = Command::new("ip")
                .args(["netns", "del", &self.ns(host)])
                .status();
        }
    }
}

/// A process whose stderr (or stdout) lines are collected as they come.
struct Logged {
    child: common::ChildGuard,
    lines: Arc<Mutex<Vec<String>>>,
}

impl Logged {
    fn spawn(mut cmd: Command, stdout: bool) -> Self {
        cmd.stdin(Stdio::null());
        if stdout {
            cmd.stdout(Stdio::piped()).stderr(Stdio::null());
        } else {
            cmd.stdout(Stdio::null()).stderr(Stdio::piped());
        }
        let mut child = cmd.spawn().expect("spawn");
        let lines = Arc::new(Mutex::new(Vec::new()));
        let sink = lines.clone();
        let reader: Box<dyn std::io::Read + Send> = match stdout {
            true => Box::new(child.stdout.take().unwrap()),
            false => Box::new(child.stderr.take().unwrap()),
        };
        std::thread::spawn(move || {
            for line in BufReader::new(reader).lines().map_while(Result::ok) {
                sink.lock().unwrap().push(line);
            }
        });
        Logged {
            child: common::ChildGuard::new(child),
            lines,
        }
    }

    fn text(&self) -> String {
        self.lines.lock().unwrap().join("\n")
    }

    fn wait_for(&mut self, needle: &str, within: Duration) {
        let t0 = Instant::now();
        while !self
            .lines
            .lock()
            .unwrap()
            .iter()
            .any(|l| l.contains(needle))
        {
            if let Ok(Some(status)) = self.child.child().try_wait() {
                panic!("exited ({status}) before {needle:?}:\n{}", self.text());
            }
            assert!(t0.elapsed() < within, "no {needle:?}:\n{}", self.text());
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

fn daemon(net: &Net, host: &str, world: &Path, work: &Path) -> Logged {
    let dir = work.join(host);
    std::fs::create_dir_all(dir.join("ipc")).unwrap();
    let config = dir.join("daemon.toml");
    std::fs::write(
        &config,
        format!(
            "workers = 1\n[ipc]\nmax_robots = 32\nhousekeeping_s = 0.5\nsession_lease_s = 1.0\n\
             [zenoh]\nenabled = true\nmode = \"client\"\nconnect = [\"{ROUTER}\"]\nprefix = \"{PREFIX}\"\n"
        ),
    )
    .unwrap();
    let mut cmd = net.command(host, Path::new(env!("CARGO_BIN_EXE_mcl-dlf")));
    cmd.arg("serve")
        .arg("--config")
        .arg(&config)
        .arg("--map")
        .arg(world.join(MAP_SESSION))
        .arg("--state-dir")
        .arg(dir.join("state"))
        .env("MCL_DLF_IPC_ROOT", dir.join("ipc"))
        .env("RUST_LOG", "info");
    let mut d = Logged::spawn(cmd, false);
    d.wait_for("serving", Duration::from_secs(120));
    d
}

/// `mcl-dlf-replay` of the live drive as `robot` (over zenoh unless `local_root` names a daemon's iceoryx2).
fn replay(
    net: &Net,
    host: &str,
    world: &Path,
    out: &Path,
    robot: &str,
    local_root: Option<&Path>,
) -> Command {
    let mut c = net.command(host, &common::replay_binary());
    c.arg("--dataset")
        .arg(world)
        .args([
            "--session",
            LIVE_SESSION,
            "--robot",
            robot,
            "--wait-daemon-s",
            "30",
        ])
        .arg("--out")
        .arg(out.join(robot));
    match local_root {
        Some(root) => c.env("MCL_DLF_IPC_ROOT", root),
        None => c.args([
            "--transport",
            "zenoh",
            "--connect",
            ROUTER,
            "--prefix",
            PREFIX,
        ]),
    };
    c
}

fn summary(mut c: Command, what: &str) -> Value {
    let out = c.arg("--json").output().unwrap();
    assert!(
        out.status.success(),
        "{what}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// One status sample as `mcl-dlf watch --json` printed it.
struct Status {
    unix_ms: u64,
    robot: String,
    daemon: String,
    status: String,
    last_fix_stamp_ns: i64,
}

fn statuses(watch: &Logged) -> Vec<Status> {
    watch
        .lines
        .lock()
        .unwrap()
        .iter()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .map(|v| Status {
            unix_ms: v["unix_ms"].as_u64().unwrap(),
            robot: v["robot"].as_str().unwrap().to_string(),
            daemon: v["daemon"].as_str().unwrap().to_string(),
            status: v["status"].as_str().unwrap().to_string(),
            last_fix_stamp_ns: v["last_fix_stamp_ns"].as_i64().unwrap(),
        })
        .collect()
}

/// The daemon that publishes `robot`'s statuses, once one does.
fn holder(watch: &Logged, robot: &str, within: Duration) -> String {
    let t0 = Instant::now();
    loop {
        if let Some(s) = statuses(watch).into_iter().rev().find(|s| s.robot == robot) {
            return s.daemon;
        }
        assert!(t0.elapsed() < within, "no status of {robot}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Each robot's statuses, in the order they arrived, must come from one daemon, then perhaps another, and never
/// back: two daemons publishing one robot in turn would be two owners at once.
fn assert_one_owner_at_a_time(all: &[Status]) {
    let mut runs: BTreeMap<&str, Vec<&str>> = BTreeMap::new();
    for s in all {
        let r = runs.entry(s.robot.as_str()).or_default();
        if r.last() != Some(&s.daemon.as_str()) {
            r.push(&s.daemon);
        }
    }
    for (robot, owners) in &runs {
        let distinct: BTreeSet<_> = owners.iter().collect();
        assert_eq!(
            distinct.len(),
            owners.len(),
            "{robot} went back and forth between daemons: {owners:?}"
        );
    }
}

#[test]
fn a_fleet_of_two_daemons_serves_remote_robots_and_survives_a_sigkill() {
    if !is_root() {
        eprintln!("skipped: network namespaces need root (CI runs as root)");
        return;
    }
    let world = common::service_world();
    let work = tempfile::tempdir().unwrap();
    let w = work.path();
    let net = Net::new();
    let mcl = Path::new(env!("CARGO_BIN_EXE_mcl-dlf"));

    let mut router_cmd = net.command("rt", mcl);
    router_cmd
        .args(["router", "--listen", ROUTER])
        .env("RUST_LOG", "info");
    let mut router = Logged::spawn(router_cmd, false);
    router.wait_for("listening", Duration::from_secs(20));
    let mut watch_cmd = net.command("rt", mcl);
    watch_cmd.args(["watch", "--connect", ROUTER, "--prefix", PREFIX, "--json"]);
    let watch = Logged::spawn(watch_cmd, true);

    // 1. The same drive over zenoh and over iceoryx2, both through A, in lock-step.
    let mut a = daemon(&net, "a", &world, w);
    let a_ipc = w.join("a").join("ipc");
    let lockstep = ["--rate", "max", "--odometry-per-scan", "--max-scans", "60"];
    let mut remote = replay(&net, "h", &world, w, "remote", None);
    remote.args(lockstep).args(["--encoding", "f32"]);
    let mut local = replay(&net, "a", &world, w, "local", Some(&a_ipc));
    local.args(lockstep);
    let remote = std::thread::spawn(move || summary(remote, "remote replay"));
    let local = summary(local, "local replay");
    let remote = remote.join().unwrap();
    let median = |s: &Value| s["median_error_m"].as_f64().unwrap();
    eprintln!(
        "over zenoh: median {:.4} m, {} fixes; over iceoryx2: median {:.4} m, {} fixes",
        median(&remote),
        remote["fixes"],
        median(&local),
        local["fixes"]
    );
    assert!(remote["fixes"].as_u64().unwrap() >= 20, "{remote}");
    assert!(
        (median(&remote) - median(&local)).abs() <= 0.01,
        "zenoh {remote}\niceoryx2 {local}"
    );
    let a_id = holder(&watch, "remote", Duration::from_secs(5));

    // 2. Bad input from the robot host.
    let helper = net
        .command("h", &std::env::current_exe().unwrap())
        .args([
            "robot_host_bad_input",
            "--exact",
            "--ignored",
            "--nocapture",
        ])
        .env(HELPER_ENV, ROUTER)
        .output()
        .unwrap();
    assert!(
        helper.status.success() && String::from_utf8_lossy(&helper.stdout).contains("1 passed"),
        "bad input over zenoh:\n{}\n{}\n--- A ---\n{}",
        String::from_utf8_lossy(&helper.stdout),
        String::from_utf8_lossy(&helper.stderr),
        a.text()
    );

    // 3. A robot tracking through A at its recorded pace (A is the only daemon yet).
    let mut drive = replay(&net, "h", &world, w, "mover", None);
    drive.args([
        "--rate",
        "1",
        "--hint-ground-truth",
        "--progress",
        "--max-scans",
        "400",
    ]);
    let mut mover = Logged::spawn(drive, true);
    let on_a = holder(&watch, "mover", Duration::from_secs(30));
    assert_eq!(on_a, a_id);
    let t0 = Instant::now();
    while !statuses(&watch)
        .iter()
        .any(|s| s.robot == "mover" && s.daemon == a_id && s.status == "tracking")
    {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "mover never tracked on A:\n{}",
            a.text()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    // 4. B joins; 20 robots split across the two (A holds two already).
    let b = daemon(&net, "b", &world, w);
    let fleet: Vec<String> = (0..20).map(|i| format!("f{i:02}")).collect();
    let children: Vec<_> = fleet
        .iter()
        .map(|r| {
            let mut c = replay(&net, "h", &world, w, r, None);
            c.args([
                "--rate",
                "max",
                "--odometry-per-scan",
                "--max-scans",
                "6",
                "--json",
            ]);
            c.stdout(Stdio::piped()).stderr(Stdio::piped());
            let child = common::ChildGuard::new(c.spawn().unwrap());
            std::thread::sleep(Duration::from_millis(150));
            child
        })
        .collect();
    for (r, c) in fleet.iter().zip(children) {
        let out = c.take().wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "{r}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let s: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert!(s["fixes"].as_u64().unwrap() >= 1, "{r}: {s}");
    }
    let mut held: BTreeMap<String, usize> = BTreeMap::new();
    for r in &fleet {
        *held
            .entry(holder(&watch, r, Duration::from_secs(5)))
            .or_default() += 1;
    }
    eprintln!("20 robots held: {held:?}");
    assert_eq!(held.len(), 2, "{held:?}");
    assert!(held.values().all(|&n| n >= 8), "{held:?}");

    // 5. A dies while the robot drives on.
    std::thread::sleep(Duration::from_millis(1500));
    let killed_ms = unix_ms();
    let _ = a.child.child().kill();
    let _ = a.child.child().wait();
    let t0 = Instant::now();
    let first_b_fix = loop {
        let b_fix = statuses(&watch).into_iter().find(|s| {
            s.robot == "mover"
                && s.daemon != a_id
                && s.last_fix_stamp_ns != 0
                && s.unix_ms > killed_ms
        });
        if let Some(s) = b_fix {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "no fix from B:\n--- B ---\n{}\n--- mover ---\n{}",
            b.text(),
            mover.text()
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let failover_ms = first_b_fix.unix_ms - killed_ms;
    // The client's own view: its first fix after the kill.
    let client_first = mover
        .lines
        .lock()
        .unwrap()
        .iter()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter_map(|v| v["unix_ms"].as_u64())
        .find(|&t| t > killed_ms);
    eprintln!(
        "failover: B's first fix published {failover_ms} ms after A's SIGKILL (client's first fix after it: {:?} ms)",
        client_first.map(|t| t - killed_ms)
    );
    assert!(failover_ms <= 5_000, "failover took {failover_ms} ms");
    let t0 = Instant::now();
    while !statuses(&watch)
        .iter()
        .any(|s| s.robot == "mover" && s.daemon != a_id && s.status == "tracking")
    {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "mover never tracked on B:\n{}",
            b.text()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    // Every robot of A's is B's now.
    let after = unix_ms() + 500;
    std::thread::sleep(Duration::from_millis(800));
    let now_held: BTreeSet<String> = statuses(&watch)
        .into_iter()
        .filter(|s| s.unix_ms >= after)
        .map(|s| s.robot)
        .collect();
    for r in fleet.iter().chain([&"remote".to_string()]) {
        assert!(now_held.contains(r), "{r} was not taken over: {now_held:?}");
    }
    let _ = mover.child.child().kill();
    drop(b);
    drop(router);

    // 6. One owner at a time.
    assert_one_owner_at_a_time(&statuses(&watch));
}

/// The robot host's side of step 2: bad input over zenoh, answered with the codes iceoryx2 gives. Run by the test
/// above inside the robot host's namespace (it does nothing elsewhere).
#[test]
#[ignore = "run by a_fleet_of_two_daemons_serves_remote_robots_and_survives_a_sigkill"]
fn robot_host_bad_input() {
    let Ok(connect) = std::env::var(HELPER_ENV) else {
        return;
    };
    let options = ZenohOptions {
        connect: vec![connect],
        prefix: PREFIX.into(),
        encoding: PointEncoding::F32,
        lz4: false,
    };
    let code = |bytes: &[u8]| {
        from_bytes::<mcl_dlf_proto::ControlResponse>(bytes)
            .unwrap()
            .error
    };

    // Control requests: a wrong version, a truncated one, one for a robot nobody knows.
    let mut c = Client::connect_zenoh("bad", &options).unwrap();
    let mut req = ControlRequest::new(RequestKind::Status, *c.robot(), 7);
    req.protocol_version = PROTOCOL_VERSION + 1;
    let answer = c.request_bytes(to_bytes(&req).to_vec()).unwrap();
    assert_eq!(code(&answer), ErrorCode::ProtocolVersionMismatch as u32);
    let req = ControlRequest::new(RequestKind::Status, *c.robot(), 8);
    let answer = c.request_bytes(to_bytes(&req)[..20].to_vec()).unwrap();
    assert_eq!(code(&answer), ErrorCode::MalformedMessage as u32);
    let mut ghost = Client::connect_zenoh("ghost", &options).unwrap();
    match ghost.status() {
        Err(ClientError::Refused { code, .. }) => assert_eq!(code, Some(ErrorCode::UnknownRobot)),
        other => panic!("a status for an unknown robot: {other:?}"),
    }

    // Scans of a registered robot: a wrong version, a truncated payload; odometry with a wrong token.
    c.register().unwrap();
    c.open_ports().unwrap();
    c.publish_odometry(1_000_000_000, &WirePose::IDENTITY)
        .unwrap();
    let id: RobotId = *c.robot();
    let mut header = ScanHeader {
        header: Header::new(id, 1, 1_000_000_000).with_token(c.session_token()),
        sensor_pose: WirePose::IDENTITY,
    };
    let points: Vec<LidarPoint> = (0..500)
        .map(|i| {
            let a = i as f32 * 0.01;
            LidarPoint {
                x: 10.0 * a.cos(),
                y: 10.0 * a.sin(),
                z: 0.5,
                intensity: 1.0,
            }
        })
        .collect();
    let body = mcl_dlf_proto::encode_points(&points, PointEncoding::F32, false).unwrap();
    let scan = |h: &ScanHeader| [to_bytes(h), &body[..]].concat();
    header.header.protocol_version = PROTOCOL_VERSION + 1;
    c.publish_scan_bytes(scan(&header)).unwrap();
    common::expect_rejection(&mut c, ErrorCode::ProtocolVersionMismatch);
    header.header.protocol_version = PROTOCOL_VERSION;
    header.header.seq = 2;
    let whole = scan(&header);
    c.publish_scan_bytes(whole[..whole.len() - 100].to_vec())
        .unwrap();
    common::expect_rejection(&mut c, ErrorCode::MalformedMessage);
    let mut intruder = Client::connect_zenoh("bad", &options).unwrap();
    intruder.open_ports().unwrap();
    intruder
        .publish_odometry(1_100_000_000, &WirePose::IDENTITY)
        .unwrap();
    common::expect_rejection(&mut c, ErrorCode::WrongSessionToken);
    c.unregister().unwrap();
}
