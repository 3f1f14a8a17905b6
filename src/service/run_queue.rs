//! The robots waiting for a worker round, in two lanes: **light** rounds (a scan-tracked robot's scan, odometry,
//! commands: milliseconds) before **heavy** ones (an MCL update in global localization with its network and
//! global registration: 100–200 ms on two cores). Within a lane robots take turns: a robot with more work after
//! its round goes to the back, so a robot whose inbox never empties cannot keep a pool thread to itself.
//!
//! While scan-tracked robots are served (one queued within the last [`RESERVE_FOR`]), at most one fewer heavy
//! rounds than the pool's threads run at once (at least one), so a thread is left for their scans: sixteen
//! robots starting at once all localize globally, and without the bound their updates held both threads while
//! the robots already tracking at 10 Hz lost scans. Without tracked robots every thread takes heavy rounds (two
//! robots in global localization still update side by side). A heavy round still runs
//! after [`LIGHT_BURST`] light rounds in a row whenever a slot is free, so a stream of light work cannot starve
//! it. Each queued robot has one job on the pool; a job that finds only heavy robots and no free slot parks, and
//! the heavy round that frees a slot brings a parked job back.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// Light rounds served in a row, at most, while a heavy round waits for a free slot.
pub(crate) const LIGHT_BURST: usize = 8;

/// How long a queued scan-tracked robot keeps a thread reserved for light rounds (ten of its scans at 10 Hz).
pub(crate) const RESERVE_FOR: Duration = Duration::from_secs(1);

/// Something served in rounds by a [`RunQueue`].
pub trait Rounds: Send + Sync + 'static {
    /// Runs one round; true when it needs another.
    fn round(&self) -> bool;
    /// Whether its next round is light (see the module documentation).
    fn light(&self) -> bool;
    /// Whether it is scan-tracked: it keeps a thread reserved for light rounds.
    fn tracked(&self) -> bool;
}

struct Lanes<T> {
    light: VecDeque<Arc<T>>,
    heavy: VecDeque<Arc<T>>,
    heavy_running: usize,
    /// Light rounds taken in a row while a heavy one waited.
    light_streak: usize,
    /// Jobs that found no runnable robot and left the pool.
    parked: usize,
    /// Until when a thread stays reserved for light rounds.
    reserved_until: Option<Instant>,
}

