//! The daemon as a process: the tokio control plane around the IPC thread. [`serve`] loads the configuration and
//! the map (a bad map fails here, before any IPC resource or file is created), starts the `Daemon`, and runs a
//! small current-thread tokio runtime on its own thread for
//! - signals: SIGTERM / SIGINT → `STOPPING=1`, the IPC loop stops, running updates drain, each robot's last pose
//!   is written to the state file, exit; SIGHUP → the configuration file and the map are read again off the IPC
//!   thread and handed over (robots keep running; a failed reload keeps the old ones);
//! - systemd notifications (`SdNotify`): `READY=1`, `STATUS=` every few seconds, `WATCHDOG=1` only while the
//!   IPC loop's heartbeat is fresh, `RELOADING=1`, `STOPPING=1`;
//! - the optional Prometheus endpoint (`super::metrics`) on a loopback address.
//!
//! The IPC thread never waits on this runtime and this runtime never touches IPC ports: they meet in the
//! `ControlHandle`. This module must not localize or read client input.

use super::ServiceError;
use super::config::ServiceConfig;
use super::daemon::Daemon;
pub use super::handle::RunExit;
use super::handle::{ControlHandle, Reload};
use super::notify::SdNotify;
use super::shared_map::load_map_and_descriptor;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::signal::unix::{Signal, SignalKind, signal};

/// Command-line values that override the configuration file (kept for reloads).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Overrides {
    /// `--map`.
    pub map: Option<PathBuf>,
    /// `--weights`.
    pub weights: Option<PathBuf>,
    /// `--state-dir`.
    pub state_dir: Option<PathBuf>,
}

impl Overrides {
    /// Reads the configuration file (defaults without one) and applies the overrides.
    pub fn load(
        &self,
        config_file: Option<&std::path::Path>,
    ) -> Result<ServiceConfig, ServiceError> {
        let mut config = ServiceConfig::load(config_file)?;
        if let Some(m) = &self.map {
            config.map.path = Some(m.clone());
        }
        if let Some(w) = &self.weights {
            config.weights = Some(w.clone());
        }
        if let Some(s) = &self.state_dir {
            config.state_dir = s.clone();
        }
        config.validate().map_err(|source| ServiceError::Config {
            path: config_file.map_or_else(|| "(defaults and flags)".into(), PathBuf::from),
            source,
        })?;
        Ok(config)
    }
}

/// The IPC loop counts as alive while its heartbeat is younger than this many housekeeping ticks (plus slack).
const HEARTBEAT_TICKS: f64 = 3.0;
/// Interval of `STATUS=` updates.
const STATUS_INTERVAL: Duration = Duration::from_secs(5);

fn runtime_err(e: std::io::Error) -> ServiceError {
    ServiceError::Ipc {
        what: "starting the control plane".into(),
        reason: e.to_string(),
    }
}

struct Plane {
    control: Arc<ControlHandle>,
    notify: Arc<SdNotify>,
    config_file: Option<PathBuf>,
    overrides: Overrides,
    heartbeat_limit: Duration,
    sigterm: Signal,
    sigint: Signal,
    sighup: Signal,
    metrics: Option<tokio::net::TcpListener>,
    shutdown: Arc<tokio::sync::Notify>,
}

