//! The daemon's resource bounds beyond robots and points: each robot's scan queue ([`ScanQueue`],
//! `ipc.scan_queue_depth`), the memory of every robot's waiting scans together ([`ScanBudget`],
//! `ipc.max_queued_mib`) and the resident memory above which new robots are refused ([`ResidentMemory`],
//! `ipc.max_resident_mib`). Pure data structures (an atomic counter is the only shared state, and reading
//! `/proc/self/statm` the only I/O), tested without IPC.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// Bytes a waiting scan holds per point: its position (3 × f32) and intensity (f32) in `base_link`.
pub(crate) const QUEUED_POINT_BYTES: usize = 16;

/// A scan's points held in memory while it waits for (and is processed by) a worker.
pub(crate) fn queued_bytes(points: usize) -> usize {
    points.saturating_mul(QUEUED_POINT_BYTES)
}

/// The memory that waiting scans may hold, shared by every robot of the daemon.
#[derive(Debug)]
pub(crate) struct ScanBudget {
    used: AtomicUsize,
    limit: AtomicUsize,
}

impl ScanBudget {
    /// A budget of `limit_bytes`, none of it used.
    pub(crate) fn new(limit_bytes: usize) -> Arc<Self> {
        Arc::new(Self {
            used: AtomicUsize::new(0),
            limit: AtomicUsize::new(limit_bytes),
        })
    }

    /// Changes the bound (a reload); what is reserved stays reserved.
    pub(crate) fn set_limit_mib(&self, mib: usize) {
        self.limit
            .store(mib.saturating_mul(1 << 20), Ordering::Relaxed);
    }

    /// Bytes reserved now.
    pub(crate) fn used(&self) -> usize {
        self.used.load(Ordering::Relaxed)
    }

    /// Reserves `bytes` when they fit under the bound; released when the reservation is dropped.
    pub(crate) fn try_reserve(self: &Arc<Self>, bytes: usize) -> Option<Reservation> {
        let limit = self.limit.load(Ordering::Relaxed);
        let reserve = |used: usize| used.checked_add(bytes).filter(|&total| total <= limit);
        self.used
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, reserve)
            .ok()?;
        Some(Reservation {
            budget: Arc::clone(self),
            bytes,
        })
    }
}

/// Bytes of a [`ScanBudget`] held by one waiting scan.
#[derive(Debug)]
pub(crate) struct Reservation {
    budget: Arc<ScanBudget>,
    bytes: usize,
}

impl Drop for Reservation {
    fn drop(&mut self) {
        self.budget.used.fetch_sub(self.bytes, Ordering::AcqRel);
    }
}

/// A robot's waiting scans, oldest first, at most `depth` of them.
#[derive(Debug)]
pub(crate) struct ScanQueue<T> {
    jobs: VecDeque<T>,
}

impl<T> Default for ScanQueue<T> {
    fn default() -> Self {
        Self {
            jobs: VecDeque::new(),
        }
    }
}

impl<T> ScanQueue<T> {
    /// Appends `job`; returns the scans pushed out to keep at most `depth` (oldest first; `depth` 0 counts as 1).
    pub(crate) fn push(&mut self, job: T, depth: usize) -> Vec<T> {
        let keep = depth.max(1);
        let mut out = Vec::new();
        while self.jobs.len() >= keep {
            match self.jobs.pop_front() {
                Some(old) => out.push(old),
                None => break,
            }
        }
        self.jobs.push_back(job);
        out
    }

    /// The oldest waiting scan.
    pub(crate) fn pop(&mut self) -> Option<T> {
        self.jobs.pop_front()
    }

    /// Whether no scan waits.
    pub(crate) fn is_empty(&self) -> bool {
        self.jobs.is_empty()
    }
}

/// The resident-memory bound and the last measurement against it.
#[derive(Debug)]
pub(crate) struct ResidentMemory {
    limit_bytes: Option<u64>,
    over: bool,
}

