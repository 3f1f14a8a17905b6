//! A folder for the world that all tests of one test binary share.
//!
//! The world lives in a `static`, and statics are never dropped, so a `TempDir` held there was never removed: every
//! run of the test suite left 200-420 MB in the system temp folder (73 of them had filled the disk). The folder is
//! instead named after this process under cargo's per-target temp folder, removed when the process exits, and
//! folders of earlier runs that died before exiting (killed, out of memory) are removed when the next run starts.

use std::fs;
use std::path::{Path, PathBuf};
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
