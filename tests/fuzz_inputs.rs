//! Mutation fuzzing of every decoder, as ordinary tests on the stable toolchain (cargo-fuzz is not available on the
//! build machine; see docs/RELIABILITY.md, "Fuzzing").
//!
//! A small seeded mutation engine ([`engine`]) turns real seed files (the samples in `data/samples`, the fixtures
//! in `tests/fixtures`, and files written by the library's own writers from those samples) into damaged inputs,
//! and each input goes through the project's public reader. Every execution must
//! - not panic (a panic is caught, and reported with the target, the seed, the mutation seed and a copy of the
//!   input under `std::env::temp_dir()`, with a minimised copy next to it);
//! - return within [`EXEC_LIMIT`];
//! - make no single allocation beyond [`alloc_limit`] (a counting global allocator watches this test binary);
//! - give `Ok`, or an `Err` whose text says more than the file name;
//! - and, where the reader promises it (e.g. `read_cloud` drops NaN/Inf points), hold that promise.
//!
//! `smoke_*` tests run a few hundred executions per target (the default `cargo test --test fuzz_inputs`);
//! `long_fuzz_every_target` (ignored) runs each target for `FUZZ_SECONDS` (default 600) and prints a table.
//! `FUZZ_TARGETS=a,b` limits the long run to some targets. Every execution is reproducible from its target name and
//! execution index (the mutation seed is derived from both). The `regression_*` tests pin the inputs that once
//! crashed a reader.

use mcl_dlf::cloud::nclt::encode_velodyne_hits;
use mcl_dlf::cloud::pcd::{PcdEncoding, encode_pcd};
use mcl_dlf::cloud::ply::encode_ply;
use mcl_dlf::cloud::{CloudFormat, PointCloud, read_cloud};
use mcl_dlf::dataset::{kitti, nclt, umh};
use mcl_dlf::geometry::{Pose, pose_from_3x4, xyz_rpy_from_pose, yaw_of};
use mcl_dlf::map::acceptance::{Criterion, FineCalibration, MethodCalibration, PairScore};
use mcl_dlf::map::format::map_bytes;
use mcl_dlf::map::{Map, MapData, MapMeta, MapNode, Preprocess, encode_cloud};
use mcl_dlf::net::config::MinkConfig;
use mcl_dlf::net::descriptor::DescriptorKind;
use mcl_dlf::net::minkunext::MinkUNeXt;
use mcl_dlf::net::{pth, weights};
use mcl_dlf::service::config::ServiceConfig;
use mcl_dlf::service::fuzzing;
use mcl_dlf_proto::{
    ControlRequest, ControlResponse, ErrorCode, Header, LidarPoint, MAX_STATUS_ROBOTS, Odometry,
    PROTOCOL_VERSION, RequestKind, RobotId, ScanHeader, Topic, WirePose, WireStatus,
    robot_service_name,
};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::{Cell, RefCell};
use std::collections::{BTreeMap, BTreeSet};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::sync::{Mutex, Once};
use std::time::{Duration, Instant};

const SAMPLES: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/data/samples");
const FIXTURES: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures");
const CONFIG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/config/mcl-dlf.toml");
const WEIGHTS: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/models/minkunext-tiny-sim.safetensors"
);

/// Longest time one execution may take.
const EXEC_LIMIT: Duration = Duration::from_secs(1);
/// An execution still running after this long is a hang: the watchdog saves its input and aborts the process
/// (a running call cannot be cancelled).
const HANG_ABORT: Duration = Duration::from_secs(30);
/// Executions per target in the smoke tests.
const SMOKE_EXECS: usize = 300;
/// A smoke test stops early (after at least [`SMOKE_MIN_EXECS`]) once it has run this long.
const SMOKE_CAP: Duration = Duration::from_secs(4);
/// Fewest executions a smoke test runs, however slow the machine.
const SMOKE_MIN_EXECS: usize = 100;

/// The largest single allocation an execution may make on an input of `len` bytes: anything above it is an
/// allocation sized by a number in the input rather than by the input itself.
fn alloc_limit(len: usize) -> usize {
    (64 << 20) + 64 * len
}

// ---------------------------------------------------------------------------------------------------------------
// Allocation watch: a global allocator that records the largest single request of the current thread.

struct Watching;

thread_local! {
    static LARGEST_ALLOC: Cell<usize> = const { Cell::new(0) };
}

fn note_alloc(size: usize) {
    let _ = LARGEST_ALLOC.try_with(|c| {
        if size > c.get() {
            c.set(size);
        }
    });
}

// SAFETY: every call is forwarded unchanged to the system allocator; the bookkeeping touches a const-initialised
// thread-local `Cell` only (no allocation, no unwinding).
unsafe impl GlobalAlloc for Watching {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note_alloc(layout.size());
        // SAFETY: forwarded with the caller's guarantees.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note_alloc(layout.size());
        // SAFETY: forwarded with the caller's guarantees.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note_alloc(new_size);
        // SAFETY: forwarded with the caller's guarantees.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded with the caller's guarantees.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOCATOR: Watching = Watching;

// ---------------------------------------------------------------------------------------------------------------
// Panics: quiet while fuzzing, with the message kept for the report.

thread_local! {
    static QUIET: Cell<bool> = const { Cell::new(false) };
    static PANICS_SEEN: Cell<usize> = const { Cell::new(0) };
    static LAST_PANIC: RefCell<String> = const { RefCell::new(String::new()) };
}

fn install_panic_hook() {
    static HOOK: Once = Once::new();
    HOOK.call_once(|| {
        let default = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if QUIET.with(Cell::get) {
                PANICS_SEEN.with(|c| c.set(c.get() + 1));
                LAST_PANIC.with(|l| *l.borrow_mut() = info.to_string());
            } else {
                default(info);
            }
        }));
    });
}

// ---------------------------------------------------------------------------------------------------------------
// Hang watchdog.

struct Running {
    what: String,
    since: Instant,
}

/// The executions in progress, by input file (one per test thread: every test has its own scratch folder).
static RUNNING: Mutex<BTreeMap<PathBuf, Running>> = Mutex::new(BTreeMap::new());

fn running() -> std::sync::MutexGuard<'static, BTreeMap<PathBuf, Running>> {
    RUNNING.lock().unwrap_or_else(|e| e.into_inner())
}

fn start_watchdog() {
    static WATCHDOG: Once = Once::new();
    WATCHDOG.call_once(|| {
        std::thread::spawn(|| {
            loop {
                std::thread::sleep(Duration::from_millis(500));
                let hung = running()
                    .iter()
                    .find(|(_, r)| r.since.elapsed() > HANG_ABORT)
                    .map(|(input, r)| (r.what.clone(), input.clone()));
                if let Some((what, input)) = hung {
                    let keep = std::env::temp_dir().join("mcl-dlf-fuzz-hang.bin");
                    let _ = std::fs::copy(&input, &keep);
                    eprintln!(
                        "fuzz: HANG: {what} has run for over {} s; its input is saved as {}",
                        HANG_ABORT.as_secs(),
                        keep.display()
                    );
                    std::process::abort();
                }
            }
        });
    });
}

// ---------------------------------------------------------------------------------------------------------------
// The mutation engine.

mod engine {
    /// SplitMix64: small, fast, and every seed gives a different stream.
    pub struct Rng(u64);

    impl Rng {
        pub fn new(seed: u64) -> Self {
            Rng(seed)
        }

        pub fn next_u64(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        }

        /// Uniform in `0..n` (0 when `n` is 0).
        pub fn below(&mut self, n: usize) -> usize {
            if n == 0 {
                0
            } else {
                (self.next_u64() % n as u64) as usize
            }
        }

        pub fn one_in(&mut self, n: usize) -> bool {
            self.below(n) == 0
        }