impl ResidentMemory {
    /// A bound of `mib` MiB; 0 is no bound.
    pub(crate) fn new(mib: usize) -> Self {
        Self {
            limit_bytes: (mib > 0).then(|| (mib as u64).saturating_mul(1 << 20)),
            over: false,
        }
    }

    /// Records a measurement of `bytes` resident; logs when the daemon goes over the bound and back under it.
    pub(crate) fn record(&mut self, bytes: u64) {
        let Some(limit) = self.limit_bytes else {
            return;
        };
        let over = bytes > limit;
        if over != self.over {
            let (mib, limit_mib) = (bytes >> 20, limit >> 20);
            if over {
                tracing::warn!(
                    "resident memory {mib} MiB is over ipc.max_resident_mib = {limit_mib}: new robots are refused"
                );
            } else {
                tracing::info!(
                    "resident memory {mib} MiB is under ipc.max_resident_mib = {limit_mib} again"
                );
            }
        }
        self.over = over;
    }

    /// Measures the process's resident memory (when there is a bound) and records it.
    pub(crate) fn measure(&mut self) {
        if self.limit_bytes.is_some()
            && let Some(bytes) = resident_bytes()
        {
            self.record(bytes);
        }
    }

    /// Whether the last measurement was over the bound.
    pub(crate) fn over(&self) -> bool {
        self.over
    }
}

/// Hands the allocator's free memory back to the system every `every`: glibc keeps the pages of freed chunks
/// inside its heaps (one arena per thread that allocated), so the resident memory of a daemon whose robots come
/// and go keeps its high-water mark; `malloc_trim` returns every whole free page of every arena.
#[derive(Debug)]
pub(crate) struct HeapTrim {
    every: Duration,
    last: Instant,
}

impl HeapTrim {
    /// A trim every `every`, the first one `every` from `now`.
    pub(crate) fn new(every: Duration, now: Instant) -> Self {
        Self { every, last: now }
    }

    /// Whether a trim is due at `now` (and if so, the next one is `every` later).
    pub(crate) fn due(&mut self, now: Instant) -> bool {
        let due = now.saturating_duration_since(self.last) >= self.every;
        if due {
            self.last = now;
        }
        due
    }

    /// Trims when due.
    pub(crate) fn tick(&mut self, now: Instant) {
        if self.due(now) {
            let t = Instant::now();
            trim_heap();
            tracing::debug!(ms = t.elapsed().as_secs_f64() * 1e3, "heap trimmed");
        }
    }
}

fn trim_heap() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only walks the allocator's own arenas under their locks.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// How the allocator's arenas were bounded at start.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ArenaBound {
    /// `M_ARENA_MAX` set to this.
    Set(usize),
    /// The environment's `MALLOC_ARENA_MAX` decides (glibc read it at start).
    FromEnvironment,
    /// The config asks for the allocator's default (0).
    Default,
    /// Not glibc, or `mallopt` refused the value.
    Unavailable,
}

