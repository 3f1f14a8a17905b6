//! The optional Prometheus endpoint (`[metrics] listen = "127.0.0.1:9464"`, off by default): per-robot update
//! latency histograms kept live, and counters read from the robots at each scrape, in the text exposition format
//! of the `prometheus-client` crate. Served by the control plane's tokio runtime on a loopback address only.
//!
//! This module formats and serves metrics; it must not change any robot's state.

use super::limits::{ScanBudget, resident_bytes};
use super::robot::Robot;
use crate::localizer::fine::CacheStats;
use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;
use std::sync::Arc;
use std::sync::atomic::Ordering;

/// Label set of per-robot metrics: `robot="<id>"`.
pub type RobotLabels = Vec<(String, String)>;

type HistogramFamily = Family<RobotLabels, Histogram, fn() -> Histogram>;
/// A counter's name, help text and how to read it from a robot.
type CounterSpec = (&'static str, &'static str, fn(&Robot) -> u64);

fn update_histogram() -> Histogram {
    // 1 ms … ~33 s, four buckets per doubling (each 19 % wide): a quantile read from it (interpolated in its
    // bucket) resolves changes of a few percent, which the soak run's growth bound needs.
    Histogram::new(exponential_buckets(0.001, 2f64.powf(0.25), 61))
}

/// The live metrics the robots write into.
#[derive(Debug, Clone)]
pub struct Metrics {
    update_latency: HistogramFamily,
    /// The memory that waiting scans share: the daemon reserves from it and sets its bound.
    scan_budget: Arc<ScanBudget>,
    /// The shared fine stage's cache counters at the last housekeeping tick (`None`: no fine stage).
    fine_cache: Arc<std::sync::Mutex<Option<CacheStats>>>,
}

impl Default for Metrics {
    fn default() -> Self {
        Self {
            update_latency: Family::new_with_constructor(update_histogram),
            scan_budget: ScanBudget::new(usize::MAX),
            fine_cache: Arc::default(),
        }
    }
}

fn labels(robot: &str) -> RobotLabels {
    vec![("robot".to_string(), robot.to_string())]
}

impl Metrics {
    /// The update-latency histogram of one robot (a shared handle: observations land in the family).
    pub fn update_latency(&self, robot: &str) -> Histogram {
        self.update_latency.get_or_create_owned(&labels(robot))
    }

    /// The scan memory budget the daemon's robots share (its bound is set from `ipc.max_queued_mib`).
    pub(crate) fn scan_budget(&self) -> Arc<ScanBudget> {
        self.scan_budget.clone()
    }

    /// Records the shared fine stage's cache counters (the daemon's housekeeping tick).
    pub fn set_fine_cache(&self, stats: Option<CacheStats>) {
        *self.fine_cache.lock().unwrap_or_else(|e| e.into_inner()) = stats;
    }

    /// Drops a robot's series (on unregister).
    pub fn remove(&self, robot: &str) {
        self.update_latency.remove(&labels(robot));
    }

    /// The text exposition of every metric for these robots.
    pub fn render(&self, robots: &[Arc<Robot>]) -> Result<String, std::fmt::Error> {
        let mut reg = Registry::with_prefix("mcl_dlf");
        reg.register(
            "update_latency_seconds",
            "Wall time of one localization update (scan to published fix)",
            self.update_latency.clone(),
        );
        let gauge = Gauge::<i64>::default();
        gauge.set(robots.len() as i64);
        reg.register("robots", "Robots being served", gauge);
        let queued = Gauge::<i64>::default();
        queued.set(i64::try_from(self.scan_budget.used()).unwrap_or(i64::MAX));
        reg.register(
            "queued_scan_bytes",
            "Memory held by scans waiting for a worker (bounded by ipc.max_queued_mib)",
            queued,
        );
        if let Some(bytes) = resident_bytes() {
            let resident = Gauge::<i64>::default();
            resident.set(i64::try_from(bytes).unwrap_or(i64::MAX));
            reg.register(
                "resident_bytes",
                "Resident memory of the daemon (ipc.max_resident_mib bounds new registers)",
                resident,
            );
        }
        let fine_cache = *self.fine_cache.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(c) = fine_cache {
            let counters = [
                (
                    "fine_cache_hits",
                    "Fine-stage node targets found prepared in the shared cache",
                    c.hits,
                ),
                (
                    "fine_cache_misses",
                    "Fine-stage node targets prepared on a cache miss",
                    c.misses,
                ),
                (
                    "fine_cache_evictions",
                    "Fine-stage node targets dropped to respect localizer.fine.cache_nodes",
                    c.evictions,
                ),
            ];
            for (name, help, v) in counters {
                let counter = Counter::<u64>::default();
                counter.inc_by(v);
                reg.register(name, help, counter);
            }
            let nodes = Gauge::<i64>::default();
            nodes.set(i64::try_from(c.nodes).unwrap_or(i64::MAX));
            reg.register(
                "fine_cache_nodes",
                "Fine-stage node targets held in the shared cache",
                nodes,
            );
        }
        type CounterFamily = Family<RobotLabels, Counter>;
        let counters: [CounterSpec; 7] = [
            ("scans_received", "Scans received", |r| {
                r.counters.scans_received.load(Ordering::Relaxed)
            }),
            (
                "scans_dropped",
                "Scans pushed out of a full queue by a newer one (answered with scan_dropped)",
                |r| r.counters.scans_dropped.load(Ordering::Relaxed),
            ),
            ("scans_rejected", "Scans rejected as bad input", |r| {
                r.counters.scans_rejected.load(Ordering::Relaxed)
            }),
            ("odometry_received", "Odometry messages received", |r| {
                r.counters.odometry_received.load(Ordering::Relaxed)
            }),
            ("odometry_rejected", "Odometry messages rejected", |r| {
                r.counters.odometry_rejected.load(Ordering::Relaxed)
            }),
            ("poses_published", "Pose estimates published", |r| {
                r.counters.poses_published.load(Ordering::Relaxed)
            }),
            (
                "wrong_session_token",
                "Messages and control requests refused for a wrong session token",
                |r| r.counters.wrong_session_token.load(Ordering::Relaxed),
            ),
        ];
        for (name, help, read) in counters {
            let fam = CounterFamily::default();
            for r in robots {
                fam.get_or_create(&labels(r.id().as_str())).inc_by(read(r));
            }
            reg.register(name, help, fam);
        }
        let mut out = String::new();
        encode(&mut out, &reg)?;
        Ok(out)
    }
}