        pub fn pick<'a, T>(&mut self, items: &'a [T]) -> &'a T {
            &items[self.below(items.len())]
        }
    }

    /// The mutation seed of execution `index` of `target` in the run with seed `run` (0 for the smoke tests).
    pub fn mutation_seed(target: &str, run: u64, index: u64) -> u64 {
        // FNV-1a of the name, then mixed with the run seed and the index.
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in target.bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
        let mixed =
            h ^ run.wrapping_mul(0x9FB2_1C65_1E98_DF25) ^ index.wrapping_mul(0xA24B_AED4_963E_E407);
        Rng::new(mixed).next_u64()
    }

    /// One mutation operator.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum Op {
        FlipBit,
        SetByte,
        Arith,
        Interesting,
        HugeLength,
        Truncate,
        RemoveChunk,
        DuplicateChunk,
        InsertRandom,
        CopyChunk,
        NumberToken,
        TextToken,
        DuplicateLine,
        RemoveLine,
    }

    pub const OPS: [Op; 14] = [
        Op::FlipBit,
        Op::SetByte,
        Op::Arith,
        Op::Interesting,
        Op::HugeLength,
        Op::Truncate,
        Op::RemoveChunk,
        Op::DuplicateChunk,
        Op::InsertRandom,
        Op::CopyChunk,
        Op::NumberToken,
        Op::TextToken,
        Op::DuplicateLine,
        Op::RemoveLine,
    ];

    const BYTES: [u8; 14] = [
        0x00, 0x01, 0x7f, 0x80, 0xff, b'\n', b' ', b'#', b'-', b'.', b',', b'0', b'9', b'e',
    ];
    const WORDS: [u16; 6] = [0, 1, 0x7fff, 0x8000, 0xffff, 0x0100];
    const DWORDS: [u32; 15] = [
        0,
        1,
        u32::MAX,
        i32::MAX as u32,
        i32::MIN as u32,
        0x7fc0_0000, // f32 NaN
        0x7f80_0000, // f32 +inf
        0xff80_0000, // f32 -inf
        0x7f7f_ffff, // f32::MAX
        0x0000_0001, // smallest subnormal
        0x8000_0000, // -0.0
        0x0001_0000,
        100_001,
        0x4000_0000,
        0x0000_ffff,
    ];
    const QWORDS: [u64; 11] = [
        0,
        u64::MAX,
        i64::MAX as u64,
        i64::MIN as u64,
        1 << 32,
        1 << 40,
        1 << 62,
        0x7ff8_0000_0000_0000, // f64 NaN
        0x7ff0_0000_0000_0000, // f64 +inf
        0xfff0_0000_0000_0000, // f64 -inf
        0x7fef_ffff_ffff_ffff, // f64::MAX
    ];
    /// Replacements for a number in a text format.
    const NUMBERS: [&str; 24] = [
        "0",
        "-1",
        "1",
        "-0",
        "2",
        "4294967295",
        "4294967296",
        "18446744073709551615",
        "18446744073709551616",
        "9223372036854775807",
        "-9223372036854775808",
        "1e308",
        "1e309",
        "-1e309",
        "nan",
        "NaN",
        "inf",
        "-inf",
        "1e-320",
        "0.5",
        "99999999999999999999999",
        "",
        "0x10",
        "1_000",
    ];
    /// Structural tokens of text formats (CSV, TOML, JSON, PCD/PLY headers).
    const TOKENS: [&[u8]; 22] = [
        b"\n",
        b"\r\n",
        b" ",
        b"\t",
        b",",
        b"#",
        b"=",
        b"[",
        b"]",
        b"{",
        b"}",
        b"\"",
        b"'",
        b"\\",
        b":",
        b"\0",
        b"\xef\xbb\xbf",
        b"\xc3\xa9",
        b"\xff",
        b"[[",
        b"\"\"\"",
        b"element vertex 4294967295\n",
    ];

    /// A position, half the time in the first 512 bytes (where headers are).
    fn offset(rng: &mut Rng, len: usize) -> usize {
        if rng.one_in(2) {
            rng.below(len.min(512))
        } else {
            rng.below(len)
        }
    }

    /// A chunk length: mostly short, sometimes long.
    fn chunk_len(rng: &mut Rng, len: usize) -> usize {
        let max = match rng.below(3) {
            0 => 8,
            1 => 64,
            _ => 1024,
        };
        1 + rng.below(max.min(len.max(1)))
    }

    fn write_at(buf: &mut [u8], at: usize, bytes: &[u8]) {
        for (i, b) in bytes.iter().enumerate() {
            if let Some(slot) = buf.get_mut(at + i) {
                *slot = *b;
            }
        }
    }

    /// The range of the number-like token (digits, sign, point, exponent) at or after `from`, if one starts within
    /// the next 4 KiB.
    fn number_at(buf: &[u8], from: usize) -> Option<(usize, usize)> {
        let is_num = |b: u8| b.is_ascii_digit() || matches!(b, b'.' | b'-' | b'+' | b'e' | b'E');
        let end_search = (from + 4096).min(buf.len());
        let start = (from..end_search).find(|&i| buf[i].is_ascii_digit())?;
        let mut a = start;
        while a > 0 && is_num(buf[a - 1]) {
            a -= 1;
        }
        let mut b = start;
        while b < buf.len() && is_num(buf[b]) {
            b += 1;
        }
        Some((a, b))
    }

    /// The line around `at`: `start..end` including its newline.
    fn line_at(buf: &[u8], at: usize) -> (usize, usize) {
        let start = buf[..at]
            .iter()
            .rposition(|&b| b == b'\n')
            .map_or(0, |p| p + 1);
        let end = buf[at..]
            .iter()
            .position(|&b| b == b'\n')
            .map_or(buf.len(), |p| at + p + 1);
        (start, end)
    }

    /// Applies one operator; returns whether it changed anything it could.
    pub fn apply(op: Op, buf: &mut Vec<u8>, rng: &mut Rng, max_len: usize) {
        let len = buf.len();
        if len == 0 {
            if matches!(op, Op::InsertRandom | Op::TextToken) || rng.one_in(2) {
                let n = 1 + rng.below(16);
                buf.extend((0..n).map(|_| rng.next_u64() as u8));
            }
            return;
        }
        let room = max_len.saturating_sub(len);
        match op {
            Op::FlipBit => {
                let at = offset(rng, len);
                buf[at] ^= 1 << rng.below(8);
            }
            Op::SetByte => {
                let at = offset(rng, len);
                buf[at] = if rng.one_in(2) {
                    *rng.pick(&BYTES)
                } else {
                    rng.next_u64() as u8
                };
            }
            Op::Arith => {
                let at = offset(rng, len);
                let delta = rng.below(71) as i64 - 35;
                if rng.one_in(2) || len < at + 4 {
                    buf[at] = (buf[at] as i64).wrapping_add(delta) as u8;
                } else {
                    let v = u32::from_le_bytes([buf[at], buf[at + 1], buf[at + 2], buf[at + 3]]);
                    write_at(buf, at, &(v as i64).wrapping_add(delta).to_le_bytes()[..4]);
                }
            }
            Op::Interesting => {
                let at = offset(rng, len);
                let at = if rng.one_in(2) { at & !3 } else { at };
                let be = rng.one_in(4);
                let bytes: Vec<u8> = match rng.below(4) {
                    0 => vec![*rng.pick(&BYTES)],
                    1 => {
                        let v = *rng.pick(&WORDS);
                        if be { v.to_be_bytes() } else { v.to_le_bytes() }.to_vec()
                    }
                    2 => {
                        let v = *rng.pick(&DWORDS);
                        if be { v.to_be_bytes() } else { v.to_le_bytes() }.to_vec()
                    }
                    _ => {
                        let v = *rng.pick(&QWORDS);
                        if be { v.to_be_bytes() } else { v.to_le_bytes() }.to_vec()
                    }
                };
                write_at(buf, at, &bytes);
            }
            Op::HugeLength => {
                // A length or count field in a header: a huge or off-by-a-lot value, 4- or 8-byte aligned.
                let huge32 = [
                    u32::MAX,
                    i32::MAX as u32,
                    1 << 28,
                    (len as u32).wrapping_mul(16),
                    len as u32 + 1,
                    len as u32 - 1,
                ];
                if rng.one_in(2) {
                    let at = rng.below(len.min(64)) & !3;
                    write_at(buf, at, &rng.pick(&huge32).to_le_bytes());
                } else {
                    let huge64 = [u64::MAX, 1 << 40, (len as u64) << 20, len as u64 + 8];
                    let at = rng.below(len.min(64)) & !7;
                    write_at(buf, at, &rng.pick(&huge64).to_le_bytes());
                }
            }
            Op::Truncate => {
                let keep = if rng.one_in(2) {
                    len - 1 - rng.below(len.min(64))
                } else {
                    rng.below(len)
                };
                buf.truncate(keep);
            }
            Op::RemoveChunk => {
                let n = chunk_len(rng, len);
                let at = rng.below(len - n + 1);
                buf.drain(at..at + n);
            }
            Op::DuplicateChunk => {
                let n = chunk_len(rng, len).min(room);
                if n > 0 {
                    let from = rng.below(len - n + 1);
                    let chunk = buf[from..from + n].to_vec();
                    let at = rng.below(len + 1);
                    buf.splice(at..at, chunk);
                }
            }
            Op::InsertRandom => {
                let n = (1 + rng.below(16)).min(room);
                let at = offset(rng, len + 1);
                let bytes: Vec<u8> = (0..n).map(|_| rng.next_u64() as u8).collect();
                buf.splice(at..at, bytes);
            }
            Op::CopyChunk => {
                let n = chunk_len(rng, len);
                let from = rng.below(len - n + 1);
                let to = rng.below(len - n + 1);
                buf.copy_within(from..from + n, to);
            }
            Op::NumberToken => {
                let from = offset(rng, len);
                let found = number_at(buf, from).or_else(|| number_at(buf, 0));
                if let Some((a, b)) = found {
                    let new = rng.pick(&NUMBERS).as_bytes();
                    if new.len() <= (b - a) + room {
                        buf.splice(a..b, new.iter().copied());
                    }
                } else {
                    buf[offset(rng, len)] ^= 0x20;
                }
            }
            Op::TextToken => {
                let tok = *rng.pick(&TOKENS);
                if tok.len() <= room {
                    let at = offset(rng, len + 1);
                    buf.splice(at..at, tok.iter().copied());
                }
            }
            Op::DuplicateLine => {
                let (a, b) = line_at(buf, offset(rng, len));
                if b - a <= room {
                    let line = buf[a..b].to_vec();
                    let at = if rng.one_in(2) { b } else { a };
                    buf.splice(at..at, line);
                }
            }
            Op::RemoveLine => {
                let (a, b) = line_at(buf, offset(rng, len));
                buf.drain(a..b);
            }
        }
    }

    /// A mutated copy of `seed`: 1, 2, 4 or 8 stacked operators, never identical to the seed, at most twice the
    /// seed's length plus 4 KiB. Returns the input and the operators applied.
    pub fn mutate(seed: &[u8], rng: &mut Rng) -> (Vec<u8>, Vec<Op>) {
        let max_len = 2 * seed.len() + 4096;
        let mut buf = seed.to_vec();
        let mut ops = Vec::new();
        for _ in 0..(1usize << rng.below(4)) {
            let op = *rng.pick(&OPS);
            apply(op, &mut buf, rng, max_len);
            ops.push(op);
        }
        if buf == seed {
            if buf.is_empty() {
                buf.push(rng.next_u64() as u8);
            } else {
                let at = rng.below(buf.len());
                buf[at] ^= 1 << rng.below(8);
            }
            ops.push(Op::FlipBit);
        }
        (buf, ops)
    }
}

use engine::Rng;

// ---------------------------------------------------------------------------------------------------------------
// Targets.

/// What one execution gave.
#[derive(Debug, Clone, PartialEq)]
enum Outcome {
    /// Accepted; the text is a coarse class of what came back (for the coverage proxy).
    Accepted(String),
    /// Rejected with this error text.
    Rejected(String),
    /// The reader broke one of its promises (the text says which).
    Broken(String),
}

type Run = fn(tag: &str, path: &Path, bytes: &[u8]) -> Outcome;

/// A seed input: a name for reports, a tag telling the target which reader to use, its bytes, and whether the
/// unmutated seed must be accepted.
struct Seed {
    name: String,
    tag: &'static str,
    bytes: Vec<u8>,
    expect_ok: bool,
}

struct Target {
    name: &'static str,
    /// The file name the input is written to (some readers go by the name).
    file: &'static str,
    seeds: Vec<Seed>,
    run: Run,
}

fn seed(name: impl Into<String>, tag: &'static str, bytes: Vec<u8>) -> Seed {
    Seed {
        name: name.into(),
        tag,
        bytes,
        expect_ok: true,
    }
}

fn read(path: impl AsRef<Path>) -> Vec<u8> {
    let path = path.as_ref();
    std::fs::read(path).unwrap_or_else(|e| panic!("seed {}: {e}", path.display()))
}

fn sample(rel: &str) -> Vec<u8> {
    read(Path::new(SAMPLES).join(rel))
}

/// `count` records of `record` bytes: the first ones, or every `step`-th.
fn records(bytes: &[u8], record: usize, count: usize, step: usize) -> Vec<u8> {
    bytes
        .chunks_exact(record)
        .step_by(step)
        .take(count)
        .flatten()
        .copied()
        .collect()
}

fn bucket(n: usize) -> &'static str {
    match n {
        0 => "0",
        1..=9 => "1-9",
        10..=99 => "10-99",
        100..=999 => "100-999",
        _ => "1000+",
    }
}

/// The error text with the input's path taken out; a rejection whose text is only the path (or nothing) is
/// broken.
fn rejection(path: &Path, text: String) -> Outcome {
    let rest = text.replace(&*path.to_string_lossy(), "");
    if rest
        .trim_matches(|c: char| c.is_whitespace() || c == ':')
        .is_empty()
    {
        Outcome::Broken(format!(
            "error text {text:?} says nothing beyond the file name"
        ))
    } else {
        Outcome::Rejected(text)
    }
}

fn real_nclt_cloud() -> PointCloud {
    let p = Path::new(SAMPLES).join("nclt/2012-01-15/velodyne_sync/1326652795280148.bin");
    read_cloud(&p, Some(CloudFormat::Nclt))
        .expect("the real NCLT scan reads")
        .cloud
}

fn real_kitti_cloud(frame: &str) -> PointCloud {
    let p = Path::new(SAMPLES).join(format!("kitti/sequences/00/velodyne/{frame}.bin"));
    read_cloud(&p, Some(CloudFormat::Kitti))
        .expect("the real KITTI scan reads")
        .cloud
}

fn every(cloud: &PointCloud, step: usize, count: usize) -> PointCloud {
    let idx: Vec<usize> = (0..cloud.len()).step_by(step).take(count).collect();
    cloud.select(&idx)
}

/// A cloud reader's promises: finite points (non-finite ones are dropped and counted) and one attribute per point.
fn cloud_outcome(
    path: &Path,
    r: Result<mcl_dlf::cloud::ReadReport, mcl_dlf::cloud::CloudError>,
) -> Outcome {
    match r {
        Ok(rep) => {
            let c = &rep.cloud;
            if !c.points.iter().all(|p| p.iter().all(|v| v.is_finite())) {
                return Outcome::Broken("a non-finite point came through read_cloud".into());
            }
            if !c.is_consistent() {
                return Outcome::Broken("attribute lengths differ from the point count".into());
            }
            Outcome::Accepted(format!(
                "{} points, intensity {}, ring {}, dropped {}, skipped {}",
                bucket(c.len()),
                c.intensity.is_some(),
                c.ring.is_some(),
                rep.non_finite_dropped > 0,
                rep.skipped_bytes > 0
            ))
        }
        Err(e) => rejection(path, e.to_string()),
    }
}