/// See the module documentation.
pub struct RunQueue<T: Rounds> {
    lanes: Mutex<Lanes<T>>,
    threads: usize,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl<T: Rounds> RunQueue<T> {
    /// A queue for a pool of `threads` threads.
    pub fn new(threads: usize) -> Self {
        Self {
            lanes: Mutex::new(Lanes {
                light: VecDeque::new(),
                heavy: VecDeque::new(),
                heavy_running: 0,
                light_streak: 0,
                parked: 0,
                reserved_until: None,
            }),
            threads: threads.max(1),
        }
    }

    /// Heavy rounds allowed at once: one thread fewer while a reservation holds, at least one.
    fn heavy_slots(&self, l: &Lanes<T>) -> usize {
        if l.reserved_until.is_some_and(|t| Instant::now() < t) {
            (self.threads - 1).max(1)
        } else {
            self.threads
        }
    }

    /// Queues `item` at the back of its lane and gives the pool one job for it.
    pub fn push(self: &Arc<Self>, item: Arc<T>, pool: &rayon::ThreadPool) {
        self.enqueue(item);
        let me = Arc::clone(self);
        pool.spawn(move || me.run_one());
    }

    fn enqueue(&self, item: Arc<T>) {
        let (light, tracked) = (item.light(), item.tracked());
        let mut l = lock(&self.lanes);
        if tracked {
            l.reserved_until = Some(Instant::now() + RESERVE_FOR);
        }
        if light {
            l.light.push_back(item);
        } else {
            l.heavy.push_back(item);
        }
    }

    /// The next robot to serve and whether its round is heavy; `None` parks the job.
    fn take(&self) -> Option<(Arc<T>, bool)> {
        let mut l = lock(&self.lanes);
        let slot_free = l.heavy_running < self.heavy_slots(&l);
        let heavy_due = slot_free && !l.heavy.is_empty() && l.light_streak >= LIGHT_BURST;
        if !heavy_due && let Some(item) = l.light.pop_front() {
            if !l.heavy.is_empty() {
                l.light_streak += 1;
            }
            return Some((item, false));
        }
        if slot_free && let Some(item) = l.heavy.pop_front() {
            l.heavy_running += 1;
            l.light_streak = 0;
            return Some((item, true));
        }
        l.parked += 1;
        None
    }

    fn run_one(self: Arc<Self>) {
        let Some((item, heavy)) = self.take() else {
            return;
        };
        let more = item.round();
        if more {
            self.enqueue(item);
        }
        let mut jobs = usize::from(more);
        if heavy {
            let mut l = lock(&self.lanes);
            l.heavy_running -= 1;
            // The freed slot: a parked job comes back for the heavy robot that waits.
            if l.parked > 0 && !l.heavy.is_empty() {
                l.parked -= 1;
                jobs += 1;
            }
        }
        for _ in 0..jobs {
            // Inside the pool: the job goes to the same pool.
            let me = Arc::clone(&self);
            rayon::spawn(move || me.run_one());
        }
    }

    /// True when nothing waits and nothing runs (tests).
    #[cfg(test)]
    fn is_idle(&self) -> bool {
        let l = lock(&self.lanes);
        l.light.is_empty() && l.heavy.is_empty() && l.heavy_running == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// A robot stand-in: `left` rounds of work (usize::MAX: a robot whose inbox never empties, up to 200 rounds
    /// in all), each taking `ms`, light or heavy, and the order in which rounds started.
    struct Fake {
        id: usize,
        left: AtomicUsize,
        light: bool,
        ms: u64,
        log: Arc<Mutex<Vec<usize>>>,
        running_heavy: Arc<AtomicUsize>,
        max_heavy: Arc<AtomicUsize>,
    }

    impl Rounds for Fake {
        fn round(&self) -> bool {
            lock(&self.log).push(self.id);
            if !self.light {
                let now = self.running_heavy.fetch_add(1, Ordering::SeqCst) + 1;
                self.max_heavy.fetch_max(now, Ordering::SeqCst);
            }
            std::thread::sleep(Duration::from_millis(self.ms));
            if !self.light {
                self.running_heavy.fetch_sub(1, Ordering::SeqCst);
            }
            let left = self.left.load(Ordering::Relaxed);
            if left == usize::MAX {
                return lock(&self.log).len() < 200;
            }
            self.left.store(left - 1, Ordering::Relaxed);
            left > 1
        }
        fn light(&self) -> bool {
            self.light
        }
        fn tracked(&self) -> bool {
            self.light
        }
    }

    struct Bench {
        pool: rayon::ThreadPool,
        queue: Arc<RunQueue<Fake>>,
        log: Arc<Mutex<Vec<usize>>>,
        running_heavy: Arc<AtomicUsize>,
        max_heavy: Arc<AtomicUsize>,
    }

    impl Bench {
        fn new(threads: usize) -> Self {
            Self {
                pool: rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap(),
                queue: Arc::new(RunQueue::new(threads)),
                log: Arc::default(),
                running_heavy: Arc::default(),
                max_heavy: Arc::default(),
            }
        }
        fn push(&self, id: usize, rounds: usize, light: bool, ms: u64) {
            let f = Fake {
                id,
                left: AtomicUsize::new(rounds),
                light,
                ms,
                log: self.log.clone(),
                running_heavy: self.running_heavy.clone(),
                max_heavy: self.max_heavy.clone(),
            };
            self.queue.push(Arc::new(f), &self.pool);
        }
        /// The order of the rounds once the queue has drained.
        fn drain(&self) -> Vec<usize> {
            let t0 = Instant::now();
            std::thread::sleep(Duration::from_millis(5));
            while !self.queue.is_idle() {
                assert!(t0.elapsed() < Duration::from_secs(20), "the queue stalled");
                std::thread::sleep(Duration::from_millis(5));
            }
            lock(&self.log).clone()
        }
    }

    #[test]
    fn robots_take_turns_so_a_busy_one_cannot_starve_the_others() {
        // One pool thread; robot 0 always has more work (as with 100 Hz odometry and back-to-back scans).
        let b = Bench::new(1);
        b.push(0, usize::MAX, true, 1);
        for id in 1..4 {
            b.push(id, 5, true, 1);
        }
        let log = b.drain();
        // Every other robot got all 5 of its rounds within the first 4 × 5 rounds: turns, not draining.
        let first = &log[..20.min(log.len())];
        for id in 1..4 {
            assert_eq!(
                first.iter().filter(|&&r| r == id).count(),
                5,
                "robot {id} in the first 20 rounds: {first:?}"
            );
        }
        // And the order is round-robin from the start.
        assert_eq!(&log[..8], &[0, 1, 2, 3, 0, 1, 2, 3]);
    }

    #[test]
    fn heavy_rounds_leave_a_thread_to_the_light_ones() {
        // Two threads, two tracked robots (light, 1 ms rounds) and four robots in global localization (heavy,
        // 20 ms rounds).
        let b = Bench::new(2);
        for id in 10..12 {
            b.push(id, 30, true, 1);
        }
        for id in 0..4 {
            b.push(id, 5, false, 20);
        }
        let log = b.drain();
        assert_eq!(log.len(), 4 * 5 + 2 * 30, "{log:?}");
        // Never two heavy rounds at once on two threads.
        assert_eq!(b.max_heavy.load(Ordering::SeqCst), 1);
        // The light robots' 60 rounds ran beside a few of the 20 heavy ones (about 4 in their 70 ms; taking
        // turns, they would have finished last).
        let last_light = log.iter().rposition(|&id| id >= 10).unwrap();
        let heavy_before = log[..last_light].iter().filter(|&&id| id < 10).count();
        assert!(
            heavy_before <= 10,
            "{heavy_before} heavy rounds first: {log:?}"
        );
    }

    #[test]
    fn without_tracked_robots_heavy_rounds_use_every_thread() {
        let b = Bench::new(2);
        for id in 0..4 {
            b.push(id, 3, false, 20);
        }
        let log = b.drain();
        assert_eq!(log.len(), 12, "{log:?}");
        assert_eq!(b.max_heavy.load(Ordering::SeqCst), 2);
    }

    #[test]
    fn a_stream_of_light_rounds_cannot_starve_a_heavy_one() {
        // One thread; the light robot always has more work (up to 200 rounds in all).
        let b = Bench::new(1);
        b.push(0, usize::MAX, true, 1);
        b.push(1, 5, false, 1);
        let log = b.drain();
        let last_heavy = log.iter().rposition(|&id| id == 1).unwrap();
        assert_eq!(log.iter().filter(|&&id| id == 1).count(), 5);
        // A heavy round after every LIGHT_BURST light ones.
        assert!(last_heavy <= 5 * (LIGHT_BURST + 1) + 1, "{log:?}");
    }

    #[test]
    fn one_thread_runs_heavy_rounds_too() {
        let b = Bench::new(1);
        for id in 0..3 {
            b.push(id, 3, false, 2);
        }
        b.push(9, 3, true, 1);
        let log = b.drain();
        assert_eq!(log.len(), 12, "{log:?}");
        // The light robot goes first (the job of the first heavy one may have started before it was queued).
        assert_eq!(log[..4].iter().filter(|&&id| id == 9).count(), 3, "{log:?}");
    }
}
