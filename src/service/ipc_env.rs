//! The iceoryx2 environment of our processes, in our own words:
//! - [`install_logger`]: iceoryx2's log messages go through `tracing` (so the log has colour codes only when
//!   stderr is a terminal), and its "No config file was loaded" warning, which reads as if `--config` were
//!   ignored, is replaced by [`IpcConfig`]'s line naming the iceoryx2 config in use;
//! - [`IpcConfig::resolve`]: iceoryx2's config with the resource folder that our config or a client's
//!   environment names (`mcl_dlf_proto::ipc_config`);
//! - [`root_problem`]: why a node cannot be created when iceoryx2's folder belongs to another user.
//!
//! Nothing here opens a port or a service.

use std::path::{Path, PathBuf};

/// Forwards iceoryx2's messages to `tracing` (target `iceoryx2`), one level lower than iceoryx2's own (its
/// `info` is our `debug`), without the default-config warning.
struct TracingLog;

impl iceoryx2_log::Log for TracingLog {
    fn log(
        &self,
        level: iceoryx2_log::LogLevel,
        origin: std::fmt::Arguments,
        message: std::fmt::Arguments,
    ) {
        use iceoryx2_log::LogLevel::*;
        let message = message.to_string();
        if message.starts_with("No config file was loaded") {
            return;
        }
        match level {
            Fatal | Error => tracing::error!(target: "iceoryx2", "{origin}: {message}"),
            Warn => tracing::warn!(target: "iceoryx2", "{origin}: {message}"),
            Info => tracing::debug!(target: "iceoryx2", "{origin}: {message}"),
            Debug | Trace => tracing::trace!(target: "iceoryx2", "{origin}: {message}"),
        }
    }
}

/// Routes iceoryx2's log through `tracing`; call once, before the first iceoryx2 call (a later call, or one after
/// iceoryx2 logged, keeps iceoryx2's console logger).
pub fn install_logger() {
    static LOGGER: TracingLog = TracingLog;
    let _ = iceoryx2_log::set_logger(&LOGGER);
}

/// The iceoryx2 configuration in use: the file iceoryx2 loaded (the first of its search list that exists), or
/// none (built-in defaults), and the root folder of its resources with the key that named it, if ours did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IpcConfig {
    /// The config file, when one of [`IpcConfig::search_list`] exists.
    pub file: Option<PathBuf>,
    /// Where iceoryx2 keeps its nodes, services and shared memory descriptors.
    pub root: PathBuf,
    /// What named [`IpcConfig::root`] when it is not iceoryx2's own config: `ipc.root_path` (the daemon) or
    /// `MCL_DLF_IPC_ROOT` (a client); with the prefix of its shared-memory objects.
    pub named_by: Option<(&'static str, String)>,
}

impl IpcConfig {
    /// iceoryx2's search list: `config/iceoryx2.toml` under the working directory, the user's
    /// `~/.config/iceoryx2/iceoryx2.toml`, then `/etc/iceoryx2/iceoryx2.toml`.
    pub fn search_list() -> Vec<PathBuf> {
        let mut v = vec![PathBuf::from("config/iceoryx2.toml")];
        if let Some(home) = std::env::var_os("HOME") {
            v.push(Path::new(&home).join(".config/iceoryx2/iceoryx2.toml"));
        }
        v.push(PathBuf::from("/etc/iceoryx2/iceoryx2.toml"));
        v
    }

    /// iceoryx2's global config (loaded once, quietly) with the resource folder `root` where one is named (by
    /// `key`), and what it is in words.
    pub fn resolve(
        root: Option<&str>,
        key: &'static str,
    ) -> Result<(IpcConfig, iceoryx2::config::Config), mcl_dlf_proto::IpcRootError> {
        install_logger();
        let config = mcl_dlf_proto::ipc_config(iceoryx2::config::Config::global_config(), root)?;
        let named = root.is_some_and(|r| !r.is_empty());
        let env = IpcConfig {
            file: Self::search_list().into_iter().find(|p| p.is_file()),
            root: PathBuf::from(config.global.root_path().to_string()),
            named_by: named.then(|| (key, config.global.prefix.to_string())),
        };
        Ok((env, config))
    }

    /// A client's: the folder `MCL_DLF_IPC_ROOT` names, or iceoryx2's own config.
    pub fn for_client() -> Result<IpcConfig, mcl_dlf_proto::IpcRootError> {
        let root = std::env::var(mcl_dlf_proto::IPC_ROOT_ENV).ok();
        Ok(Self::resolve(root.as_deref(), mcl_dlf_proto::IPC_ROOT_ENV)?.0)
    }
}

impl std::fmt::Display for IpcConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.file {
            Some(p) => write!(f, "iceoryx2 config {}", p.display())?,
            None => write!(
                f,
                "iceoryx2 config: its built-in defaults (none of {} exists; mcl-dlf's own --config is separate)",
                Self::search_list()
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            )?,
        }
        write!(f, "; resources under {}", self.root.display())?;
        if let Some((key, prefix)) = &self.named_by {
            write!(f, " (named by {key}; shared memory /dev/shm/{prefix}*)")?;
        }
        Ok(())
    }
}