fn run_cloud(tag: &str, path: &Path, _bytes: &[u8]) -> Outcome {
    let format = match tag {
        "nclt" => CloudFormat::Nclt,
        "nclt-hits" => CloudFormat::NcltHits,
        "kitti" => CloudFormat::Kitti,
        "xyz32" => CloudFormat::Xyz32,
        "pcd" => CloudFormat::Pcd,
        "ply" => CloudFormat::Ply,
        other => return Outcome::Broken(format!("unknown tag {other}")),
    };
    cloud_outcome(path, read_cloud(path, Some(format)))
}

fn nclt_sync_target() -> Target {
    let raw = sample("nclt/2012-01-15/velodyne_sync/1326652795280148.bin");
    Target {
        name: "nclt-sync",
        file: "1326652795280148.bin",
        seeds: vec![
            seed(
                "NCLT 1326652795280148.bin, first 2000 records",
                "nclt",
                records(&raw, 8, 2000, 1),
            ),
            seed(
                "NCLT 1326652795280148.bin, every 12th record",
                "nclt",
                records(&raw, 8, 2000, 12),
            ),
        ],
        run: run_cloud,
    }
}

fn nclt_hits_target() -> Target {
    let cloud = real_nclt_cloud();
    let path = Path::new("velodyne_hits.bin");
    let packets = |sizes: &[usize]| {
        let mut start = 0;
        let list: Vec<(u64, PointCloud)> = sizes
            .iter()
            .enumerate()
            .map(|(k, &n)| {
                let idx: Vec<usize> = (start..start + n).collect();
                start += n;
                (1_326_652_795_000_000 + k as u64 * 553, cloud.select(&idx))
            })
            .collect();
        encode_velodyne_hits(&list, path).expect("encode hits")
    };
    Target {
        name: "nclt-hits",
        file: "velodyne_hits.bin",
        seeds: vec![
            seed(
                "8 packets of 384 hits from the real NCLT scan",
                "nclt-hits",
                packets(&[384; 8]),
            ),
            seed(
                "packets of 100, 384, 7 and 1 hits",
                "nclt-hits",
                packets(&[100, 384, 7, 1]),
            ),
        ],
        run: run_cloud,
    }
}

fn kitti_target() -> Target {
    let a = sample("kitti/sequences/00/velodyne/000094.bin");
    let b = sample("kitti/sequences/00/velodyne/000198.bin");
    Target {
        name: "kitti-bin",
        file: "000094.bin",
        seeds: vec![
            seed(
                "KITTI 00/000094.bin, first 2000 points",
                "kitti",
                records(&a, 16, 2000, 1),
            ),
            seed(
                "KITTI 00/000198.bin, every 50th point",
                "kitti",
                records(&b, 16, 2000, 50),
            ),
        ],
        run: run_cloud,
    }
}

fn xyz32_target() -> Target {
    let a = sample("kitti07_keyframes/000000/points.bin");
    let b = sample("kitti07_keyframes/000003/points.bin");
    Target {
        name: "xyz32",
        file: "points.xyz32",
        seeds: vec![
            seed(
                "KITTI 07 keyframe 000000, first 2000 points",
                "xyz32",
                records(&a, 12, 2000, 1),
            ),
            seed(
                "KITTI 07 keyframe 000003, every 10th point",
                "xyz32",
                records(&b, 12, 2000, 10),
            ),
        ],
        run: run_cloud,
    }
}

fn pcd_target(name: &'static str, encoding: PcdEncoding) -> Target {
    let p = Path::new("seed.pcd");
    let nclt = every(&real_nclt_cloud(), 47, 500);
    let kitti = every(&real_kitti_cloud("000095"), 241, 500);
    let bare = PointCloud::from_points(kitti.points.clone());
    let mut seeds = vec![
        seed(
            "real NCLT points (x y z intensity ring), written by encode_pcd",
            "pcd",
            encode_pcd(&nclt, encoding, p).expect("encode pcd"),
        ),
        seed(
            "real KITTI 00/000095 points (x y z intensity), written by encode_pcd",
            "pcd",
            encode_pcd(&kitti, encoding, p).expect("encode pcd"),
        ),
        seed(
            "real KITTI 00/000095 points (x y z), written by encode_pcd",
            "pcd",
            encode_pcd(&bare, encoding, p).expect("encode pcd"),
        ),
    ];
    if encoding == PcdEncoding::Ascii {
        // The hand-written headers of src/cloud/pcd.rs' tests: fields in any order and type, packed rgb.
        seeds.push(seed(
            "reordered fields (src/cloud/pcd.rs test)",
            "pcd",
            b"# .PCD v0.7\nVERSION 0.7\nFIELDS ring z reflectivity y x\nSIZE 1 8 2 4 4\nTYPE U F U F F\n\
              COUNT 1 1 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n3 1.5 200 2 1\n7 -4 10 5 4\n"
                .to_vec(),
        ));
        seeds.push(seed(
            "packed rgb (src/cloud/pcd.rs test)",
            "pcd",
            b"VERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 1\nHEIGHT 1\n\
              POINTS 1\nDATA ascii\n1 2 3 2.3418052e-38\n"
                .to_vec(),
        ));
    }
    Target {
        name,
        file: "scan.pcd",
        seeds,
        run: run_cloud,
    }
}

/// The real small_gicp PLY (CloudCompare's binary header) cut to its first `n` vertices.
fn small_gicp_prefix(n: usize) -> Vec<u8> {
    let raw = sample("small_gicp/source.ply");
    let end = raw
        .windows(11)
        .position(|w| w == b"end_header\n")
        .expect("PLY header")
        + 11;
    let header = String::from_utf8(raw[..end].to_vec()).expect("ASCII header");
    let count_line = header
        .lines()
        .find(|l| l.starts_with("element vertex "))
        .expect("vertex element");
    let total: usize = count_line["element vertex ".len()..]
        .trim()
        .parse()
        .expect("vertex count");
    let stride = (raw.len() - end) / total;
    assert_eq!(stride * total, raw.len() - end, "fixed-size vertices");
    let mut out = header
        .replace(count_line, &format!("element vertex {n}"))
        .into_bytes();
    out.extend_from_slice(&raw[end..end + n * stride]);
    out
}

fn ply_target() -> Target {
    let p = Path::new("seed.ply");
    let nclt = every(&real_nclt_cloud(), 31, 600);
    Target {
        name: "ply",
        file: "scan.ply",
        seeds: vec![
            seed(
                "small_gicp source.ply (CloudCompare binary), first 1500 vertices",
                "ply",
                small_gicp_prefix(1500),
            ),
            seed(
                "real NCLT points as ASCII PLY, written by encode_ply",
                "ply",
                encode_ply(&every(&nclt, 3, 200), true, p).expect("encode ply"),
            ),
            seed(
                "real NCLT points as binary PLY, written by encode_ply",
                "ply",
                encode_ply(&nclt, false, p).expect("encode ply"),
            ),
            seed(
                "double coordinates and a face element (src/cloud/ply.rs test)",
                "ply",
                b"ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nproperty double y\n\
                  property double z\nproperty uchar scalar_Intensity\nelement face 1\n\
                  property list uchar int vertex_indices\nend_header\n1 2 3 9\n4 5 6 10\n2 0 1\n"
                    .to_vec(),
            ),
        ],
        run: run_cloud,
    }
}

// Dataset text files.

fn kitti_poses(lines: usize) -> Vec<Pose> {
    let text = String::from_utf8(sample("kitti/poses/00.txt")).expect("text");
    text.lines()
        .take(lines)
        .map(|l| {
            let v: Vec<f64> = l
                .split_whitespace()
                .map(|t| t.parse().expect("number"))
                .collect();
            pose_from_3x4(&v.try_into().expect("12 numbers")).expect("pose")
        })
        .collect()
}

fn trajectory_outcome(
    path: &Path,
    r: Result<(mcl_dlf::geometry::Trajectory, usize), mcl_dlf::dataset::DatasetError>,
) -> Outcome {
    match r {
        Ok((t, dropped)) => match poses_check(t.poses()) {
            Some(broken) => broken,
            None => Outcome::Accepted(format!(
                "{} poses, dropped {}",
                bucket(t.len()),
                dropped > 0
            )),
        },
        Err(e) => rejection(path, e.to_string()),
    }
}

/// Poses must be finite with a unit quaternion.
fn poses_check(poses: &[Pose]) -> Option<Outcome> {
    poses
        .iter()
        .position(|p| {
            let q = p.rotation.quaternion();
            !(p.translation.vector.iter().all(|v| v.is_finite())
                && q.coords.iter().all(|v| v.is_finite())
                && (q.norm() - 1.0).abs() < 1e-6)
        })
        .map(|i| {
            Outcome::Broken(format!(
                "pose {i} is not finite or its quaternion is not a unit one: {:?}",
                poses[i]
            ))
        })
}

fn run_dataset(tag: &str, path: &Path, _bytes: &[u8]) -> Outcome {
    match tag {
        "nclt" => trajectory_outcome(path, nclt::read_pose_csv(path, true)),
        "umh" => trajectory_outcome(path, umh::read_pose_csv(path)),
        "kitti-poses" => match kitti::read_poses(path) {
            Ok(p) => poses_check(&p)
                .unwrap_or_else(|| Outcome::Accepted(format!("{} poses", bucket(p.len())))),
            Err(e) => rejection(path, e.to_string()),
        },
        "kitti-calib" => match kitti::read_calib_tr(path) {
            Ok(p) => poses_check(&[p]).unwrap_or_else(|| Outcome::Accepted("calibration".into())),
            Err(e) => rejection(path, e.to_string()),
        },
        "kitti-times" => match kitti::read_times(path) {
            Ok(t) => Outcome::Accepted(format!("{} times", bucket(t.len()))),
            Err(e) => rejection(path, e.to_string()),
        },
        other => Outcome::Broken(format!("unknown tag {other}")),
    }
}

fn dataset_target() -> Target {
    let poses = kitti_poses(60);
    let mut gt = String::new();
    for (i, p) in poses.iter().enumerate() {
        let [x, y, z, r, pi, h] = xyz_rpy_from_pose(p);
        if i == 7 {
            // NCLT ground truth has rows of NaN; they are dropped and counted.
            gt.push_str(&format!(
                "{},nan,nan,nan,nan,nan,nan\n",
                1_326_652_795_280_148u64 + i as u64 * 100_000
            ));
        }
        gt.push_str(&format!(
            "{},{x:.6},{y:.6},{z:.6},{r:.6},{pi:.6},{h:.6}\n",
            1_326_652_795_280_148u64 + i as u64 * 100_000
        ));
    }
    let mut odom = String::new();
    for (i, p) in poses.iter().enumerate().step_by(3) {
        let rel = poses[0].inverse() * p;
        let [x, y, z, r, pi, h] = xyz_rpy_from_pose(&rel);
        odom.push_str(&format!(
            "{}, {x:.9}, {y:.9}, {z:.9}, {r:.9}, {pi:.9}, {h:.9}\n",
            1_326_652_795_280_148u64 + i as u64 * 10_000
        ));
    }
    let mut umh = String::from("#timestamp [ns],x,y,z,qx,qy,qz,qw\n");
    for (i, p) in poses.iter().enumerate() {
        let t = p.translation.vector;
        let q = p.rotation.quaternion();
        umh.push_str(&format!(
            "{},{},{},{},{},{},{},{}\n",
            1_650_000_000_000_000_000u64 + i as u64 * 100_000_000,
            t.x,
            t.y,
            t.z,
            q.i,
            q.j,
            q.k,
            q.w
        ));
    }
    let kitti_text = String::from_utf8(sample("kitti/poses/00.txt")).expect("text");
    let kitti_prefix: String = kitti_text
        .lines()
        .take(60)
        .map(|l| format!("{l}\n"))
        .collect();
    let times: String = (0..60)
        .map(|i| format!("{:.6e}\n", i as f64 * 0.103_664))
        .collect();
    Target {
        name: "dataset-csv",
        file: "data.csv",
        seeds: vec![
            seed(
                "NCLT ground-truth CSV from the real KITTI 00 poses (with a NaN row)",
                "nclt",
                gt.into_bytes(),
            ),
            seed(
                "NCLT odometry CSV from the real KITTI 00 poses",
                "nclt",
                odom.into_bytes(),
            ),
            seed(
                "UMH data.csv from the real KITTI 00 poses",
                "umh",
                umh.into_bytes(),
            ),
            seed(
                "KITTI poses/00.txt, first 60 lines",
                "kitti-poses",
                kitti_prefix.into_bytes(),
            ),
            seed(
                "KITTI sequences/00/calib.txt",
                "kitti-calib",
                sample("kitti/sequences/00/calib.txt"),
            ),
            seed(
                "KITTI times.txt at the real scan period",
                "kitti-times",
                times.into_bytes(),
            ),
        ],
        run: run_dataset,
    }
}

