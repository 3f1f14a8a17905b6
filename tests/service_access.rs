//! Access control between local users: `mcl-dlf serve` on a tiny simulated world with a registered robot that
//! streams odometry, then a client process run as another, unprivileged user (uid/gid 65534, `nobody`) tries to
//! reach the daemon and to read its shared memory. It must get neither: iceoryx2 creates every resource readable
//! and writable by its owner only. The same child process run as the daemon's own user connects and opens them,
//! so the refusal is about the user, not the child.
//!
//! Running a child as another user needs root (CI runs as root); elsewhere the test says so and does nothing.
//! Robot-against-robot access within one user (session tokens) is tested in `service_e2e`.

use mcl_dlf_client::Client;
use mcl_dlf_proto::WirePose;
use std::io::{BufRead, BufReader};
use std::os::unix::process::CommandExt;
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

mod common;

/// The unprivileged user and group the child runs as.
const NOBODY: u32 = 65534;
/// Set in the child's environment: [`child_tries_the_daemon`] runs only then.
const CHILD_ENV: &str = "MCL_DLF_ACCESS_CHILD";

/// What the child reports: whether it reached the control service, and how many of the iceoryx2 shared-memory
/// files (segments, service and node state; all but iceoryx2's node-id counter) it could open for reading.
#[derive(Debug, PartialEq)]
struct Reach {
    connected: bool,
    opened: usize,
    files: usize,
}

fn run_child(as_nobody: bool) -> (Reach, String) {
    let mut cmd = Command::new(std::env::current_exe().unwrap());
    cmd.args([
        "--exact",
        "child_tries_the_daemon",
        "--include-ignored",
        "--nocapture",
        "--test-threads",
        "1",
    ])
    .env(CHILD_ENV, "1")
    .stdout(Stdio::piped())
    .stderr(Stdio::piped());
    if as_nobody {
        // From root, std also drops the supplementary groups (setgroups(0)) before setuid.
        cmd.uid(NOBODY).gid(NOBODY);
    }
    let out = cmd.output().expect("the child runs");
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    let field = |key: &str| -> usize {
        text.lines()
            .find_map(|l| l.split_once(key).map(|(_, v)| v))
            .and_then(|v| v.trim().parse().ok())
            .unwrap_or_else(|| panic!("no {key:?} line from the child:\n{text}"))
    };
    let reach = Reach {
        connected: field("REACH connected=") == 1,
        opened: field("REACH opened="),
        files: field("REACH files="),
    };
    (reach, text)
}

#[test]
fn another_user_can_neither_reach_the_daemon_nor_read_its_shared_memory() {
    // SAFETY: geteuid has no preconditions and cannot fail.
    if unsafe { libc::geteuid() } != 0 {
        eprintln!("skipped: running a child as another user needs root");
        return;
    }
    let world = common::service_world();
    let work = tempfile::tempdir().unwrap();
    let mut daemon = common::ChildGuard::new(
        Command::new(env!("CARGO_BIN_EXE_mcl-dlf"))
            .arg("serve")
            .arg("--map")
            .arg(world.join("2025-01-15"))
            .arg("--state-dir")
            .arg(work.path().join("state"))
            .env("RUST_LOG", "info")
            .stderr(Stdio::piped())
            .spawn()
            .expect("daemon starts"),
    );
    let log = Arc::new(Mutex::new(Vec::<String>::new()));
    let sink = log.clone();
    let stderr = daemon.child().stderr.take().unwrap();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            sink.lock().unwrap().push(line);
        }
    });
    let t0 = Instant::now();
    while !log.lock().unwrap().iter().any(|l| l.contains("serving")) {
        assert!(
            daemon.child().try_wait().unwrap().is_none(),
            "{:?}",
            log.lock().unwrap()
        );
        assert!(t0.elapsed() < Duration::from_secs(300), "daemon not ready");
        std::thread::sleep(Duration::from_millis(100));
    }
    // A robot with live services: odometry in, poses out.
    let mut owner = Client::connect("r1").unwrap();
    owner.register().unwrap();
    owner
        .publish_odometry(1_000_000_000, &WirePose::IDENTITY)
        .unwrap();
    let t0 = Instant::now();
    while owner.receive_poses().unwrap().is_empty() {
        assert!(t0.elapsed() < Duration::from_secs(10), "no pose for r1");
        std::thread::sleep(Duration::from_millis(10));
    }

    let (same_user, text) = run_child(false);
    assert!(
        same_user.connected,
        "the daemon's own user connects:\n{text}"
    );
    assert!(
        same_user.files > 0 && same_user.opened == same_user.files,
        "{same_user:?}\n{text}"
    );
    let (other_user, text) = run_child(true);
    assert_eq!(
        other_user,
        Reach {
            connected: false,
            opened: 0,
            files: other_user.files,
        },
        "{text}"
    );
    assert!(other_user.files > 0, "{text}");
    // The daemon served on, and r1 too.
    assert!(daemon.child().try_wait().unwrap().is_none());
    owner
        .publish_odometry(1_100_000_000, &WirePose::IDENTITY)
        .unwrap();
    let t0 = Instant::now();
    while owner.receive_poses().unwrap().is_empty() {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "no pose for r1 afterwards"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// The child: tries the control service and every iceoryx2 shared-memory file, and prints what it reached.
#[test]
#[ignore = "the child process of another_user_can_neither_reach_the_daemon_nor_read_its_shared_memory"]
fn child_tries_the_daemon() {
    if std::env::var_os(CHILD_ENV).is_none() {
        return;
    }
    let connected = match Client::connect("intruder") {
        Ok(mut c) => c.status_all().is_ok(),
        Err(e) => {
            println!("connect refused: {e}");
            false
        }
    };
    let (mut files, mut opened) = (0, 0);
    for entry in std::fs::read_dir("/dev/shm").unwrap().map_while(Result::ok) {
        let name = entry.file_name().to_string_lossy().into_owned();
        // iceoryx2's 16-byte node-id counter is shared by every user's nodes by design (mode 0666); it holds
        // no robot data.
        if !name.starts_with("iox2_") || name.ends_with(".global_mgmt") {
            continue;
        }
        match std::fs::File::open(entry.path()) {
            Ok(_) => (files, opened) = (files + 1, opened + 1),
            Err(e) if e.kind() == std::io::ErrorKind::PermissionDenied => files += 1,
            // Removed since the listing (a port closed): neither opened nor refused.
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => panic!("{}: {e}", entry.path().display()),
        }
    }
    println!("REACH connected={}", u8::from(connected));
    println!("REACH opened={opened}");
    println!("REACH files={files}");
}
