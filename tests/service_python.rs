//! The Python client (`clients/python`, on the PyPI iceoryx2 bindings) against the real daemon: the tiny world's
//! map drive served as a map file, 50 scans of the other drive dumped by `mcl-dlf-replay --dump`, and
//! `tests/python/test_service_client.py` (iceoryx2) and `tests/python/test_remote_client.py` (zenoh, PyPI
//! eclipse-zenoh, to the daemon's `[zenoh]` listener on the loopback) run by pytest in the venv of
//! `scripts/pyenv-client.sh` (pinned versions).
//! Skipped with a printed reason only when `python3` is absent. Wall time: about 25 s (plus the venv once).

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

mod common;

#[test]
fn the_python_client_localizes_a_robot_over_ipc_and_over_zenoh() {
    if Command::new("python3").arg("--version").output().is_err() {
        println!("SKIPPED: python3 is not installed");
        return;
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let venv = Command::new(root.join("scripts/pyenv-client.sh"))
        .output()
        .expect("pyenv-client.sh runs");
    assert!(
        venv.status.success(),
        "creating the client venv failed: {}",
        String::from_utf8_lossy(&venv.stderr)
    );
    let python = String::from_utf8(venv.stdout).unwrap().trim().to_string();

    let world = common::service_world();
    let work = tempfile::tempdir().unwrap();
    let map = work.path().join("tiny.map.safetensors");
    let built = Command::new(env!("CARGO_BIN_EXE_mcl-dlf"))
        .args(["map", "build", "--dataset"])
        .arg(&world)
        .args(["--sessions", "2025-01-15", "--spacing", "2", "--out"])
        .arg(&map)
        .output()
        .unwrap();
    assert!(
        built.status.success(),
        "{}",
        String::from_utf8_lossy(&built.stderr)
    );
    let dump = work.path().join("drive");
    let dumped = Command::new(common::replay_binary())
        .arg("--dataset")
        .arg(&world)
        .args([
            "--session",
            "2025-02-04",
            "--robot",
            "py1",
            "--max-scans",
            "50",
            "--dump",
        ])
        .arg("--out")
        .arg(&dump)
        .output()
        .unwrap();
    assert!(
        dumped.status.success(),
        "{}",
        String::from_utf8_lossy(&dumped.stderr)
    );

    // The daemon and the client meet in a folder of their own, named as the systemd unit names it: by
    // MCL_DLF_IPC_ROOT in both environments (the Python client derives the shared-memory prefix itself).
    let ipc_root = work.path().join("run/iceoryx2");
    let config = work.path().join("daemon.toml");
    // Also over zenoh, listening on a free port of the loopback (tests/python/test_remote_client.py).
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    std::fs::write(
        &config,
        format!(
            "workers = 2\n[ipc]\nhousekeeping_s = 0.5\n[zenoh]\nenabled = true\nlisten = [\"{endpoint}\"]\n\
             prefix = \"py-fleet\"\n"
        ),
    )
    .unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_mcl-dlf"))
        .arg("serve")
        .arg("--config")
        .arg(&config)
        .arg("--map")
        .arg(&map)
        .arg("--state-dir")
        .arg(work.path().join("state"))
        .env("RUST_LOG", "info")
        .env(mcl_dlf_proto::IPC_ROOT_ENV, &ipc_root)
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
        assert!(t0.elapsed() < Duration::from_secs(60), "daemon not ready");
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(
        log.lock().unwrap().iter().any(|l| l.contains(&format!(
            "resources under {}/ (named by MCL_DLF_IPC_ROOT",
            ipc_root.display()
        ))),
        "{:?}",
        log.lock().unwrap()
    );

    let out = Command::new(&python)
        .args(["-m", "pytest", "-q", "-p", "no:cacheprovider"])
        .arg(root.join("tests/python/test_service_client.py"))
        .arg(root.join("tests/python/test_remote_client.py"))
        .env("PYTHONPATH", root.join("clients/python"))
        .env("MCL_DLF_DUMP", &dump)
        .env("MCL_DLF_ZENOH", &endpoint)
        .env(mcl_dlf_proto::IPC_ROOT_ENV, &ipc_root)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    println!("{text}");
    assert!(
        out.status.success(),
        "pytest failed:\n{text}\n--- daemon log ---\n{}",
        log.lock().unwrap().join("\n")
    );
    assert!(text.contains("4 passed"), "{text}");
    assert!(daemon.child().try_wait().unwrap().is_none(), "daemon died");
}