// The map file.

fn map_seed_data(calibrated: bool) -> MapData {
    let all = kitti_poses(200);
    let frames = ["000094", "000095", "000198", "000199"];
    let mut nodes = Vec::new();
    let mut descriptors = Vec::new();
    let mut offsets = vec![0u64];
    let mut points = Vec::new();
    for (k, frame) in frames.iter().enumerate() {
        let pose = all[frame.parse::<usize>().expect("frame")];
        let t = pose.translation.vector;
        nodes.push(MapNode {
            x: t.x,
            y: t.z,
            z: t.y,
            yaw: yaw_of(&pose),
            roll: 0.0,
            pitch: 0.0,
            drive: (k / 2) as u32,
            stamp_ns: frame.parse::<i64>().expect("frame") * 100_000_000,
        });
        let cloud = real_kitti_cloud(frame);
        let near: Vec<usize> = (0..cloud.len())
            .filter(|&i| (2.0..40.0).contains(&cloud.points[i].coords.norm()))
            .step_by(400)
            .collect();
        let cloud = cloud.select(&near);
        // A ring key: mean height in 20 range bands.
        let mut sum = [0.0f32; 20];
        let mut n = [0u32; 20];
        for p in &cloud.points {
            let band = ((p.coords.xy().norm() / 2.0) as usize).min(19);
            sum[band] += p.z;
            n[band] += 1;
        }
        descriptors.extend((0..20).map(|b| if n[b] > 0 { sum[b] / n[b] as f32 } else { 0.0 }));
        let (cm, _) = encode_cloud(&cloud);
        offsets.push(offsets.last().copied().unwrap_or(0) + (cm.len() / 3) as u64);
        points.extend(cm);
    }
    let fine_calibration = calibrated.then(|| {
        let s = |fitness: f32| PairScore {
            fitness,
            rmse: 0.05,
            inliers: 900,
        };
        FineCalibration {
            correct_within_m: 1.0,
            guess_offset_m: 1.0,
            guess_yaw_deg: 5.0,
            methods: vec![MethodCalibration::from_scores(
                "icp",
                Criterion::Fitness,
                0.01,
                (2, 1),
                vec![s(0.7), s(0.66)],
                vec![s(0.31)],
            )],
        }
    });
    MapData {
        meta: MapMeta {
            weights_id: "scancontext-20".into(),
            descriptor_kind: DescriptorKind::Scancontext,
            spacing: 1.0,
            preprocess: Preprocess::default(),
            drives: vec!["kitti00-a".into(), "kitti00-b".into()],
            fine_calibration,
        },
        nodes,
        descriptor_dim: 20,
        descriptors,
        cloud_offsets: offsets,
        cloud_points: points,
    }
}

/// Recomputes the checksums of a (mutated) map and writes them over the header's values, where the header still
/// holds them: the data checksum (`checksum`) and, when the header still parses, the metadata checksum
/// (`checksum_meta`, the CRC-32 of the other metadata keys and values in key order, NUL-terminated; recomputed
/// here independently of the reader). The mutation then reaches the checks behind the checksums.
fn restamp_checksum(bytes: &mut [u8]) {
    let Some(n) = bytes
        .get(..8)
        .map(|h| u64::from_le_bytes(h.try_into().unwrap_or([0; 8])))
    else {
        return;
    };
    let Some(start) = usize::try_from(n).ok().and_then(|n| n.checked_add(8)) else {
        return;
    };
    if start > bytes.len() {
        return;
    }
    let data_sum = format!("{:08x}", crc32fast::hash(&bytes[start..]));
    let meta_sum = serde_json::from_slice::<serde_json::Value>(&bytes[8..start])
        .ok()
        .and_then(|h| {
            let md = h.get("__metadata__")?.as_object()?.clone();
            let mut keys: Vec<&String> = md
                .keys()
                .filter(|k| !matches!(k.as_str(), "checksum" | "checksum_meta"))
                .collect();
            keys.sort();
            let mut c = crc32fast::Hasher::new();
            for k in keys {
                c.update(k.as_bytes());
                c.update(b"\0");
                c.update(md[k].as_str()?.as_bytes());
                c.update(b"\0");
            }
            Some(format!("{:08x}", c.finalize()))
        });
    for (key, sum) in [
        (&b"\"checksum\":\"crc32:"[..], Some(data_sum)),
        (&b"\"checksum_meta\":\"crc32:"[..], meta_sum),
    ] {
        let Some(sum) = sum else { continue };
        let header = &bytes[8..start];
        if let Some(at) = header.windows(key.len()).position(|w| w == key) {
            let at = 8 + at + key.len();
            if at + 8 <= start {
                bytes[at..at + 8].copy_from_slice(sum.as_bytes());
            }
        }
    }
}

fn map_outcome(path: &Path, bytes: Vec<u8>) -> Outcome {
    match Map::from_bytes(path, bytes) {
        Ok(m) => {
            let finite = m
                .nodes()
                .iter()
                .all(|n| [n.x, n.y, n.z, n.yaw].iter().all(|v| v.is_finite()));
            if !finite {
                return Outcome::Broken("a map with a non-finite node pose was accepted".into());
            }
            for i in 0..m.len() {
                match m.descriptor(i) {
                    Ok(d) if d.iter().all(|v| v.is_finite()) && d.len() == m.descriptor_dim() => {}
                    other => return Outcome::Broken(format!("descriptor {i}: {other:?}")),
                }
                match m.node_cloud(i) {
                    Ok(c) if c.points.iter().all(|p| p.iter().all(|v| v.is_finite())) => {}
                    other => return Outcome::Broken(format!("node cloud {i}: {other:?}")),
                }
            }
            let mcl = match m.nodes_for_mcl() {
                Ok(_) => "ok".to_string(),
                Err(e) => format!("refused: {}", class_of(path, &e.to_string())),
            };
            Outcome::Accepted(format!(
                "{} nodes, calibration {}, nodes_for_mcl {mcl}",
                bucket(m.len()),
                m.meta().fine_calibration.is_some()
            ))
        }
        Err(e) => rejection(path, e.to_string()),
    }
}

fn run_map(tag: &str, path: &Path, bytes: &[u8]) -> Outcome {
    let mut bytes = bytes.to_vec();
    if tag == "restamp" {
        restamp_checksum(&mut bytes);
    }
    map_outcome(path, bytes)
}

fn map_target(name: &'static str, tag: &'static str) -> Target {
    let p = Path::new("seed.map.safetensors");
    Target {
        name,
        file: "map.safetensors",
        seeds: vec![
            seed(
                "4-node map of the real KITTI 00 scans, calibrated, written by map_bytes",
                tag,
                map_bytes(p, &map_seed_data(true)).expect("map bytes"),
            ),
            seed(
                "4-node map of the real KITTI 00 scans, written by map_bytes",
                tag,
                map_bytes(p, &map_seed_data(false)).expect("map bytes"),
            ),
        ],
        run: run_map,
    }
}

// Network weights.

/// The shipped tiny model's small tensors (and its metadata) as a small safetensors file: `weights::read`
/// accepts it, `load_any` refuses it as incomplete.
fn small_weights() -> Vec<u8> {
    let bytes = read(WEIGHTS);
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("shipped weights");
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).expect("header");
    let md = header.metadata().clone();
    let mut views = st.tensors();
    views.sort_by(|a, b| a.0.cmp(&b.0));
    let small: Vec<_> = views
        .into_iter()
        .filter(|(_, v)| v.data().len() <= 1024)
        .take(24)
        .collect();
    assert!(small.len() >= 10, "small tensors of the shipped model");
    safetensors::serialize(small, md).expect("serialize")
}

fn run_weights(_tag: &str, path: &Path, _bytes: &[u8]) -> Outcome {
    match weights::read(path) {
        Ok((info, tensors)) => {
            let orientation = info.orientation().is_ok();
            let load = match weights::load_any(path) {
                Ok(_) => "loaded".to_string(),
                Err(e) => class_of(path, &e.to_string()),
            };
            Outcome::Accepted(format!(
                "{} tensors, orientation ok {orientation}, load_any: {load}",
                bucket(tensors.len())
            ))
        }
        Err(e) => rejection(path, e.to_string()),
    }
}

fn weights_target() -> Target {
    Target {
        name: "weights",
        file: "w.safetensors",
        seeds: vec![seed(
            "models/minkunext-tiny-sim.safetensors: its first 24 tensors (by name) of at most 1 KiB",
            "weights",
            small_weights(),
        )],
        run: run_weights,
    }
}

fn run_pth(_tag: &str, path: &Path, _bytes: &[u8]) -> Outcome {
    match pth::read_pth_checkpoint(path) {
        Ok(ck) => {
            let n = ck.tensors.len();
            let import = match MinkUNeXt::from_state_dict(MinkConfig::Tiny, ck.tensors) {
                Ok(_) => "imported".to_string(),
                Err(e) => class_of(path, &e.to_string()),
            };
            Outcome::Accepted(format!(
                "{} tensors, nested {}, prefix {}, import: {import}",
                bucket(n),
                ck.nested_key.is_some(),
                ck.stripped_prefix
            ))
        }
        Err(e) => rejection(path, e.to_string()),
    }
}

fn pth_target() -> Target {
    let fixture = |name: &str| read(Path::new(FIXTURES).join(name));
    let refused = |name: &str| Seed {
        expect_ok: false,
        ..seed(
            format!("tests/fixtures/{name} (refused as it is)"),
            "pth",
            fixture(name),
        )
    };
    Target {
        name: "pth",
        file: "ckpt.pth",
        seeds: vec![
            seed(
                "tests/fixtures/minkunext_tiny_nested.pth",
                "pth",
                fixture("minkunext_tiny_nested.pth"),
            ),
            seed(
                "tests/fixtures/pth_misc.pth",
                "pth",
                fixture("pth_misc.pth"),
            ),
            refused("pth_no_tensors.pth"),
            refused("pth_list.pth"),
        ],
        run: run_pth,
    }
}

// The daemon's configuration.

fn run_config(_tag: &str, path: &Path, _bytes: &[u8]) -> Outcome {
    match ServiceConfig::load(Some(path)) {
        Ok(c) => Outcome::Accepted(format!(
            "robots {}, weights {}, metrics {}",
            bucket(c.robots.len()),
            c.weights.is_some(),
            c.metrics.listen.is_some()
        )),
        Err(e) => rejection(path, e.to_string()),
    }
}