/// Runs the daemon until SIGTERM or SIGINT; returns how it ended after the state file was written.
pub fn serve(config_file: Option<PathBuf>, overrides: Overrides) -> Result<RunExit, ServiceError> {
    let config = overrides.load(config_file.as_deref())?;
    super::state::check_state_dir(&config.state_dir)?;
    match super::limits::bound_arenas(config.ipc.allocator_arenas) {
        super::limits::ArenaBound::Set(n) => tracing::info!("at most {n} allocator arenas"),
        super::limits::ArenaBound::FromEnvironment => {
            tracing::info!("allocator arenas as MALLOC_ARENA_MAX says")
        }
        super::limits::ArenaBound::Default => {}
        super::limits::ArenaBound::Unavailable => tracing::warn!(
            "ipc.allocator_arenas = {} could not be set (not glibc?): the allocator's default applies",
            config.ipc.allocator_arenas
        ),
    }
    let metrics_addr = config
        .metrics
        .address()
        .map_err(|reason| ServiceError::Config {
            path: config_file
                .clone()
                .unwrap_or_else(|| "(defaults and flags)".into()),
            source: super::config::ConfigError::Invalid {
                key: "metrics.listen".into(),
                reason,
            },
        })?;
    let heartbeat_limit =
        Duration::from_secs_f64(config.ipc.housekeeping_s * HEARTBEAT_TICKS + 0.5);
    let drain_timeout = Duration::from_secs_f64(config.resume.drain_timeout_s);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(runtime_err)?;
    // Signal handlers go in before the map loads and the IPC services exist, so a signal never meets the default
    // action (one that arrives while loading is handled as soon as the daemon runs).
    let (sigterm, sigint, sighup, metrics) = plane_inputs(&rt, metrics_addr)?;
    let t0 = std::time::Instant::now();
    let map = load_map_and_descriptor(&config)?;
    tracing::info!(
        nodes = map.nodes.len(),
        map = map.map_id.as_str(),
        weights = map.weights_id.as_str(),
        "map loaded in {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    let created = super::state::prepare_state_dir(&config.state_dir)?;
    tracing::info!(
        "state directory {}{}",
        config.state_dir.display(),
        if created { " (created)" } else { "" }
    );
    let mut daemon = Daemon::new(config, map)?;
    let control = daemon.control();
    let notify = Arc::new(SdNotify::from_env());
    let shutdown = Arc::new(tokio::sync::Notify::new());
    let plane = Plane {
        control: control.clone(),
        notify: notify.clone(),
        config_file,
        overrides,
        heartbeat_limit,
        sigterm,
        sigint,
        sighup,
        metrics,
        shutdown: shutdown.clone(),
    };
    let plane_thread = std::thread::Builder::new()
        .name("mcl-dlf-control".into())
        .spawn(move || rt.block_on(plane.run()))
        .map_err(runtime_err)?;
    notify.ready(&control.summary());
    let exit = daemon.run();
    notify.stopping("stopping: draining updates and saving robot poses");
    let saved = finish_updates_and_save(&daemon, drain_timeout);
    shutdown.notify_one();
    if plane_thread.join().is_err() {
        tracing::error!("the control-plane thread panicked");
    }
    let exit = exit?;
    let path = saved?;
    tracing::info!(
        robots = daemon.robot_ids().len(),
        "robot poses saved to {}",
        path.display()
    );
    Ok(exit)
}

/// The control plane's inputs, made inside `rt`: SIGTERM, SIGINT and SIGHUP handlers and the metrics socket.
fn plane_inputs(
    rt: &tokio::runtime::Runtime,
    metrics_addr: Option<std::net::SocketAddr>,
) -> Result<(Signal, Signal, Signal, Option<tokio::net::TcpListener>), ServiceError> {
    let _guard = rt.enter();
    let sig = |k| signal(k).map_err(runtime_err);
    let listener =
        match metrics_addr {
            Some(a) => Some(rt.block_on(tokio::net::TcpListener::bind(a)).map_err(|e| {
                ServiceError::Io {
                    path: format!("metrics.listen {a}").into(),
                    source: e,
                }
            })?),
            None => None,
        };
    Ok((
        sig(SignalKind::terminate())?,
        sig(SignalKind::interrupt())?,
        sig(SignalKind::hangup())?,
        listener,
    ))
}

/// After the loop: waits (up to `drain_timeout`) for the updates in flight, then writes the state file.
fn finish_updates_and_save(
    daemon: &Daemon,
    drain_timeout: Duration,
) -> Result<PathBuf, ServiceError> {
    if !daemon.drain_workers(drain_timeout) {
        tracing::warn!(
            "updates still running after {:.1} s; saving the poses published so far",
            drain_timeout.as_secs_f64()
        );
    }
    daemon.save_state()
}

impl Plane {
    async fn run(mut self) {
        let watchdog = self.notify.watchdog_interval();
        if let Some(w) = watchdog
            && w < self.heartbeat_limit
        {
            tracing::warn!(
                "WatchdogSec ({:.1} s) is shorter than the heartbeat limit ({:.1} s): raise it or lower \
                 ipc.housekeeping_s",
                w.as_secs_f64(),
                self.heartbeat_limit.as_secs_f64()
            );
        }
        let mut wd_tick =
            tokio::time::interval(watchdog.map_or(Duration::from_secs(3600), |w| w / 2));
        let mut status_tick = tokio::time::interval(STATUS_INTERVAL);
        if let Some(listener) = self.metrics.take() {
            tracing::info!(
                "metrics on http://{}/metrics",
                listener
                    .local_addr()
                    .map_or_else(|_| "?".to_string(), |a| a.to_string())
            );
            tokio::spawn(serve_metrics(listener, self.control.clone()));
        }
        let mut last_status = String::new();
        let mut watchdog_stalled = false;
        loop {
            tokio::select! {
                _ = self.shutdown.notified() => break,
                _ = self.sigterm.recv() => self.stop("SIGTERM", RunExit::Terminated),
                _ = self.sigint.recv() => self.stop("SIGINT", RunExit::Interrupted),
                _ = self.sighup.recv() => self.reload(),
                _ = wd_tick.tick(), if watchdog.is_some() => {
                    let age = self.control.heartbeat_age();
                    if age <= self.heartbeat_limit {
                        self.notify.watchdog();
                        watchdog_stalled = false;
                    } else if !watchdog_stalled {
                        watchdog_stalled = true;
                        tracing::error!(
                            "IPC loop silent for {:.1} s: withholding the watchdog keep-alive",
                            age.as_secs_f64()
                        );
                    }
                }
                _ = status_tick.tick() => {
                    let s = self.control.summary();
                    if s != last_status && self.control.stop_requested().is_none() {
                        self.notify.status(&s);
                        last_status = s;
                    }
                }
            }
        }
    }

    fn stop(&self, signal: &str, exit: RunExit) {
        if self.control.stop_requested().is_some() {
            tracing::info!("{signal} again: already stopping");
            return;
        }
        tracing::info!("{signal}: stopping");
        self.notify.stopping(&format!(
            "stopping on {signal}: draining and saving robot poses"
        ));
        self.control.request_stop(exit);
    }

    /// Reads the configuration file and the map again on a blocking thread, then hands them to the IPC thread.
    fn reload(&self) {
        tracing::info!("SIGHUP: reloading the configuration and the map");
        self.notify.reloading();
        let (file, overrides) = (self.config_file.clone(), self.overrides.clone());
        let (control, notify) = (self.control.clone(), self.notify.clone());
        tokio::spawn(async move {
            let loaded = tokio::task::spawn_blocking(move || {
                let config = overrides.load(file.as_deref())?;
                let map = load_map_and_descriptor(&config)?;
                Ok::<_, ServiceError>(Reload { config, map })
            })
            .await;
            match loaded {
                Ok(Ok(reload)) => {
                    tracing::info!(map = reload.map.map_id.as_str(), "reload loaded; applying");
                    control.request_reload(reload);
                    notify.send("READY=1");
                }
                Ok(Err(e)) => {
                    tracing::error!("reload failed, still serving the previous configuration: {e}");
                    let line = e.to_string().replace('\n', " ");
                    notify.send(&format!("READY=1\nSTATUS=reload failed: {line}"));
                }
                Err(e) => tracing::error!("reload task failed: {e}"),
            }
        });
    }
}

/// Answers `GET /metrics` on the listener until the runtime ends; one short-lived task per connection.
async fn serve_metrics(listener: tokio::net::TcpListener, control: Arc<ControlHandle>) {
    loop {
        let (mut sock, _) = match listener.accept().await {
            Ok(c) => c,
            Err(e) => {
                tracing::warn!("metrics endpoint: accept failed: {e}");
                tokio::time::sleep(Duration::from_millis(100)).await;
                continue;
            }
        };
        let control = control.clone();
        tokio::spawn(async move {
            let mut buf = vec![0u8; 4096];
            let mut len = 0;
            let read = tokio::time::timeout(Duration::from_secs(5), async {
                while len < buf.len() {
                    let n = sock.read(&mut buf[len..]).await?;
                    if n == 0 {
                        break;
                    }
                    len += n;
                    if buf[..len].windows(4).any(|w| w == b"\r\n\r\n") {
                        break;
                    }
                }
                Ok::<_, std::io::Error>(())
            })
            .await;
            if !matches!(read, Ok(Ok(()))) {
                return;
            }
            let head = String::from_utf8_lossy(&buf[..len]);
            let first = head.lines().next().unwrap_or("");
            let reply = super::metrics::http_response(first, || {
                control.metrics().render(&control.robots()).ok()
            });
            let _ = sock.write_all(reply.as_bytes()).await;
            let _ = sock.shutdown().await;
        });
    }
}