/// Bounds the allocator's arenas to `arenas` (0: leave the default) unless `MALLOC_ARENA_MAX` is in the
/// environment. Call it before the worker threads exist: an arena that exists stays.
pub(crate) fn bound_arenas(arenas: usize) -> ArenaBound {
    if std::env::var_os("MALLOC_ARENA_MAX").is_some() {
        return ArenaBound::FromEnvironment;
    }
    if arenas == 0 {
        return ArenaBound::Default;
    }
    set_arena_max(arenas)
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn set_arena_max(arenas: usize) -> ArenaBound {
    let Ok(n) = libc::c_int::try_from(arenas) else {
        return ArenaBound::Unavailable;
    };
    // SAFETY: mallopt only sets an allocator parameter; M_ARENA_MAX takes any positive count.
    let ok = unsafe { libc::mallopt(libc::M_ARENA_MAX, n) };
    if ok == 1 {
        ArenaBound::Set(arenas)
    } else {
        ArenaBound::Unavailable
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn set_arena_max(_arenas: usize) -> ArenaBound {
    ArenaBound::Unavailable
}

/// The process's resident set size, from `/proc/self/statm` (pages × page size); `None` where it cannot be read.
pub(crate) fn resident_bytes() -> Option<u64> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: u64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    // SAFETY: sysconf only reads a system constant.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
    u64::try_from(page).ok().map(|p| pages.saturating_mul(p))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_heap_is_trimmed_once_per_interval() {
        let t0 = Instant::now();
        let mut trim = HeapTrim::new(Duration::from_secs(60), t0);
        let at = |s: u64| t0 + Duration::from_secs(s);
        let due: Vec<bool> = [0, 59, 60, 61, 119, 120, 500]
            .map(|s| trim.due(at(s)))
            .to_vec();
        assert_eq!(due, [false, false, true, false, false, true, true]);
        // A clock that goes back (an Instant never does, but the arithmetic must not panic) is not due.
        assert!(!trim.due(t0));
        trim.tick(at(600));
    }

    #[test]
    fn a_full_queue_pushes_out_its_oldest_scans() {
        let mut q = ScanQueue::default();
        assert!(q.push(1, 2).is_empty());
        assert!(q.push(2, 2).is_empty());
        assert_eq!(q.push(3, 2), vec![1]);
        // A reload that lowers the depth drops down to it at the next scan.
        assert_eq!(q.push(4, 1), vec![2, 3]);
        assert_eq!(q.pop(), Some(4));
        assert!(q.is_empty());
        assert!(q.push(5, 0).is_empty());
        assert_eq!(q.push(6, 0), vec![5]);
    }

    #[test]
    fn the_budget_refuses_what_does_not_fit_and_frees_on_drop() {
        let b = ScanBudget::new(100);
        let r1 = b.try_reserve(60).unwrap();
        assert!(b.try_reserve(41).is_none());
        let r2 = b.try_reserve(40).unwrap();
        assert_eq!(b.used(), 100);
        assert!(b.try_reserve(1).is_none());
        drop(r1);
        assert_eq!(b.used(), 40);
        let r3 = b.try_reserve(60).unwrap();
        assert!(b.try_reserve(usize::MAX).is_none());
        drop((r2, r3));
        assert_eq!(b.used(), 0);
        b.set_limit_mib(1);
        assert!(b.try_reserve(1 << 20).is_some());
        assert!(b.try_reserve((1 << 20) + 1).is_none());
        assert_eq!(queued_bytes(usize::MAX), usize::MAX);
    }

    #[test]
    fn the_resident_bound_follows_the_measurements() {
        let mut none = ResidentMemory::new(0);
        none.record(u64::MAX);
        assert!(!none.over());
        let mut m = ResidentMemory::new(100);
        m.record(100 << 20);
        assert!(!m.over());
        m.record((100 << 20) + 1);
        assert!(m.over());
        m.record(50 << 20);
        assert!(!m.over());
        let own = resident_bytes().unwrap();
        assert!(own > 1 << 20 && own < 1 << 40, "{own}");
        let mut tiny = ResidentMemory::new(1);
        tiny.measure();
        assert!(tiny.over());
    }

    #[test]
    fn reservations_from_many_threads_never_pass_the_bound() {
        let b = ScanBudget::new(1000);
        let peak = AtomicUsize::new(0);
        std::thread::scope(|s| {
            for _ in 0..4 {
                s.spawn(|| {
                    for _ in 0..2000 {
                        if let Some(r) = b.try_reserve(300) {
                            peak.fetch_max(b.used(), Ordering::Relaxed);
                            drop(r);
                        }
                    }
                });
            }
        });
        assert!(peak.load(Ordering::Relaxed) <= 1000);
        assert_eq!(b.used(), 0);
    }
}