fn config_target() -> Target {
    Target {
        name: "config",
        file: "mcl-dlf.toml",
        seeds: vec![
            seed("config/mcl-dlf.toml", "config", read(CONFIG)),
            seed(
                "a config with robots and a metrics endpoint",
                "config",
                b"state_dir = \"state\"\nworkers = 2\n\n[map]\npath = \"campus.map.safetensors\"\n\n[ipc]\n\
                  max_points = 120000\n\n[[robots]]\nid = \"r1\"\n\n[[robots]]\nid = \"r2\"\n\n[metrics]\n\
                  listen = \"127.0.0.1:9464\"\n"
                    .to_vec(),
            ),
        ],
        run: run_config,
    }
}

// Wire messages, decoded from raw bytes with the proto crate's public API.

/// Wire types whose every bit pattern is a valid value (the proto crate carries enums as `u32` for exactly this).
///
/// # Safety
/// Only for `#[repr(C)]` types made of integers, floats and arrays of them.
unsafe trait AnyBits: Copy {}
// SAFETY: integers, floats, byte arrays and nested such structs only (proto/src/lib.rs).
unsafe impl AnyBits for ScanHeader {}
// SAFETY: as above.
unsafe impl AnyBits for LidarPoint {}
// SAFETY: as above.
unsafe impl AnyBits for Odometry {}
// SAFETY: as above.
unsafe impl AnyBits for ControlRequest {}
// SAFETY: as above.
unsafe impl AnyBits for ControlResponse {}

/// The value in the first `size_of::<T>()` bytes, as a receiver sees it in shared memory.
fn decode<T: AnyBits>(bytes: &[u8]) -> Option<T> {
    if bytes.len() < std::mem::size_of::<T>() {
        return None;
    }
    // SAFETY: the length is checked, the read is unaligned-safe, and every bit pattern is a valid `T` (AnyBits).
    Some(unsafe { std::ptr::read_unaligned(bytes.as_ptr().cast::<T>()) })
}

/// The bytes of a message built field by field in zeroed, aligned memory (padding, if any, stays zero).
fn encode<T: AnyBits>(fill: impl FnOnce(&mut T)) -> Vec<u8> {
    let size = std::mem::size_of::<T>();
    assert!(std::mem::align_of::<T>() <= 8);
    let mut words = vec![0u64; size.div_ceil(8)];
    // SAFETY: the buffer is 8-aligned and large enough, and all-zero bytes are a valid `T` (AnyBits).
    fill(unsafe { &mut *words.as_mut_ptr().cast::<T>() });
    words
        .iter()
        .flat_map(|w| w.to_ne_bytes())
        .take(size)
        .collect()
}

fn check_id(id: &RobotId) -> Result<(), Outcome> {
    if let Err(e) = id.validate() {
        return Err(Outcome::Rejected(format!("robot id: {e}")));
    }
    // A valid id round-trips through its text and names its services.
    if RobotId::new(id.as_str()) != Ok(*id) {
        return Err(Outcome::Broken(format!(
            "valid id {id:?} does not round-trip through as_str"
        )));
    }
    let name = robot_service_name(id, Topic::Scan);
    if !name.contains(id.as_str()) {
        return Err(Outcome::Broken(format!(
            "service name {name:?} lacks the id"
        )));
    }
    Ok(())
}

fn check_pose(p: &WirePose) -> Result<(), Outcome> {
    if !p.is_valid() {
        return Err(Outcome::Rejected(ErrorCode::InvalidPose.as_str().into()));
    }
    let n: f64 = p.orientation.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !(n.is_finite() && n > 0.0 && p.orientation.iter().all(|v| (v / n).is_finite())) {
        return Err(Outcome::Broken(format!(
            "is_valid accepted an unnormalisable pose {p:?}"
        )));
    }
    Ok(())
}

fn check_header(h: &Header) -> Result<(), Outcome> {
    if h.protocol_version != PROTOCOL_VERSION {
        return Err(Outcome::Rejected(
            ErrorCode::ProtocolVersionMismatch.as_str().into(),
        ));
    }
    if h.reserved != 0 {
        return Err(Outcome::Rejected(
            ErrorCode::MalformedMessage.as_str().into(),
        ));
    }
    check_id(&h.robot_id)
}

fn wire(tag: &str, bytes: &[u8]) -> Result<String, Outcome> {
    let short = |what: &str| {
        Outcome::Rejected(format!(
            "{what}: {} bytes is shorter than the message",
            bytes.len()
        ))
    };
    match tag {
        "scan" => {
            let h: ScanHeader = decode(bytes).ok_or_else(|| short("scan header"))?;
            check_header(&h.header)?;
            check_pose(&h.sensor_pose)?;
            let body = &bytes[std::mem::size_of::<ScanHeader>()..];
            let points: Vec<LidarPoint> = body
                .chunks_exact(std::mem::size_of::<LidarPoint>())
                .filter_map(decode::<LidarPoint>)
                .collect();
            if points.is_empty() {
                return Err(Outcome::Rejected(ErrorCode::EmptyScan.as_str().into()));
            }
            if !points
                .iter()
                .all(|p| [p.x, p.y, p.z, p.intensity].iter().all(|v| v.is_finite()))
            {
                return Err(Outcome::Rejected(ErrorCode::NonFinitePoint.as_str().into()));
            }
            Ok(format!("scan of {} points", bucket(points.len())))
        }
        "odom" => {
            let o: Odometry = decode(bytes).ok_or_else(|| short("odometry"))?;
            check_header(&o.header)?;
            if o.reserved != 0
                || o.flags & !(mcl_dlf_proto::ODOM_HAS_TWIST | mcl_dlf_proto::ODOM_HAS_COVARIANCE)
                    != 0
            {
                return Err(Outcome::Rejected(
                    ErrorCode::MalformedMessage.as_str().into(),
                ));
            }
            check_pose(&o.pose)?;
            Ok(format!("odometry, flags {}", o.flags))
        }
        "request" => {
            let r: ControlRequest = decode(bytes).ok_or_else(|| short("control request"))?;
            if r.protocol_version != PROTOCOL_VERSION {
                return Err(Outcome::Rejected(
                    ErrorCode::ProtocolVersionMismatch.as_str().into(),
                ));
            }
            let kind = RequestKind::from_u32(r.kind).ok_or_else(|| {
                Outcome::Rejected(format!(
                    "{}: kind {}",
                    ErrorCode::UnknownRequest.as_str(),
                    r.kind
                ))
            })?;
            let status_all =
                kind == RequestKind::Status && r.robot_id.bytes.iter().all(|&b| b == 0);
            if !status_all {
                check_id(&r.robot_id)?;
            }
            if kind == RequestKind::SetPoseHint {
                check_pose(&r.pose)?;
            }
            Ok(format!("{kind:?}"))
        }
        "response" => {
            let r: ControlResponse = decode(bytes).ok_or_else(|| short("control response"))?;
            let code = ErrorCode::from_u32(r.error)
                .ok_or_else(|| Outcome::Rejected(format!("unknown error code {}", r.error)))?;
            let entries = r.robot_entries();
            if entries.len() > MAX_STATUS_ROBOTS || entries.len() > r.robot_count as usize {
                return Err(Outcome::Broken(format!(
                    "{} entries for robot_count {}",
                    entries.len(),
                    r.robot_count
                )));
            }
            let (map_id, weights_id) = (r.map_id_str(), r.weights_id_str());
            let statuses: BTreeSet<_> = entries
                .iter()
                .map(|e| WireStatus::from_u32(e.status).is_some())
                .collect();
            for e in entries {
                let _ = e.robot_id.as_str();
            }
            if code != ErrorCode::Ok {
                return Err(Outcome::Rejected(format!(
                    "daemon answered {}",
                    code.as_str()
                )));
            }
            Ok(format!(
                "{} entries, ids {} {}, known statuses {statuses:?}",
                bucket(entries.len()),
                bucket(map_id.len()),
                bucket(weights_id.len())
            ))
        }
        other => Err(Outcome::Broken(format!("unknown tag {other}"))),
    }
}

fn run_wire(tag: &str, _path: &Path, bytes: &[u8]) -> Outcome {
    match wire(tag, bytes) {
        Ok(class) => Outcome::Accepted(class),
        Err(o) => o,
    }
}

fn wire_pose(p: &Pose) -> WirePose {
    let t = p.translation.vector;
    let q = p.rotation.quaternion();
    WirePose {
        position: [t.x, t.y, t.z],
        orientation: [q.i, q.j, q.k, q.w],
    }
}

fn wire_target() -> Target {
    let id = RobotId::new("r1").expect("id");
    let poses = kitti_poses(3);
    let pose = wire_pose(&poses[2]);
    let cloud = every(
        &mcl_dlf::cloud::nclt::nclt_to_rep103_points(&real_nclt_cloud()),
        97,
        200,
    );
    let mut scan = encode::<ScanHeader>(|h| {
        h.header.protocol_version = PROTOCOL_VERSION;
        h.header.robot_id = id;
        h.header.seq = 17;
        h.header.stamp_ns = 1_326_652_795_280_148_000;
        h.sensor_pose = WirePose::IDENTITY;
    });
    for (i, p) in cloud.points.iter().enumerate() {
        scan.extend(encode::<LidarPoint>(|l| {
            (l.x, l.y, l.z) = (p.x, p.y, p.z);
            l.intensity = cloud.intensity.as_ref().map_or(0.0, |v| v[i]);
        }));
    }
    let odom = encode::<Odometry>(|o| {
        o.header.protocol_version = PROTOCOL_VERSION;
        o.header.robot_id = id;
        o.header.seq = 4;
        o.header.stamp_ns = 1_326_652_795_300_000_000;
        o.flags = mcl_dlf_proto::ODOM_HAS_TWIST | mcl_dlf_proto::ODOM_HAS_COVARIANCE;
        o.pose = pose;
        o.twist = [0.5, 0.0, 0.0, 0.0, 0.0, 0.01];
        for k in 0..6 {
            o.covariance[7 * k] = 0.01;
        }
    });
    let request = |kind: RequestKind| {
        encode::<ControlRequest>(|r| {
            r.protocol_version = PROTOCOL_VERSION;
            r.kind = kind as u32;
            r.robot_id = id;
            r.request_id = 99;
            r.pose = pose;
            r.sigma_xy = 2.0;
            r.sigma_yaw = 0.3;
        })
    };
    let response = encode::<ControlResponse>(|r| {
        r.protocol_version = PROTOCOL_VERSION;
        r.kind = RequestKind::Status as u32;
        r.robot_count = 1;
        r.request_id = 99;
        r.robots_total = 1;
        r.map_id = mcl_dlf_proto::pack_id_string("kitti00-scancontext");
        r.weights_id = mcl_dlf_proto::pack_id_string("scancontext-20");
        r.robots[0].robot_id = id;
        r.robots[0].status = WireStatus::Tracking as u32;
        r.robots[0].pose = pose;
        r.robots[0].updates = 12;
    });
    Target {
        name: "wire",
        file: "message.bin",
        seeds: vec![
            seed(
                "ScanHeader + 200 LidarPoints of the real NCLT scan (REP-103)",
                "scan",
                scan,
            ),
            seed(
                "Odometry at a real KITTI 00 pose, with twist and covariance",
                "odom",
                odom,
            ),
            seed(
                "ControlRequest SetPoseHint",
                "request",
                request(RequestKind::SetPoseHint),
            ),
            seed(
                "ControlRequest Register",
                "request",
                request(RequestKind::Register),
            ),
            seed("ControlResponse to a status request", "response", response),
        ],
        run: run_wire,
    }
}

// The state file, as a restart reads it (`service::fuzzing::state_file`: `read_state`, then `resume_plan`).

const STATE_MAP: &str = "map:map:2dfc049de4927d0c";