/// iceoryx2's resource folder is there but this process may not write into it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "iceoryx2 cannot create its node: its folder {} belongs to {owner} (uid {owner_uid}, mode {mode:04o}) and this \
     process runs as uid {uid}, which may not write there. Remove the folder while no iceoryx2 process runs \
     (`sudo rm -rf {}`), run as {owner}, or give this user another root in an iceoryx2 config \
     ([global] root-path in ~/.config/iceoryx2/iceoryx2.toml)",
    path.display(),
    path.display()
)]
pub struct RootProblem {
    /// The folder.
    pub path: PathBuf,
    /// Its owner's name (the uid when the name is unknown).
    pub owner: String,
    /// Its owner's uid.
    pub owner_uid: u32,
    /// Its permission bits.
    pub mode: u32,
    /// This process's effective uid.
    pub uid: u32,
}

/// The user name of `uid` from `/etc/passwd` (the number when it is not listed).
fn user_name(uid: u32) -> String {
    std::fs::read_to_string("/etc/passwd")
        .ok()
        .and_then(|t| {
            t.lines().find_map(|l| {
                let mut f = l.split(':');
                let name = f.next()?;
                let id: u32 = f.nth(1)?.parse().ok()?;
                (id == uid).then(|| name.to_string())
            })
        })
        .unwrap_or_else(|| uid.to_string())
}

/// Why iceoryx2 cannot use `root`: it exists but this process may not write and enter it. `None` when it can
/// (or when `root` does not exist yet: iceoryx2 creates it).
pub fn root_problem(root: &Path) -> Option<RootProblem> {
    use std::os::unix::ffi::OsStrExt;
    use std::os::unix::fs::MetadataExt;
    let meta = std::fs::metadata(root).ok()?;
    let c = std::ffi::CString::new(root.as_os_str().as_bytes()).ok()?;
    // SAFETY: `c` is a valid NUL-terminated path; access(2) only reads it.
    let ok = unsafe { libc::access(c.as_ptr(), libc::W_OK | libc::X_OK) } == 0;
    if ok {
        return None;
    }
    // SAFETY: geteuid(2) has no preconditions and cannot fail.
    let uid = unsafe { libc::geteuid() };
    Some(RootProblem {
        path: root.to_path_buf(),
        owner: user_name(meta.uid()),
        owner_uid: meta.uid(),
        mode: meta.mode() & 0o7777,
        uid,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    #[test]
    fn a_folder_we_may_not_write_is_explained_with_owner_and_mode() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(root_problem(dir.path()), None);
        assert_eq!(root_problem(&dir.path().join("not-yet")), None);
        // SAFETY: geteuid(2) has no preconditions.
        if unsafe { libc::geteuid() } == 0 {
            return; // root may write anywhere: the refusal cannot be staged
        }
        let locked = dir.path().join("iceoryx2");
        std::fs::create_dir(&locked).unwrap();
        std::fs::set_permissions(&locked, std::fs::Permissions::from_mode(0o550)).unwrap();
        let p = root_problem(&locked).expect("a read-only folder is a problem");
        assert_eq!(p.mode, 0o550);
        let text = p.to_string();
        assert!(
            text.contains("mode 0550") && text.contains("rm -rf"),
            "{text}"
        );
    }

    #[test]
    fn the_config_line_names_the_search_list_or_the_file() {
        let c = IpcConfig {
            file: None,
            root: PathBuf::from("/tmp/iceoryx2/"),
            named_by: None,
        };
        let t = c.to_string();
        assert!(t.contains("built-in defaults") && t.contains("/etc/iceoryx2/iceoryx2.toml"));
        assert!(t.ends_with("resources under /tmp/iceoryx2/"), "{t}");
        let c = IpcConfig {
            file: Some(PathBuf::from("/etc/iceoryx2/iceoryx2.toml")),
            root: PathBuf::from("/x"),
            named_by: None,
        };
        assert_eq!(
            c.to_string(),
            "iceoryx2 config /etc/iceoryx2/iceoryx2.toml; resources under /x"
        );
        let (c, raw) = IpcConfig::resolve(Some("/run/mcl-dlf/iceoryx2"), "ipc.root_path").unwrap();
        assert_eq!(raw.global.root_path().to_string(), "/run/mcl-dlf/iceoryx2/");
        assert!(
            c.to_string().ends_with(&format!(
                "resources under /run/mcl-dlf/iceoryx2/ (named by ipc.root_path; shared memory /dev/shm/{}*)",
                mcl_dlf_proto::shm_prefix("/run/mcl-dlf/iceoryx2/")
            )),
            "{c}"
        );
    }
}
