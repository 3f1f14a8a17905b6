//! The IPC thread's side of the control plane: a [`ControlHandle`] that the supervisor ([`super::supervisor`]) uses
//! to stop the loop, hand over a reload, watch its heartbeat and read a status line, and that the metrics endpoint
//! reads the robots from. Every method is short and non-blocking; a request wakes the IPC thread through the
//! wake-up event. This module must not touch robots' ports or localize.

use super::Svc;
use super::config::ServiceConfig;
use super::metrics::Metrics;
use super::registry::RobotView;
use super::robot::Robot;
use super::shared_map::SharedMap;
use iceoryx2::port::notifier::Notifier;
use std::sync::atomic::{AtomicU8, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// How the daemon's loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunExit {
    /// SIGTERM.
    Terminated,
    /// SIGINT.
    Interrupted,
    /// A stop was requested through the `ControlHandle` for another reason.
    Stopped,
}

impl RunExit {
    fn code(self) -> u8 {
        match self {
            RunExit::Terminated => 1,
            RunExit::Interrupted => 2,
            RunExit::Stopped => 3,
        }
    }

    fn from_code(c: u8) -> Option<Self> {
        match c {
            1 => Some(RunExit::Terminated),
            2 => Some(RunExit::Interrupted),
            3 => Some(RunExit::Stopped),
            _ => None,
        }
    }
}

/// A new configuration and map, loaded by the control plane, for the IPC thread to apply.
#[derive(Debug)]
pub struct Reload {
    /// The configuration.
    pub config: ServiceConfig,
    /// The map and descriptor it names.
    pub map: SharedMap,
}

/// The IPC thread's side of the control plane: requests in (stop, reload), liveness and a status line out.
/// Shared between threads; every method is short and non-blocking.
pub struct ControlHandle {
    stop: AtomicU8,
    started: Instant,
    heartbeat_ms: AtomicU64,
    reload: Mutex<Option<Reload>>,
    summary: Mutex<String>,
    robots: Arc<RobotView<Arc<Robot>>>,
    metrics: Metrics,
    waker: Notifier<Svc>,
}

impl std::fmt::Debug for ControlHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ControlHandle")
            .field("stop", &self.stop.load(Ordering::Relaxed))
            .field("heartbeat_age", &self.heartbeat_age())
            .finish()
    }
}

impl ControlHandle {
    /// A handle that wakes the IPC thread with `waker` and shows the robots of `robots`.
    pub(crate) fn new(waker: Notifier<Svc>, robots: Arc<RobotView<Arc<Robot>>>) -> Self {
        Self {
            stop: AtomicU8::new(0),
            started: Instant::now(),
            heartbeat_ms: AtomicU64::new(0),
            reload: Mutex::new(None),
            summary: Mutex::new(String::new()),
            robots,
            metrics: Metrics::default(),
            waker,
        }
    }

    fn wake(&self) {
        if let Err(e) = self.waker.notify() {
            tracing::warn!("waking the IPC thread failed: {e:?}");
        }
    }

    /// Asks the IPC loop to return `exit` at its next wake-up (caused at once).
    pub fn request_stop(&self, exit: RunExit) {
        let _ = self
            .stop
            .compare_exchange(0, exit.code(), Ordering::AcqRel, Ordering::Acquire);
        self.wake();
    }

    /// The stop requested so far, if any.
    pub fn stop_requested(&self) -> Option<RunExit> {
        RunExit::from_code(self.stop.load(Ordering::Acquire))
    }

    /// Hands a reloaded configuration and map to the IPC thread (a later one replaces one not yet applied).
    pub fn request_reload(&self, reload: Reload) {
        *self.reload.lock().unwrap_or_else(|e| e.into_inner()) = Some(reload);
        self.wake();
    }

    /// Time since the IPC loop last ran (it runs at least every housekeeping tick while alive).
    pub fn heartbeat_age(&self) -> Duration {
        let now = self.started.elapsed().as_millis() as u64;
        Duration::from_millis(now.saturating_sub(self.heartbeat_ms.load(Ordering::Relaxed)))
    }

    /// Records that the IPC loop is alive (every wake-up).
    pub(crate) fn beat(&self) {
        self.heartbeat_ms
            .store(self.started.elapsed().as_millis() as u64, Ordering::Relaxed);
    }

    /// A one-line summary of the robots (for systemd's STATUS), refreshed every housekeeping tick.
    pub fn summary(&self) -> String {
        self.summary
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    /// The live metrics (update-latency histograms).
    pub(crate) fn metrics(&self) -> &Metrics {
        &self.metrics
    }

    /// The robots being served (for the metrics endpoint).
    pub(crate) fn robots(&self) -> Vec<Arc<Robot>> {
        self.robots.snapshot()
    }

    /// The reload handed over and not applied yet, taken.
    pub(crate) fn take_reload(&self) -> Option<Reload> {
        self.reload.lock().unwrap_or_else(|e| e.into_inner()).take()
    }

    /// Replaces the status line.
    pub(crate) fn set_summary(&self, line: String) {
        *self.summary.lock().unwrap_or_else(|e| e.into_inner()) = line;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exit_codes_round_trip_and_zero_is_no_stop() {
        for e in [RunExit::Terminated, RunExit::Interrupted, RunExit::Stopped] {
            assert_eq!(RunExit::from_code(e.code()), Some(e));
        }
        assert_eq!(RunExit::from_code(0), None);
        assert_eq!(RunExit::from_code(9), None);
    }
}
