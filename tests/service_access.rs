//! Access control between local users: `mcl-dlf serve` on a tiny simulated world with a registered robot that
//! streams odometry, then a client process run as another, unprivileged user (uid/gid 65534, `nobody`) tries to
//! reach the daemon and to read its shared memory. It must get neither: iceoryx2 creates every resource readable
//! and writable by its owner only. The same child process run as the daemon's own user connects and opens them,
//! so the refusal is about the user, not the child.
//!
//! A second test puts the daemon's resources in the folder its config names (`[ipc] root_path`), as the systemd
//! unit does: clients naming that folder are served, and no other.
//!
//! Running a child as another user needs root (CI runs as root); elsewhere those parts say so and do nothing.
//! Robot-against-robot access within one user (session tokens) is tested in `service_e2e`.

use mcl_dlf_client::Client;
use mcl_dlf_proto::{IPC_ROOT_ENV, WirePose};
use std::io::{BufRead, BufReader};
use std::os::unix::process::CommandExt;
use std::path::Path;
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

/// Runs [`child_tries_the_daemon`] as this user or as `nobody`, with `MCL_DLF_IPC_ROOT` set to `root` where given.
fn run_child(as_nobody: bool, root: Option<&Path>) -> (Reach, String) {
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
    .env_remove(IPC_ROOT_ENV)
    .stdout(Stdio::piped())
    .stderr(Stdio::piped());
    if let Some(root) = root {
        cmd.env(IPC_ROOT_ENV, root);
    }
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

/// `mcl-dlf serve` on the tiny world's map drive, with `config` where given, once it says it is serving; its
/// stderr lines are collected.
fn serve(work: &Path, config: Option<&Path>) -> (common::ChildGuard, Arc<Mutex<Vec<String>>>) {
    let world = common::service_world();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_mcl-dlf"));
    cmd.arg("serve")
        .arg("--map")
        .arg(world.join("2025-01-15"))
        .arg("--state-dir")
        .arg(work.join("state"))
        .env("RUST_LOG", "info")
        .env_remove(IPC_ROOT_ENV)
        .stderr(Stdio::piped());
    if let Some(config) = config {
        cmd.arg("--config").arg(config);
    }
    let mut daemon = common::ChildGuard::new(cmd.spawn().expect("daemon starts"));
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
    (daemon, log)
}

/// Publishes one odometry message for `client`'s robot and waits for the pose it brings back.
fn odometry_brings_a_pose(client: &mut Client, stamp_ns: i64) {
    client
        .publish_odometry(stamp_ns, &WirePose::IDENTITY)
        .unwrap();
    let t0 = Instant::now();
    while client.receive_poses().unwrap().is_empty() {
        assert!(t0.elapsed() < Duration::from_secs(10), "no pose");
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// The other user's child reached nothing, though there were files to try; this user's child reached them all.
fn only_the_daemons_user_reaches_it(root: Option<&Path>) {
    let (same_user, text) = run_child(false, root);
    assert!(
        same_user.connected,
        "the daemon's own user connects:\n{text}"
    );
    assert!(
        same_user.files > 0 && same_user.opened == same_user.files,
        "{same_user:?}\n{text}"
    );
    let (other_user, text) = run_child(true, root);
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
}

fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() == 0 }
}

#[test]
fn another_user_can_neither_reach_the_daemon_nor_read_its_shared_memory() {
    if !is_root() {
        eprintln!("skipped: running a child as another user needs root");
        return;
    }
    let work = tempfile::tempdir().unwrap();
    let (mut daemon, _log) = serve(work.path(), None);
    // A robot with live services: odometry in, poses out.
    let mut owner = Client::connect_at("r1", None).unwrap();
    owner.register().unwrap();
    odometry_brings_a_pose(&mut owner, 1_000_000_000);
    only_the_daemons_user_reaches_it(None);
    // The daemon served on, and r1 too.
    assert!(daemon.child().try_wait().unwrap().is_none());
    odometry_brings_a_pose(&mut owner, 1_100_000_000);
}

/// The deployment of `config/systemd/mcl-dlf.service`: the daemon's iceoryx2 resources in a folder our config
/// names (`[ipc] root_path`) inside a runtime directory of mode 0750, its shared memory under that folder's own
/// prefix. A client naming the folder (argument or `MCL_DLF_IPC_ROOT`) is served; one naming another folder is
/// told the daemon is not there, with the folder it looked in; as root, another user's child is refused too.
#[test]
fn a_daemon_in_the_folder_its_config_names_is_reached_through_that_folder_only() {
    use std::os::unix::fs::PermissionsExt;
    let work = tempfile::tempdir().unwrap();
    let runtime = work.path().join("run");
    std::fs::create_dir(&runtime).unwrap();
    std::fs::set_permissions(&runtime, std::fs::Permissions::from_mode(0o750)).unwrap();
    let root = runtime.join("iceoryx2");
    let config = work.path().join("mcl-dlf.toml");
    std::fs::write(
        &config,
        format!("[ipc]\nroot_path = \"{}\"\n", root.display()),
    )
    .unwrap();
    let (mut daemon, log) = serve(work.path(), Some(&config));
    let normalized = mcl_dlf_proto::normalized_root(root.to_str().unwrap()).unwrap();
    let prefix = mcl_dlf_proto::shm_prefix(&normalized);
    assert!(
        log.lock().unwrap().iter().any(|l| l.contains(&format!(
            "resources under {normalized} (named by ipc.root_path; shared memory /dev/shm/{prefix}*)"
        ))),
        "{:?}",
        log.lock().unwrap()
    );

    let mut owner = Client::connect_at("r1", root.to_str()).unwrap();
    owner.register().unwrap();
    odometry_brings_a_pose(&mut owner, 1_000_000_000);
    assert!(root.join("nodes").is_dir() && root.join("services").is_dir());
    let segments = std::fs::read_dir("/dev/shm")
        .unwrap()
        .map_while(Result::ok)
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
        .count();
    assert!(segments > 0, "no /dev/shm/{prefix}* segment");

    let elsewhere = work.path().join("elsewhere");
    match Client::connect_at("r2", elsewhere.to_str()) {
        Err(mcl_dlf_client::ClientError::DaemonUnreachable(why)) => {
            assert!(why.contains(&format!("{}/", elsewhere.display())), "{why}")
        }
        Err(e) => panic!("another folder: {e}"),
        Ok(_) => panic!("a client in another folder reached the daemon"),
    }
    match Client::connect_at("r2", Some("relative/folder")) {
        Err(mcl_dlf_client::ClientError::IpcRoot(e)) => {
            assert!(e.to_string().contains("not an absolute path"), "{e}")
        }
        Err(e) => panic!("a relative folder: {e}"),
        Ok(_) => panic!("a relative folder was accepted"),
    }
    if is_root() {
        only_the_daemons_user_reaches_it(Some(&root));
    }
    assert!(daemon.child().try_wait().unwrap().is_none());
    odometry_brings_a_pose(&mut owner, 1_100_000_000);
}

/// The child: tries the control service and every iceoryx2 shared-memory file, and prints what it reached.
#[test]
#[ignore = "the child process of another_user_can_neither_reach_the_daemon_nor_read_its_shared_memory"]
fn child_tries_the_daemon() {
    if std::env::var_os(CHILD_ENV).is_none() {
        return;
    }
    // The shared-memory objects of the daemon's folder: its own prefix when MCL_DLF_IPC_ROOT names one.
    let prefix = match std::env::var(IPC_ROOT_ENV) {
        Ok(root) => mcl_dlf_proto::shm_prefix(&mcl_dlf_proto::normalized_root(&root).unwrap()),
        Err(_) => "iox2_".to_string(),
    };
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
        if !name.starts_with(&prefix) || name.ends_with(".global_mgmt") {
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
