//! Helpers shared by the integration tests. Each test binary compiles this module and uses part of it.
//!
//! `shared_dir`: a folder for the world that all tests of one test binary share.
//! The world lives in a `static`, and statics are never dropped, so a `TempDir` held there was never removed: every
//! run of the test suite left 200-420 MB in the system temp folder (73 of them had filled the disk). The folder is
//! instead named after this process under cargo's per-target temp folder, removed when the process exits, and
//! folders of earlier runs that died before exiting (killed, out of memory) are removed when the next run starts.

#![allow(dead_code)]

use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::sync::OnceLock;

static AT_EXIT: OnceLock<PathBuf> = OnceLock::new();

extern "C" fn remove_shared_dir() {
    if let Some(dir) = AT_EXIT.get() {
        let _ = fs::remove_dir_all(dir);
    }
}

/// An empty folder `<target tmp>/<name>-<pid>`, removed at process exit. Call it once per test binary.
pub fn shared_dir(name: &str) -> PathBuf {
    let root = Path::new(env!("CARGO_TARGET_TMPDIR"));
    remove_stale(root, name);
    let dir = root.join(format!("{name}-{}", std::process::id()));
    let _ = fs::remove_dir_all(&dir);
    fs::create_dir_all(&dir).expect("create the shared test folder");
    AT_EXIT
        .set(dir.clone())
        .expect("shared_dir is called once per test binary");
    // SAFETY: the handler only reads a set-once static and ignores every error.
    unsafe { libc::atexit(remove_shared_dir) };
    dir
}

/// Removes `<name>-<pid>` folders whose process no longer runs.
fn remove_stale(root: &Path, name: &str) {
    let Ok(entries) = fs::read_dir(root) else {
        return;
    };
    let prefix = format!("{name}-");
    for entry in entries.flatten() {
        let file_name = entry.file_name();
        let Some(pid) = file_name
            .to_str()
            .and_then(|n| n.strip_prefix(&prefix))
            .and_then(|p| p.parse::<u32>().ok())
        else {
            continue;
        };
        if !Path::new(&format!("/proc/{pid}")).exists() {
            let _ = fs::remove_dir_all(entry.path());
        }
    }
}

/// The simulator's `tiny` world (seed 1) with a Scan Context map of its three mapping drives, in this binary's
/// [`shared_dir`].
pub struct TinyWorld {
    /// The dataset root.
    pub data: PathBuf,
    /// The map file.
    pub map: PathBuf,
}

/// The three mapping drives of the simulated worlds.
pub const MAPPING: [&str; 3] = ["2025-01-15", "2025-02-04", "2025-02-19"];

/// Generates the tiny world with scans `scan_spacing` metres apart and builds its Scan Context map.
pub fn tiny_scancontext_world(binary: &str, scan_spacing: f64) -> TinyWorld {
    use mcl_dlf::map::format::write_map;
    use mcl_dlf::sim::{self, SimOptions, WorldPreset};
    let dir = shared_dir(binary);
    let data = dir.join("tiny");
    let opts = SimOptions {
        scan_spacing,
        ..SimOptions::default()
    };
    sim::generate(WorldPreset::Tiny, 1, &opts, &data).unwrap();
    let map = dir.join("tiny.map.safetensors");
    write_map(&map, &scancontext_map(&data)).unwrap();
    TinyWorld { data, map }
}

/// The Scan Context map (default build options, no calibration) of the [`MAPPING`] drives under `data`.
pub fn scancontext_map(data: &Path) -> mcl_dlf::map::MapData {
    use mcl_dlf::map::builder::{BuildOptions, build_map};
    use mcl_dlf::map::descriptor::build_descriptor;
    use mcl_dlf::net::descriptor::DescriptorKind;
    let (d, id) = build_descriptor(DescriptorKind::Scancontext, None).unwrap();
    let sessions: Vec<String> = MAPPING.iter().map(|s| s.to_string()).collect();
    build_map(
        data,
        &sessions,
        d.as_ref(),
        &id,
        &BuildOptions::default(),
        &|| {},
    )
    .unwrap()
}

/// The tiny world of the service tests (seed 1, two drives, scans 1 m apart), generated once per target folder
/// and kept there: the daemon tests run the CLI on it and never write into it. The tests of one binary that ask
/// for it at once wait for the first to write it (test binaries run one after another).
pub fn service_world() -> PathBuf {
    static WRITING: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one_writer = WRITING.lock().unwrap_or_else(|e| e.into_inner());
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("service-e2e-tiny-s1");
    let marker = dir.join(".complete");
    if marker.is_file() {
        return dir;
    }
    let status = Command::new(env!("CARGO_BIN_EXE_mcl-dlf"))
        .args([
            "simulate", "--world", "tiny", "--seed", "1", "--drives", "2",
        ])
        .args(["--scan-spacing", "1", "--force", "--out"])
        .arg(&dir)
        .status()
        .expect("simulate runs");
    assert!(status.success(), "simulate failed");
    fs::write(&marker, "").unwrap();
    dir
}

/// The replay binary (a binary of this package).
pub fn replay_binary() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_mcl-dlf-replay"))
}

/// A child process killed when the test ends, whatever happens.
pub struct ChildGuard(Option<Child>);

impl ChildGuard {
    pub fn new(child: Child) -> Self {
        Self(Some(child))
    }

    pub fn child(&mut self) -> &mut Child {
        self.0.as_mut().expect("child still owned")
    }

    /// The child, no longer killed at drop.
    pub fn take(mut self) -> Child {
        self.0.take().expect("child still owned")
    }
}

impl Drop for ChildGuard {
    fn drop(&mut self) {
        if let Some(c) = self.0.as_mut() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Waits up to 10 s for a rejection estimate with `code` on `client`'s pose stream.
pub fn expect_rejection(client: &mut mcl_dlf_client::Client, code: mcl_dlf_proto::ErrorCode) {
    use mcl_dlf_proto::PoseSource;
    let t0 = std::time::Instant::now();
    while t0.elapsed() < std::time::Duration::from_secs(10) {
        for p in client.receive_poses().unwrap() {
            if p.source == PoseSource::Rejection as u32 && p.error == code as u32 {
                return;
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    panic!("no rejection with {code:?}");
}