/// The HTTP answer to one request line: `GET /metrics` gets the exposition, anything else 404 or 405.
pub fn http_response(request_head: &str, body: impl FnOnce() -> Option<String>) -> String {
    let mut words = request_head.split_whitespace();
    let (method, target) = (words.next().unwrap_or(""), words.next().unwrap_or(""));
    let reply = |status: &str, ctype: &str, text: &str| {
        format!(
            "HTTP/1.1 {status}\r\nContent-Type: {ctype}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{text}",
            text.len()
        )
    };
    if method != "GET" {
        return reply("405 Method Not Allowed", "text/plain", "only GET\n");
    }
    if target != "/metrics" {
        return reply("404 Not Found", "text/plain", "try /metrics\n");
    }
    match body() {
        Some(text) => reply(
            "200 OK",
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
            &text,
        ),
        None => reply(
            "500 Internal Server Error",
            "text/plain",
            "encoding failed\n",
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latency_observations_and_requests_are_answered() {
        let m = Metrics::default();
        let h = m.update_latency("r1");
        h.observe(0.003);
        h.observe(0.2);
        let text = m.render(&[]).unwrap();
        assert!(text.contains("mcl_dlf_queued_scan_bytes 0"), "{text}");
        assert!(text.contains("mcl_dlf_resident_bytes "), "{text}");
        assert!(
            text.contains("mcl_dlf_update_latency_seconds_count{robot=\"r1\"} 2"),
            "{text}"
        );
        assert!(text.contains("mcl_dlf_robots 0"), "{text}");
        assert!(text.trim_end().ends_with("# EOF"), "{text}");
        // The fine cache appears once the daemon records its counters, and goes with the fine stage.
        assert!(!text.contains("fine_cache"), "{text}");
        m.set_fine_cache(Some(CacheStats {
            hits: 7,
            misses: 3,
            evictions: 1,
            nodes: 2,
        }));
        let text = m.render(&[]).unwrap();
        for want in [
            "mcl_dlf_fine_cache_hits_total 7",
            "mcl_dlf_fine_cache_misses_total 3",
            "mcl_dlf_fine_cache_evictions_total 1",
            "mcl_dlf_fine_cache_nodes 2",
        ] {
            assert!(text.contains(want), "{want}: {text}");
        }
        m.set_fine_cache(None);
        assert!(!m.render(&[]).unwrap().contains("fine_cache"));
        m.remove("r1");
        assert!(!m.render(&[]).unwrap().contains("robot=\"r1\""));
        let ok = http_response("GET /metrics HTTP/1.1", || Some("x 1\n".into()));
        assert!(
            ok.starts_with("HTTP/1.1 200 OK\r\n") && ok.ends_with("\r\n\r\nx 1\n"),
            "{ok}"
        );
        assert!(http_response("GET / HTTP/1.1", || None).starts_with("HTTP/1.1 404"));
        assert!(http_response("POST /metrics HTTP/1.1", || None).starts_with("HTTP/1.1 405"));
        assert!(http_response("", || None).starts_with("HTTP/1.1 405"));
        assert!(http_response("GET /metrics", || None).starts_with("HTTP/1.1 500"));
    }
}