fn run_state(_tag: &str, path: &Path, _bytes: &[u8]) -> Outcome {
    let dir = path.parent().expect("scratch folder");
    match fuzzing::state_file(dir, STATE_MAP) {
        Ok(plan) => {
            let mut priors = 0;
            for (id, prior) in &plan {
                if RobotId::new(id.as_str()).ok() != Some(*id) {
                    return Outcome::Broken(format!("robot id {id:?} does not round-trip"));
                }
                if let Some(p) = prior {
                    let q = p.rotation.quaternion();
                    let finite = p
                        .translation
                        .vector
                        .iter()
                        .chain(q.coords.iter())
                        .all(|v| v.is_finite());
                    if !finite || (q.norm() - 1.0).abs() > 1e-6 {
                        return Outcome::Broken(format!("prior {p:?} is not a finite rigid pose"));
                    }
                    priors += 1;
                }
            }
            Outcome::Accepted(format!(
                "{} robots, {} priors",
                bucket(plan.len()),
                bucket(priors)
            ))
        }
        Err(e) => rejection(path, e),
    }
}

fn state_entry(
    id: &str,
    status: &str,
    pose: [f64; 7],
    token: Option<u64>,
    on_prior: bool,
) -> String {
    let pose: Vec<String> = pose.iter().map(|v| format!("{v:?}")).collect();
    let token = token.map_or(String::new(), |t| {
        format!(",\n      \"session_token\": {t}")
    });
    format!(
        "    {{\n      \"id\": \"{id}\",\n      \"status\": \"{status}\",\n      \"pose\": [{}],\n      \
         \"stamp_ns\": 1738681296144152000,\n      \"updates\": 23{token},\n      \"on_prior\": {on_prior}\n    }}",
        pose.join(", ")
    )
}

fn state_json(map: &str, entries: &[String]) -> Vec<u8> {
    format!(
        "{{\n  \"version\": 1,\n  \"map_id\": \"{map}\",\n  \"weights_id\": \"scancontext-fft8-r20-s60-m80-h2\",\n  \
         \"saved_unix_ns\": 1797868870047438963,\n  \"robots\": [\n{}\n  ]\n}}\n",
        entries.join(",\n")
    )
    .into_bytes()
}

fn state_target() -> Target {
    // Poses and tokens as a chaos run's daemon wrote them (`scripts/chaos.sh`, the demo world).
    let tracked = [
        -46.95050418934407,
        46.95569589197806,
        0.0,
        0.0,
        0.0,
        -0.6048843309772006,
        0.7963133467035853,
    ];
    let prior = [
        93.13206217086713,
        8.059948308338857,
        0.0,
        0.0,
        0.0,
        -0.9510784395222728,
        0.30894951347409255,
    ];
    let three = state_json(
        STATE_MAP,
        &[
            state_entry("c1", "tracking", tracked, Some(12354672668692672258), false),
            state_entry(
                "c2",
                "unconfirmed",
                tracked,
                Some(6315927720112530773),
                false,
            ),
            state_entry("c3", "converging", prior, Some(8103453640040572910), true),
        ],
    );
    let open = state_json(
        STATE_MAP,
        &[state_entry("robot_7", "initializing", prior, None, false)],
    );
    let mut other_map = seed(
        "a state file of another map (refused as it is)",
        "state",
        state_json(
            "map:map:0000000000000000",
            &[state_entry("c1", "tracking", tracked, None, false)],
        ),
    );
    other_map.expect_ok = false;
    Target {
        name: "state",
        file: "robots.json",
        seeds: vec![
            seed(
                "three robots: tracking, unconfirmed, converging on a prior",
                "state",
                three,
            ),
            seed("one configured robot that no client held", "state", open),
            other_map,
        ],
        run: run_state,
    }
}

// Wire messages as the daemon checks them (`service::fuzzing`: `wire::check_scan`, `check_odometry` with the
// localizer's gate, `control::handle`).

fn daemon_wire(tag: &str, bytes: &[u8]) -> Result<String, Outcome> {
    let id = RobotId::new("r1").expect("id");
    let rejected = |code: ErrorCode| Outcome::Rejected(code.as_str().to_string());
    let short = |what: &str| {
        Outcome::Rejected(format!(
            "{what}: {} bytes is shorter than the message",
            bytes.len()
        ))
    };
    match tag {
        "scan" => {
            let header: ScanHeader = decode(bytes).ok_or_else(|| short("scan header"))?;
            let rest = &bytes[std::mem::size_of::<ScanHeader>()..];
            let points: Vec<LidarPoint> = rest
                .chunks_exact(std::mem::size_of::<LidarPoint>())
                .filter_map(decode::<LidarPoint>)
                .collect();
            let cloud = fuzzing::daemon_scan(&header, &points, &id, 1000).map_err(rejected)?;
            if !cloud.points.iter().all(|p| p.iter().all(|v| v.is_finite())) {
                return Err(Outcome::Broken(
                    "a non-finite point reached the worker".into(),
                ));
            }
            if cloud.len() != points.len() || !cloud.is_consistent() {
                return Err(Outcome::Broken("the cloud does not match the scan".into()));
            }
            Ok(format!("scan of {} points", bucket(cloud.len())))
        }
        "odom" => {
            let msgs: Vec<Odometry> = bytes
                .chunks_exact(std::mem::size_of::<Odometry>())
                .filter_map(decode::<Odometry>)
                .collect();
            if msgs.is_empty() {
                return Err(short("odometry"));
            }
            let verdicts = fuzzing::daemon_odometry(&msgs, &id);
            let mut codes = BTreeSet::new();
            for v in &verdicts {
                match v {
                    Ok(p) => {
                        let q = p.rotation.quaternion();
                        let finite = p
                            .translation
                            .vector
                            .iter()
                            .chain(q.coords.iter())
                            .all(|v| v.is_finite());
                        if !finite || (q.norm() - 1.0).abs() > 1e-6 {
                            return Err(Outcome::Broken(format!(
                                "accepted odometry {p:?} is not rigid"
                            )));
                        }
                    }
                    Err(code) => {
                        codes.insert(code.as_str());
                    }
                }
            }
            let accepted = verdicts.iter().filter(|v| v.is_ok()).count();
            if accepted == 0 {
                return Err(Outcome::Rejected(format!("{codes:?}")));
            }
            Ok(format!(
                "{} of {} accepted, refused {codes:?}",
                bucket(accepted),
                bucket(msgs.len())
            ))
        }
        "requests" => {
            let reqs: Vec<ControlRequest> = bytes
                .chunks_exact(std::mem::size_of::<ControlRequest>())
                .filter_map(decode::<ControlRequest>)
                .collect();
            if reqs.is_empty() {
                return Err(short("control request"));
            }
            let answers = fuzzing::daemon_requests(&reqs);
            let mut codes = BTreeSet::new();
            for (req, a) in reqs.iter().zip(&answers) {
                let code = ErrorCode::from_u32(a.error).ok_or_else(|| {
                    Outcome::Broken(format!("unknown error code {} answered", a.error))
                })?;
                if a.protocol_version != PROTOCOL_VERSION || a.request_id != req.request_id {
                    return Err(Outcome::Broken(format!("answer {a:?} to {req:?}")));
                }
                let token_ok = matches!(code, ErrorCode::Ok | ErrorCode::RobotExists)
                    && req.kind == RequestKind::Register as u32;
                if a.session_token != 0 && !token_ok {
                    return Err(Outcome::Broken(format!(
                        "a token answered {}",
                        code.as_str()
                    )));
                }
                codes.insert(code.as_str());
            }
            if !codes.contains("ok") && !codes.contains("robot_exists") {
                return Err(Outcome::Rejected(format!("{codes:?}")));
            }
            Ok(format!(
                "{} requests, answers {codes:?}",
                bucket(reqs.len())
            ))
        }
        other => Err(Outcome::Broken(format!("unknown tag {other}"))),
    }
}

fn run_daemon_wire(tag: &str, _path: &Path, bytes: &[u8]) -> Outcome {
    match daemon_wire(tag, bytes) {
        Ok(class) => Outcome::Accepted(class),
        Err(o) => o,
    }
}

fn daemon_wire_target() -> Target {
    let id = RobotId::new("r1").expect("id");
    let token = fuzzing::TOKEN.get();
    let poses = kitti_poses(6);
    let cloud = every(
        &mcl_dlf::cloud::nclt::nclt_to_rep103_points(&real_nclt_cloud()),
        97,
        200,
    );
    let mut scan = encode::<ScanHeader>(|h| {
        h.header = Header::new(id, 17, 1_326_652_795_280_148_000).with_token(token);
        h.sensor_pose = WirePose::IDENTITY;
    });
    for (i, p) in cloud.points.iter().enumerate() {
        scan.extend(encode::<LidarPoint>(|l| {
            (l.x, l.y, l.z) = (p.x, p.y, p.z);
            l.intensity = cloud.intensity.as_ref().map_or(0.0, |v| v[i]);
        }));
    }
    // Six odometry messages 0.1 s apart along the real KITTI 00 poses.
    let mut odom = Vec::new();
    for (k, p) in poses.iter().enumerate() {
        odom.extend(encode::<Odometry>(|o| {
            o.header = Header::new(
                id,
                4 + k as u64,
                1_326_652_795_300_000_000 + k as i64 * 100_000_000,
            )
            .with_token(token);
            o.flags = mcl_dlf_proto::ODOM_HAS_TWIST;
            o.pose = wire_pose(p);
            o.twist = [0.5, 0.0, 0.0, 0.0, 0.0, 0.01];
        }));
    }
    // A client's session: register, status, a hint with the token it got, reset, unregister.
    let request = |kind: RequestKind, with_token: bool| {
        encode::<ControlRequest>(|r| {
            r.protocol_version = PROTOCOL_VERSION;
            r.kind = kind as u32;
            r.robot_id = id;
            r.request_id = 99;
            r.session_token = if with_token { token } else { 0 };
            r.pose = wire_pose(&poses[2]);
            r.sigma_xy = 2.0;
            r.sigma_yaw = 0.3;
        })
    };
    let session: Vec<u8> = [
        request(RequestKind::Register, false),
        request(RequestKind::Status, false),
        request(RequestKind::SetPoseHint, true),
        request(RequestKind::ResetGlobal, true),
        request(RequestKind::Unregister, true),
    ]
    .concat();
    Target {
        name: "daemon-wire",
        file: "message.bin",
        seeds: vec![
            seed(
                "ScanHeader + 200 LidarPoints of the real NCLT scan, with the session's token",
                "scan",
                scan,
            ),
            seed(
                "six Odometry messages along the real KITTI 00 poses",
                "odom",
                odom,
            ),
            seed(
                "register, status, hint, reset, unregister",
                "requests",
                session,
            ),
        ],
        run: run_daemon_wire,
    }
}

fn target(name: &str) -> Target {
    match name {
        "nclt-sync" => nclt_sync_target(),
        "nclt-hits" => nclt_hits_target(),
        "kitti-bin" => kitti_target(),
        "xyz32" => xyz32_target(),
        "pcd-ascii" => pcd_target("pcd-ascii", PcdEncoding::Ascii),
        "pcd-binary" => pcd_target("pcd-binary", PcdEncoding::Binary),
        "pcd-compressed" => pcd_target("pcd-compressed", PcdEncoding::BinaryCompressed),
        "ply" => ply_target(),
        "dataset-csv" => dataset_target(),
        "map" => map_target("map", "raw"),
        "map-restamped" => map_target("map-restamped", "restamp"),
        "weights" => weights_target(),
        "pth" => pth_target(),
        "config" => config_target(),
        "wire" => wire_target(),
        "state" => state_target(),
        "daemon-wire" => daemon_wire_target(),
        other => panic!("no fuzz target {other:?}"),
    }
}

const TARGETS: [&str; 17] = [
    "nclt-sync",
    "nclt-hits",
    "kitti-bin",
    "xyz32",
    "pcd-ascii",
    "pcd-binary",
    "pcd-compressed",
    "ply",
    "dataset-csv",
    "map",
    "map-restamped",
    "weights",
    "pth",
    "config",
    "wire",
    "state",
    "daemon-wire",
];

// ---------------------------------------------------------------------------------------------------------------
// The harness.

/// An error text reduced to its kind: the path taken out, quoted input shown as `"…"`, every word holding a digit
/// (numbers, hex checksums) as `#`, the first 60 characters.
fn class_of(path: &Path, text: &str) -> String {
    let text = text.replace(&*path.to_string_lossy(), "<file>");
    let mut out = String::new();
    let mut word = String::new();
    let mut in_quote = false;
    let flush = |word: &mut String, out: &mut String| {
        if word.chars().any(|c| c.is_ascii_digit()) {
            out.push('#');
        } else {
            out.push_str(word);
        }
        word.clear();
    };
    for c in text.chars() {
        if in_quote {
            in_quote = c != '"';
            continue;
        }
        if c.is_alphanumeric() || c == '_' || c == '.' {
            word.push(c);
            continue;
        }
        flush(&mut word, &mut out);
        if c == '"' {
            out.push_str("\"…\"");
            in_quote = true;
        } else {
            out.push(c);
        }
        if out.chars().count() >= 60 {
            break;
        }
    }
    flush(&mut word, &mut out);
    out.chars().take(60).collect()
}

/// One execution's verdict, as the harness sees it.
#[derive(Debug, Clone, PartialEq)]
enum Verdict {
    Accepted(String),
    Rejected(String),
    Failed { kind: &'static str, detail: String },
}

struct Exec {
    verdict: Verdict,
    elapsed: Duration,
    largest_alloc: usize,
    contained_panics: usize,
}

/// A folder for one target's inputs (removed when dropped; left behind if the process dies, with the input that
/// killed it).
struct Scratch {
    dir: PathBuf,
}

impl Scratch {
    fn new(target: &str) -> Self {
        let dir =
            std::env::temp_dir().join(format!("mcl-dlf-fuzz-{}-{target}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("scratch folder");
        Scratch { dir }
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Runs one input through a target with every check.
fn execute(t: &Target, tag: &str, input: &[u8], scratch: &Scratch, what: &str) -> Exec {
    install_panic_hook();
    let path = scratch.dir.join(t.file);
    std::fs::write(&path, input).expect("write the input");
    running().insert(
        path.clone(),
        Running {
            what: what.to_string(),
            since: Instant::now(),
        },
    );
    QUIET.with(|q| q.set(true));
    PANICS_SEEN.with(|c| c.set(0));
    LARGEST_ALLOC.with(|c| c.set(0));
    let t0 = Instant::now();
    let result = catch_unwind(AssertUnwindSafe(|| (t.run)(tag, &path, input)));
    let elapsed = t0.elapsed();
    let largest_alloc = LARGEST_ALLOC.with(Cell::get);
    QUIET.with(|q| q.set(false));
    running().remove(&path);
    let panics = PANICS_SEEN.with(Cell::get);
    let fail = |kind, detail| Verdict::Failed { kind, detail };
    let mut verdict = match result {
        Err(_) => fail("panic", LAST_PANIC.with(|l| l.borrow().clone())),
        Ok(Outcome::Broken(why)) => fail("broken promise", why),
        Ok(Outcome::Accepted(class)) => Verdict::Accepted(class),
        Ok(Outcome::Rejected(text)) => Verdict::Rejected(text),
    };
    if !matches!(verdict, Verdict::Failed { .. }) {
        if elapsed > EXEC_LIMIT {
            verdict = fail(
                "too slow",
                format!("{:.2} s (limit {:?})", elapsed.as_secs_f64(), EXEC_LIMIT),
            );
        } else if largest_alloc > alloc_limit(input.len()) {
            verdict = fail(
                "unbounded allocation",
                format!(
                    "one allocation of {largest_alloc} bytes for an input of {} bytes",
                    input.len()
                ),
            );
        }
    }
    let contained_panics = if result_panicked(&verdict) {
        panics - 1
    } else {
        panics
    };
    Exec {
        verdict,
        elapsed,
        largest_alloc,
        contained_panics,
    }
}

fn result_panicked(v: &Verdict) -> bool {
    matches!(v, Verdict::Failed { kind: "panic", .. })
}

/// Shrinks a failing input while it fails the same way (chunk removal, then truncation), within a time budget.
fn minimise(t: &Target, tag: &str, input: &[u8], kind: &str, scratch: &Scratch) -> Vec<u8> {
    let fails = |candidate: &[u8]| {
        matches!(execute(t, tag, candidate, scratch, "minimising").verdict,
            Verdict::Failed { kind: k, .. } if k == kind)
    };
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut best = input.to_vec();
    let mut chunk = best.len() / 2;
    while chunk >= 1 && Instant::now() < deadline {
        let mut at = 0;
        let mut shrunk = false;
        while at + chunk <= best.len() && Instant::now() < deadline {
            let mut candidate = best.clone();
            candidate.drain(at..at + chunk);
            if fails(&candidate) {
                best = candidate;
                shrunk = true;
            } else {
                at += chunk;
            }
        }
        if !shrunk {
            chunk /= 2;
        }
    }
    best
}

#[derive(Default)]
struct Stats {
    execs: usize,
    accepted: usize,
    rejected: usize,
    ok_classes: BTreeSet<String>,
    err_classes: BTreeSet<String>,
    largest_alloc: usize,
    slowest: Duration,
    contained_panics: usize,
    failures: Vec<String>,
    failure_keys: BTreeSet<String>,
    elapsed: Duration,
}

/// Runs `t` for `execs` executions or until `time` has passed (whichever first, but at least `min_execs`), with
/// the mutation seeds of run `run_seed`.
fn fuzz(t: &Target, run_seed: u64, execs: usize, min_execs: usize, time: Duration) -> Stats {
    start_watchdog();
    let scratch = Scratch::new(t.name);
    let mut stats = Stats::default();
    // The unmutated seeds first: the harness must really be calling the reader.
    for s in &t.seeds {
        let e = execute(
            t,
            s.tag,
            &s.bytes,
            &scratch,
            &format!("{} seed {}", t.name, s.name),
        );
        match (&e.verdict, s.expect_ok) {
            (Verdict::Accepted(_), true) | (Verdict::Rejected(_), false) => {}
            (v, _) => panic!(
                "{}: seed {:?} gave {v:?}, expected {}",
                t.name,
                s.name,
                if s.expect_ok { "Ok" } else { "an error" }
            ),
        }
    }
    let t0 = Instant::now();
    for index in 0..execs as u64 {
        if index as usize >= min_execs && t0.elapsed() > time {
            break;
        }
        let mseed = engine::mutation_seed(t.name, run_seed, index);
        let mut rng = Rng::new(mseed);
        let s = rng.pick(&t.seeds);
        let (input, ops) = engine::mutate(&s.bytes, &mut rng);
        let what = format!(
            "{} on seed {:?}, mutation seed {mseed:#018x}",
            t.name, s.name
        );
        let e = execute(t, s.tag, &input, &scratch, &what);
        stats.execs += 1;
        stats.largest_alloc = stats.largest_alloc.max(e.largest_alloc);
        stats.slowest = stats.slowest.max(e.elapsed);
        stats.contained_panics += e.contained_panics;
        match e.verdict {
            Verdict::Accepted(class) => {
                stats.accepted += 1;
                stats.ok_classes.insert(class);
            }
            Verdict::Rejected(text) => {
                stats.rejected += 1;
                stats
                    .err_classes
                    .insert(class_of(&scratch.dir.join(t.file), &text));
            }
            Verdict::Failed { kind, detail } => {
                let key = format!("{kind}: {}", class_of(&scratch.dir.join(t.file), &detail));
                if !stats.failure_keys.insert(key) || stats.failures.len() >= 10 {
                    continue;
                }
                let saved =
                    std::env::temp_dir().join(format!("mcl-dlf-fuzz-{}-{mseed:016x}.bin", t.name));
                let _ = std::fs::write(&saved, &input);
                let small = minimise(t, s.tag, &input, kind, &scratch);
                let small_path = saved.with_extension("min.bin");
                let _ = std::fs::write(&small_path, &small);
                stats.failures.push(format!(
                    "{kind} in target {} (seed {:?}, reader tag {}, run seed {run_seed}, execution {index}, mutation seed {mseed:#018x}, \
                     operators {ops:?}): {detail}\n    input saved as {} ({} bytes), minimised as {} ({} bytes): {:?}",
                    t.name,
                    s.name,
                    s.tag,
                    saved.display(),
                    input.len(),
                    small_path.display(),
                    small.len(),
                    String::from_utf8_lossy(&small[..small.len().min(200)])
                ));
            }
        }
    }
    stats.elapsed = t0.elapsed();
    stats
}

fn smoke(name: &str) {
    let t = target(name);
    let stats = fuzz(&t, 0, SMOKE_EXECS, SMOKE_MIN_EXECS, SMOKE_CAP);
    assert!(
        stats.failures.is_empty(),
        "{} failure(s) in {name}:\n{}",
        stats.failures.len(),
        stats.failures.join("\n")
    );
    assert!(
        stats.execs >= SMOKE_MIN_EXECS,
        "{name}: only {} executions",
        stats.execs
    );
    // Mutations must be rejected often enough that the reader is known to check its input.
    assert!(
        stats.rejected * 50 >= stats.execs && !stats.err_classes.is_empty(),
        "{name}: only {} of {} mutated inputs were rejected",
        stats.rejected,
        stats.execs
    );
    eprintln!(
        "{name}: {} executions in {:.2} s, {} accepted, {} error kinds, {} ok kinds",
        stats.execs,
        stats.elapsed.as_secs_f64(),
        stats.accepted,
        stats.err_classes.len(),
        stats.ok_classes.len()
    );
}

macro_rules! smoke_tests {
    ($($test:ident => $name:literal),* $(,)?) => {
        $(
            #[test]
            fn $test() {
                smoke($name);
            }
        )*
    };
}

smoke_tests! {
    smoke_nclt_sync => "nclt-sync",
    smoke_nclt_hits => "nclt-hits",
    smoke_kitti_bin => "kitti-bin",
    smoke_xyz32 => "xyz32",
    smoke_pcd_ascii => "pcd-ascii",
    smoke_pcd_binary => "pcd-binary",
    smoke_pcd_compressed => "pcd-compressed",
    smoke_ply => "ply",
    smoke_dataset_csv => "dataset-csv",
    smoke_map => "map",
    smoke_map_restamped => "map-restamped",
    smoke_weights => "weights",
    smoke_pth => "pth",
    smoke_config => "config",
    smoke_wire => "wire",
    smoke_state => "state",
    smoke_daemon_wire => "daemon-wire",
}

#[test]
fn every_target_has_a_smoke_test_and_the_engine_is_deterministic() {
    let source = include_str!("fuzz_inputs.rs");
    for name in TARGETS {
        assert!(
            source.contains(&format!("=> \"{name}\"")),
            "no smoke test for {name}"
        );
    }
    let seed_bytes = b"VERSION 0.7\nFIELDS x y z\nPOINTS 12\n".to_vec();
    let run = |index| {
        engine::mutate(
            &seed_bytes,
            &mut Rng::new(engine::mutation_seed("t", 0, index)),
        )
    };
    assert_eq!(run(5), run(5));
    let distinct: BTreeSet<Vec<u8>> = (0..200).map(|i| run(i).0).collect();
    assert!(
        distinct.len() > 150,
        "{} distinct mutants of 200",
        distinct.len()
    );
    assert!(!distinct.contains(&seed_bytes));
}

/// Damage to a map's data section, with nothing fixed up, is always caught by the checksum (format 3).
#[test]
fn map_data_damage_is_always_a_checksum_error() {
    let t = target("map");
    let scratch = Scratch::new("map-checksum");
    for s in &t.seeds {
        let header = 8 + u64::from_le_bytes(s.bytes[..8].try_into().unwrap()) as usize;
        for index in 0..200 {
            let mut rng = Rng::new(engine::mutation_seed("map-checksum", 0, index));
            let mut input = s.bytes.clone();
            let at = header + rng.below(input.len() - header);
            input[at] ^= 1 << rng.below(8);
            match execute(&t, s.tag, &input, &scratch, "map checksum").verdict {
                Verdict::Rejected(text) => assert!(
                    text.contains("map file damaged") && text.contains("checksum"),
                    "byte {at}: {text}"
                ),
                other => panic!("byte {at} of {:?} flipped: {other:?}", s.name),
            }
        }
    }
}

/// The long run: `FUZZ_SECONDS` (default 600) per target, or until `FUZZ_MAX_EXECS` executions, with run seed
/// `FUZZ_SEED` (default 1); prints one row per target.
#[test]
#[ignore = "long: FUZZ_SECONDS per target"]
fn long_fuzz_every_target() {
    let seconds: u64 = std::env::var("FUZZ_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(600);
    // Each run seed explores other inputs (the smoke tests use 0, so a long run with 0 repeats them first).
    let run_seed: u64 = std::env::var("FUZZ_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1);
    // The bar is 10 minutes or 1 M executions: `FUZZ_MAX_EXECS=1000000` ends a fast target there.
    let max_execs: usize = std::env::var("FUZZ_MAX_EXECS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(usize::MAX);
    println!(
        "FUZZ_SEED={run_seed}, FUZZ_SECONDS={seconds} per target, FUZZ_MAX_EXECS={max_execs}\n"
    );
    let only: Option<Vec<String>> = std::env::var("FUZZ_TARGETS")
        .ok()
        .map(|s| s.split(',').map(|t| t.trim().to_string()).collect());
    println!(
        "| target | executions | seconds | executions/s | error kinds | ok kinds | accepted | largest allocation | slowest | contained panics | failures |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    let mut failures = Vec::new();
    for name in TARGETS {
        if only.as_ref().is_some_and(|o| !o.iter().any(|t| t == name)) {
            continue;
        }
        let t = target(name);
        let stats = fuzz(&t, run_seed, max_execs, 1, Duration::from_secs(seconds));
        let secs = stats.elapsed.as_secs_f64();
        println!(
            "| {name} | {} | {secs:.0} | {:.0} | {} | {} | {} ({:.0} %) | {:.0} KiB | {:.0} ms | {} | {} |",
            stats.execs,
            stats.execs as f64 / secs,
            stats.err_classes.len(),
            stats.ok_classes.len(),
            stats.accepted,
            100.0 * stats.accepted as f64 / stats.execs.max(1) as f64,
            stats.largest_alloc as f64 / 1024.0,
            stats.slowest.as_secs_f64() * 1e3,
            stats.contained_panics,
            stats.failures.len()
        );
        if std::env::var_os("FUZZ_VERBOSE").is_some() {
            for c in &stats.err_classes {
                println!("    err: {c}");
            }
            for c in &stats.ok_classes {
                println!("    ok:  {c}");
            }
        }
        failures.extend(stats.failures);
    }
    assert!(
        failures.is_empty(),
        "{} failure(s):\n{}",
        failures.len(),
        failures.join("\n")
    );
}

// ---------------------------------------------------------------------------------------------------------------
// Regressions: inputs that once crashed a reader, minimised.

/// Runs one input through `target`'s reader `tag` with every check of the fuzz loop, and expects a clear
/// rejection; returns its text.
fn rejected_cleanly(target_name: &str, tag: &str, input: &[u8]) -> String {
    let t = target(target_name);
    let scratch = Scratch::new(&format!("regression-{target_name}"));
    let e = execute(&t, tag, input, &scratch, "regression");
    match e.verdict {
        Verdict::Rejected(text) => text,
        other => panic!("{target_name}: expected a clean rejection, got {other:?}"),
    }
}

/// pcd-rs summed the fields' COUNTs unchecked: `COUNT 18446744073709551615` overflowed (a panic in a debug build).
#[test]
fn regression_pcd_count_overflow() {
    let input = b"VERSION .7\nFIELDS x y z r\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 18446744073709551615 1 1 1\n\
                  WIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii";
    let class = rejected_cleanly("pcd-ascii", "pcd", input);
    assert!(class.contains("COUNT × SIZE overflows"), "{class}");
}

/// pcd-rs allocated the compressed size a `binary_compressed` header announces (here 0x2f7c2941 bytes, ~800 MB)
/// before reading it, and the uncompressed size (~1.9 GB) before decompressing.
#[test]
fn regression_pcd_compressed_length_words() {
    let input =
        b"VERSION .7\nFIELDS x y z t\nSIZE 4 4 4 4\nTYPE F F F F\nWIDTH 0\nHEIGHT 0\nPOINTS 0\n\
                  DATA binary_compressed\nA)|/\xc0\x1f@@";
    let class = rejected_cleanly("pcd-compressed", "pcd", input);
    assert!(class.contains("compressed size"), "{class}");
}

/// pcd-rs indexed its decompressed data by POINTS × record size: a header announcing more points than were
/// compressed panicked ("range start index out of range").
#[test]
fn regression_pcd_compressed_more_points_than_data() {
    let cloud = PointCloud::from_points(vec![
        nalgebra::Point3::new(1.0, 2.0, 3.0),
        nalgebra::Point3::new(-4.0, 5.5, 0.25),
    ]);
    let good = encode_pcd(&cloud, PcdEncoding::BinaryCompressed, Path::new("t.pcd")).unwrap();
    let text = String::from_utf8_lossy(&good);
    assert!(
        text.contains("WIDTH 2\n") && text.contains("POINTS 2"),
        "{text}"
    );
    let mut bad = Vec::new();
    let mut rest = &good[..];
    for (from, to) in [
        (&b"WIDTH 2\n"[..], &b"WIDTH 9\n"[..]),
        (b"POINTS 2", b"POINTS 9"),
    ] {
        let at = rest.windows(from.len()).position(|w| w == from).unwrap();
        bad.extend_from_slice(&rest[..at]);
        bad.extend_from_slice(to);
        rest = &rest[at + from.len()..];
    }
    bad.extend_from_slice(rest);
    let class = rejected_cleanly("pcd-compressed", "pcd", &bad);
    assert!(class.contains("is not POINTS"), "{class}");
}

/// A UMH quaternion with a component of 1e308 has an infinite norm; normalising it gave a zero "unit"
/// quaternion, which the reader returned as a pose.
#[test]
fn regression_umh_quaternion_too_large_to_normalise() {
    let class = rejected_cleanly("dataset-csv", "umh", b"0,4,8,9,1e308,9,0,6");
    assert!(class.contains("too large to normalise"), "{class}");
}

/// A binary PLY that announces 4,294,967,295 records of an element without properties: each record is 0 bytes, so
/// the parser never reached the end of the file and spun (a hang of the long run: a mutated copy of the binary NCLT
/// seed whose duplicated `element vertex` line lost its properties). Both forms: a second `vertex` element, and an
/// extra element.
#[test]
fn regression_ply_empty_records_without_end() {
    let mut body = Vec::new();
    for v in [1.0f32, 2.0, 3.0] {
        body.extend(v.to_le_bytes());
    }
    for extra in ["element vertex 4294967295\n", "element extra 4294967295\n"] {
        let mut bytes = format!(
            "ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\n\
             property float z\n{extra}end_header\n"
        )
        .into_bytes();
        bytes.extend(&body);
        let t0 = Instant::now();
        let class = rejected_cleanly("ply", "ply", &bytes);
        assert!(class.contains("no properties"), "{class}");
        assert!(t0.elapsed() < Duration::from_secs(1));
    }
}

fn nested_pth() -> Vec<u8> {
    read(Path::new(FIXTURES).join("minkunext_tiny_nested.pth"))
}

/// candle's unpickler allocated a BINUNICODE string's announced length (here 2 GiB) before reading it.
#[test]
fn regression_pth_string_longer_than_the_pickle() {
    let mut bytes = nested_pth();
    // The storage key '0' of the first tensor: BINUNICODE, length 1, "0".
    let at = bytes
        .windows(6)
        .position(|w| w == b"X\x01\x00\x00\x000")
        .expect("a 1-byte string in the fixture's pickle");
    bytes[at + 1..at + 5].copy_from_slice(&0x8000_0001u32.to_le_bytes());
    let class = rejected_cleanly("pth", "pth", &bytes);
    assert!(class.contains("runs past the end of the pickle"), "{class}");
}

/// Zip offsets from the file were added unchecked: a zip64 locator pointing near u64::MAX, or an entry whose
/// zip64 size is u64::MAX, overflowed (a panic in a debug build; a bad slice range in a release one).
#[test]
fn regression_pth_zip64_offsets_near_u64_max() {
    let good = nested_pth();
    let locator = good
        .windows(4)
        .rposition(|w| w == b"PK\x06\x07")
        .expect("zip64 locator");
    let mut bytes = good.clone();
    bytes[locator + 8..locator + 16].copy_from_slice(&(u64::MAX - 1).to_le_bytes());
    let class = rejected_cleanly("pth", "pth", &bytes);
    assert!(class.contains("zip"), "{class}");

    // The last central-directory entry gets a zip64 extra field with size u64::MAX (its 32-bit size 0xFFFFFFFF);
    // everything after it moves by the 12 inserted bytes, so the locator's record offset moves too.
    let mut entry = good
        .windows(4)
        .position(|w| w == b"PK\x01\x02")
        .expect("central directory");
    let (mut last, mut name_len) = (entry, 0);
    while good[entry..].starts_with(b"PK\x01\x02") {
        let u16_at = |o: usize| u16::from_le_bytes([good[o], good[o + 1]]) as usize;
        last = entry;
        name_len = u16_at(entry + 28);
        entry += 46 + name_len + u16_at(entry + 30) + u16_at(entry + 32);
    }
    let mut bytes = good[..last + 46 + name_len].to_vec();
    bytes[last + 20..last + 24].copy_from_slice(&u32::MAX.to_le_bytes());
    bytes[last + 30..last + 32].copy_from_slice(&12u16.to_le_bytes());
    bytes.extend_from_slice(&[1, 0, 8, 0]);
    bytes.extend_from_slice(&u64::MAX.to_le_bytes());
    bytes.extend_from_slice(&good[last + 46 + name_len..]);
    let locator = locator + 12;
    let record = u64::from_le_bytes(bytes[locator + 8..locator + 16].try_into().unwrap());
    bytes[locator + 8..locator + 16].copy_from_slice(&(record + 12).to_le_bytes());
    let class = rejected_cleanly("pth", "pth", &bytes);
    assert!(class.contains("runs past the end of the file"), "{class}");
}

/// The fixes above still read every real file: the full official-layout checkpoint, the real scans whole.
#[test]
fn fixes_keep_the_real_files_readable() {
    let ck =
        pth::read_pth_checkpoint(&Path::new(FIXTURES).join("minkunext_tiny_official.pth")).unwrap();
    assert_eq!(ck.tensors.len(), 171);
    MinkUNeXt::from_state_dict(MinkConfig::Tiny, ck.tensors).unwrap();
    let ply = read_cloud(&Path::new(SAMPLES).join("small_gicp/source.ply"), None).unwrap();
    assert_eq!(ply.cloud.len(), 69_792);
    let cloud = real_kitti_cloud("000199");
    for enc in [
        PcdEncoding::Ascii,
        PcdEncoding::Binary,
        PcdEncoding::BinaryCompressed,
    ] {
        let bytes = encode_pcd(&cloud, enc, Path::new("k.pcd")).unwrap();
        let back = mcl_dlf::cloud::pcd::decode_pcd(&bytes, Path::new("k.pcd")).unwrap();
        assert_eq!(back.len(), cloud.len(), "{enc:?}");
    }
}
