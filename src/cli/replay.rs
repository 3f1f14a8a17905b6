//! `mcl-dlf-replay --dataset DIR --session S --robot R [--rate 1.0|max] --out REPORT [--json]`: streams a
//! recorded drive (NCLT, KITTI or UMH layout) into the running daemon over iceoryx2 — odometry at its own rate
//! (NCLT's 100 Hz file when present, else one message per scan), scans written straight into loaned shared
//! memory — collects the poses the daemon publishes, and writes `results.csv` (one row per fix) and
//! `summary.json` into REPORT. Argument handling, streaming and reporting only.

use clap::Parser;
use mcl_dlf::dataset::{self, Session, nclt};
use mcl_dlf::geometry::{
    Pose, StampNs, Trajectory, planar_error, pose_from_xy_yaw, quat_xyzw, yaw_of,
};
use mcl_dlf_client::Client;
use mcl_dlf_proto::{
    ErrorCode, LidarPoint, PoseEstimate, PoseSource, WireFineMethod, WireFineResult, WirePose,
    WireStatus,
};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

/// Streams a recorded drive into the mcl-dlf daemon and reports the poses it publishes.
#[derive(Parser, Debug)]
#[command(name = "mcl-dlf-replay", version, about)]
pub struct ReplayArgs {
    /// Dataset folder (NCLT root, KITTI root, UMH folder) or the session folder itself.
    #[arg(long)]
    dataset: PathBuf,
    /// Session inside the dataset (NCLT date, KITTI sequence, UMH trajectory); empty: --dataset is the session.
    #[arg(long, default_value = "")]
    session: String,
    /// Robot id to localize as (registered if the daemon does not know it yet).
    #[arg(long)]
    robot: String,
    /// Playback speed: a factor of real time (1.0 = as recorded) or `max`: as fast as the daemon goes, in lock-step
    /// (each scan waits until the daemon has taken up the previous one, or --answer-timeout-s passed).
    #[arg(long, default_value = "1.0")]
    rate: String,
    /// Report folder (results.csv, summary.json).
    #[arg(long)]
    out: PathBuf,
    /// Print the summary as JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Initial-pose hint x,y,yaw (m, m, rad) sent before streaming.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    hint: Option<Vec<f64>>,
    /// Send the ground-truth pose of the first streamed scan as the initial-pose hint (a robot that starts from a
    /// known dock; the crash-recovery runs use it so that every robot is tracking when the daemon is killed).
    #[arg(long, conflicts_with = "hint")]
    hint_ground_truth: bool,
    /// Reset the robot to global localization before streaming (a kidnapped start).
    #[arg(long)]
    reset: bool,
    /// Only N scans (from --start-scan on).
    #[arg(long)]
    max_scans: Option<usize>,
    /// Index of the first scan streamed (a drive resumed mid-way, e.g. after a daemon restart).
    #[arg(long, default_value_t = 0)]
    start_scan: usize,
    /// Write the stream into REPORT instead of sending it (`odometry.csv`, `scans.csv`, `scans/<i>.f32` with
    /// n × 4 little-endian float32 x, y, z, intensity in base_link), for clients in other languages.
    #[arg(long)]
    dump: bool,
    /// Seconds to wait after the last scan for the daemon's last fixes.
    #[arg(long, default_value_t = 3.0)]
    settle_s: f64,
    /// Kidnap the robot: after the fraction AT of the streamed scans, continue from the fraction TO of the drive
    /// without telling the daemon (odometry stays continuous, time runs on), e.g. `0.35,0.65`.
    #[arg(long, value_delimiter = ',', value_name = "AT,TO")]
    kidnap: Option<Vec<f64>>,
    /// Print one JSON line per received fix on stdout (`scan`, `scans`, `status`, `error_m`, `kidnapped`, the
    /// ground truth `gt` x, y and the wall clock `unix_ms`), for a supervising process.
    #[arg(long)]
    progress: bool,
    /// Stream one odometry message per scan (the session's per-scan odometry, what `mcl-dlf eval` feeds its
    /// localizer) instead of NCLT's full-rate file.
    #[arg(long)]
    odometry_per_scan: bool,
    /// With `--rate max`: the longest wait for the daemon to take up a scan, seconds.
    #[arg(long, default_value_t = 10.0)]
    answer_timeout_s: f64,
    /// Keep trying to reach the daemon for this long before giving up, seconds.
    #[arg(long, default_value_t = 0.0)]
    wait_daemon_s: f64,
    /// While streaming, register again after this many seconds without a pose estimate (the daemon restarted and
    /// may not know the robot); the session token keeps it the same robot. 0: never.
    #[arg(long, default_value_t = 2.0)]
    reconnect_s: f64,
    /// How to reach the daemon: `iceoryx2` (on this host) or `zenoh` (from another host, with --connect).
    #[arg(long, value_enum, default_value_t = TransportArg::Iceoryx2)]
    transport: TransportArg,
    /// With --transport zenoh: the endpoint of a zenoh router or of a daemon that listens, e.g.
    /// `tcp/10.0.0.1:7447` (repeat for several).
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
    /// With --transport zenoh: the fleet's key prefix (the daemons' `[zenoh] prefix`).
    #[arg(long, default_value = "mcl-dlf")]
    prefix: String,
    /// With --transport zenoh: how scans are sent: `f32` (lossless, 16 B a point), `f16` (8 B), or
    /// `quantized` (8 B, 5 mm steps).
    #[arg(long, value_enum, default_value_t = EncodingArg::Quantized)]
    encoding: EncodingArg,
    /// With --transport zenoh: do not LZ4-compress the scans' points.
    #[arg(long)]
    no_lz4: bool,
}

/// `--transport`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum TransportArg {
    /// iceoryx2 shared memory, on the daemon's host.
    Iceoryx2,
    /// zenoh, from any host that reaches the fleet.
    Zenoh,
}

/// `--encoding`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum EncodingArg {
    F32,
    F16,
    Quantized,
}

impl ReplayArgs {
    /// The zenoh options of the arguments (checked), or `None` for iceoryx2.
    fn zenoh(&self) -> anyhow::Result<Option<mcl_dlf_client::ZenohOptions>> {
        use mcl_dlf::service::fleet::config::{check_endpoint, check_prefix};
        if self.transport == TransportArg::Iceoryx2 {
            if !self.connect.is_empty() {
                anyhow::bail!("--connect is for --transport zenoh");
            }
            return Ok(None);
        }
        if self.connect.is_empty() {
            anyhow::bail!("--transport zenoh needs --connect tcp/<host>:<port>");
        }
        for e in &self.connect {
            check_endpoint(e).map_err(|r| anyhow::anyhow!("--connect {r}"))?;
        }
        check_prefix(&self.prefix).map_err(|r| anyhow::anyhow!("--prefix {r}"))?;
        Ok(Some(mcl_dlf_client::ZenohOptions {
            connect: self.connect.clone(),
            prefix: self.prefix.clone(),
            encoding: match self.encoding {
                EncodingArg::F32 => mcl_dlf_proto::PointEncoding::F32,
                EncodingArg::F16 => mcl_dlf_proto::PointEncoding::F16,
                EncodingArg::Quantized => mcl_dlf_proto::PointEncoding::Quantized { step_m: 0.005 },
            },
            lz4: !self.no_lz4,
        }))
    }
}

/// The stream: (stamp as sent, order within a stamp: odometry first, event).
type Stream = Vec<(StampNs, u8, Event)>;

/// One message of the stream, in time order.
enum Event {
    Odometry(StampNs, Pose),
    Scan(usize),
}

fn wire(p: &Pose) -> WirePose {
    let q = quat_xyzw(p);
    WirePose {
        position: [p.translation.x, p.translation.y, p.translation.z],
        orientation: q,
    }
}

fn pose_of(e: &PoseEstimate) -> Option<Pose> {
    let [x, y, z, w] = e.pose.orientation;
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
    let t = nalgebra::Translation3::new(e.pose.position[0], e.pose.position[1], e.pose.position[2]);
    let p = Pose::from_parts(t, q);
    p.translation
        .vector
        .iter()
        .all(|v| v.is_finite())
        .then_some(p)
}

/// Writes the stream (odometry in time order, scans with their ground truth) for other clients to replay.
fn dump(out: &Path, session: &Session, events: &[(StampNs, u8, Event)]) -> anyhow::Result<()> {
    std::fs::create_dir_all(out.join("scans"))?;
    let mut odo = std::io::BufWriter::new(std::fs::File::create(out.join("odometry.csv"))?);
    let mut scans = std::io::BufWriter::new(std::fs::File::create(out.join("scans.csv"))?);
    writeln!(odo, "stamp_ns,x,y,z,qx,qy,qz,qw")?;
    writeln!(scans, "index,stamp_ns,points,gt_x,gt_y,gt_yaw")?;
    let (mut n_odo, mut n_scans) = (0usize, 0usize);
    for (stamp, _, ev) in events {
        match ev {
            Event::Odometry(t, p) => {
                let w = wire(p);
                let [x, y, z] = w.position;
                let [qx, qy, qz, qw] = w.orientation;
                writeln!(odo, "{t},{x},{y},{z},{qx},{qy},{qz},{qw}")?;
                n_odo += 1;
            }
            Event::Scan(i) => {
                let cloud = session.read_scan(*i)?;
                let intensity = cloud.intensity.as_deref();
                let mut bytes = Vec::with_capacity(cloud.len() * 16);
                for (k, p) in cloud.points.iter().enumerate() {
                    for v in [p.x, p.y, p.z, intensity.map_or(0.0, |v| v[k])] {
                        bytes.extend_from_slice(&v.to_le_bytes());
                    }
                }
                std::fs::write(out.join("scans").join(format!("{i}.f32")), bytes)?;
                let (gx, gy, gyaw) = session
                    .ground_truth_at(*i)
                    .map_or((f64::NAN, f64::NAN, f64::NAN), |g| {
                        (g.translation.x, g.translation.y, yaw_of(g))
                    });
                writeln!(scans, "{i},{stamp},{},{gx},{gy},{gyaw}", cloud.len())?;
                n_scans += 1;
            }
        }
    }
    odo.flush()?;
    scans.flush()?;
    println!(
        "dumped {} {} and {} odometry message{} of {} to {} (odometry.csv, scans.csv, scans/)",
        n_scans,
        if n_scans == 1 { "scan" } else { "scans" },
        n_odo,
        if n_odo == 1 { "" } else { "s" },
        session.name,
        out.display()
    );
    Ok(())
}

fn open_session(args: &ReplayArgs) -> anyhow::Result<Session> {
    let mut candidates = vec![];
    if args.session.is_empty() {
        candidates.push(args.dataset.clone());
    } else {
        candidates.push(args.dataset.join(&args.session));
        candidates.push(args.dataset.join("sequences").join(&args.session));
    }
    let mut last_err = None;
    for c in &candidates {
        if c.is_dir() {
            match dataset::open(c) {
                Ok(s) => return Ok(s),
                Err(e) => last_err = Some(e),
            }
        }
    }
    match last_err {
        Some(e) => Err(e.into()),
        None => anyhow::bail!(
            "session {:?} not found; tried {}",
            args.session,
            candidates
                .iter()
                .map(|c| c.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

/// The odometry stream: NCLT's full-rate file when there is one (and `full_rate`), else the per-scan odometry.
fn odometry_stream(
    session: &Session,
    span: (StampNs, StampNs),
    full_rate: bool,
) -> anyhow::Result<Vec<(StampNs, Pose)>> {
    if !full_rate {
        return per_scan_odometry(session);
    }
    let mut files = nclt::odometry_candidates(&session.root, &session.name);
    if let Some((root, date)) = nclt::locate(&session.root).ok().flatten() {
        files.extend(nclt::odometry_candidates(&root, &date));
    }
    if session.kind == dataset::DatasetKind::Nclt
        && let Some(file) = files.into_iter().find(|p| p.is_file())
    {
        let (traj, _): (Trajectory, usize) = nclt::read_pose_csv(&file, true)?;
        let out: Vec<(StampNs, Pose)> = traj
            .stamps()
            .iter()
            .zip(traj.poses())
            .filter(|(t, _)| **t >= span.0 && **t <= span.1)
            .map(|(t, p)| (*t, *p))
            .collect();
        if !out.is_empty() {
            return Ok(out);
        }
    }
    per_scan_odometry(session)
}

fn per_scan_odometry(session: &Session) -> anyhow::Result<Vec<(StampNs, Pose)>> {
    match &session.odometry {
        Some(odo) => Ok(session
            .scans
            .iter()
            .map(|s| s.stamp_ns)
            .zip(odo.iter().copied())
            .collect()),
        None => anyhow::bail!("{}: the session has no odometry", session.root.display()),
    }
}

#[derive(Default, Debug, serde::Serialize)]
struct Summary {
    robot: String,
    session: String,
    scans_sent: usize,
    odometry_sent: usize,
    poses_received: usize,
    fixes: usize,
    /// Rejection estimates for this robot's inputs (bad input, wrong token, memory bound), not drop notices.
    rejections: usize,
    /// `scan_dropped` answers: scans the daemon's full queue pushed out unprocessed.
    drop_notices: usize,
    /// Of them, those answered while the robot's status was `tracking`.
    drop_notices_tracking: usize,
    final_status: String,
    first_tracking_s: Option<f64>,
    final_error_m: Option<f64>,
    final_yaw_error_deg: Option<f64>,
    /// Error of every fix received (whatever its status), metres.
    median_error_m: Option<f64>,
    mean_error_m: Option<f64>,
    median_error_tracking_m: Option<f64>,
    p90_error_tracking_m: Option<f64>,
    tracking_fixes: usize,
    /// Scans the daemon pushed out of its full queue before its worker took them (its own counter, asked at the
    /// end).
    scans_dropped: Option<u64>,
    /// With `--rate max`: scans the daemon had not taken up within --answer-timeout-s.
    lockstep_timeouts: usize,
    /// Times the client registered again after --reconnect-s without a pose (a daemon restart).
    reregistered: usize,
    /// The fine-stage figures received over IPC, for the fixes whose registration was accepted and for those
    /// where it ran and was rejected.
    fine_accepted: FineFigures,
    fine_rejected: FineFigures,
    /// Scan published → its fix received, milliseconds (the transport both ways and the daemon's update; with
    /// `--rate max` the client polls every 2 ms).
    fix_latency_ms: Option<Spread>,
    /// With `--rate max`: odometry published → its fused pose received, milliseconds. The daemon answers each
    /// odometry message at once on its IPC thread, so this is the transport's round trip (polled every 20 µs).
    odometry_rtt_ms: Option<Spread>,
    wall_s: f64,
}

/// The distribution of fine-stage figures over a set of fixes.
#[derive(Default, Debug, serde::Serialize)]
struct FineFigures {
    fixes: usize,
    /// The registration variants seen, by name.
    methods: Vec<String>,
    fitness: Option<Spread>,
    inlier_rmse_m: Option<Spread>,
    inliers: Option<Spread>,
}

/// Minimum, median, mean and maximum of a set of values.
#[derive(Debug, serde::Serialize)]
struct Spread {
    min: f64,
    median: f64,
    mean: f64,
    max: f64,
}

impl Spread {
    fn of(mut v: Vec<f64>) -> Option<Self> {
        v.sort_by(f64::total_cmp);
        Some(Self {
            min: *v.first()?,
            median: percentile(&v, 0.5)?,
            mean: v.iter().sum::<f64>() / v.len() as f64,
            max: *v.last()?,
        })
    }
}

impl FineFigures {
    fn of(fixes: &[&PoseEstimate]) -> Self {
        let mut methods: Vec<String> = fixes
            .iter()
            .map(|e| fine_method_name(e.quality.fine_method).to_string())
            .collect();
        methods.sort();
        methods.dedup();
        let col =
            |f: &dyn Fn(&PoseEstimate) -> f64| Spread::of(fixes.iter().map(|e| f(e)).collect());
        Self {
            fixes: fixes.len(),
            methods,
            fitness: col(&|e| e.quality.fitness),
            inlier_rmse_m: col(&|e| e.quality.inlier_rmse_m),
            inliers: col(&|e| f64::from(e.quality.inliers)),
        }
    }
}

fn fine_method_name(v: u32) -> &'static str {
    WireFineMethod::from_u32(v).map_or("unknown", |m| m.as_str())
}

fn fine_result_name(v: u32) -> &'static str {
    match WireFineResult::from_u32(v) {
        Some(WireFineResult::NotRun) => "not_run",
        Some(WireFineResult::Accepted) => "accepted",
        Some(WireFineResult::Rejected) => "rejected",
        None => "unknown",
    }
}

fn percentile(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted.get(i).copied()
}

fn status_name(v: u32) -> &'static str {
    WireStatus::from_u32(v).map_or("unknown", |s| s.as_str())
}

/// `--rate`: a positive factor of real time, or `None` for `max` (lock-step).
fn parse_rate(rate: &str) -> anyhow::Result<Option<f64>> {
    if rate == "max" {
        return Ok(None);
    }
    let v: f64 = rate
        .parse()
        .map_err(|_| anyhow::anyhow!("--rate must be a number or `max`, got {rate:?}"))?;
    anyhow::ensure!(v.is_finite() && v > 0.0, "--rate must be positive");
    Ok(Some(v))
}

/// The drive as streamed: the events in time order, and what the report needs to score the answers.
struct Drive {
    session: Session,
    events: Stream,
    /// The first stamp after the kidnapping, with `--kidnap`.
    kidnap_stamp: Option<StampNs>,
    /// Stamp as sent → scan index.
    scan_index: HashMap<StampNs, usize>,
    /// Scan index → ground-truth travel along the streamed scans (the kidnap jump excluded), metres.
    travel: HashMap<usize, f64>,
}

impl Drive {
    /// The scans `--start-scan` .. `--max-scans` of the session with their odometry, kidnapped with `--kidnap`.
    fn plan(args: &ReplayArgs) -> anyhow::Result<Self> {
        let session = open_session(args)?;
        let first = args.start_scan;
        anyhow::ensure!(
            first < session.len(),
            "--start-scan {first}: the session has {} scans",
            session.len()
        );
        let n_scans = args
            .max_scans
            .map_or(session.len(), |m| first.saturating_add(m))
            .min(session.len());
        anyhow::ensure!(n_scans > first, "no scans to stream");
        let span = (
            session.scans[first].stamp_ns,
            session.scans[n_scans - 1].stamp_ns,
        );
        let odometry = odometry_stream(&session, span, !args.odometry_per_scan)?;
        let mut events: Stream = odometry
            .into_iter()
            .map(|(t, p)| (t, 0, Event::Odometry(t, p)))
            .collect();
        events.extend((first..n_scans).map(|i| (session.scans[i].stamp_ns, 1, Event::Scan(i))));
        events.sort_by_key(|(t, order, _)| (*t, *order));
        let mut kidnap_stamp = None;
        if let Some(k) = &args.kidnap {
            let &[at, to] = k.as_slice() else {
                anyhow::bail!("--kidnap takes AT,TO (2 values), got {}", k.len());
            };
            let (kidnapped, stamp) = kidnap_events(events, &session, first, n_scans, at, to)?;
            events = kidnapped;
            kidnap_stamp = Some(stamp);
        }
        let mut drive = Self {
            session,
            events,
            kidnap_stamp,
            scan_index: HashMap::new(),
            travel: HashMap::new(),
        };
        drive.index_scans();
        Ok(drive)
    }

    /// Fills the stamp → scan index and the travel along the streamed scans.
    fn index_scans(&mut self) {
        let mut last_xy: Option<(f64, f64)> = None;
        let mut travelled = 0.0;
        for (t, _, ev) in &self.events {
            let Event::Scan(i) = ev else {
                continue;
            };
            self.scan_index.insert(*t, *i);
            if let Some(g) = self.session.ground_truth_at(*i) {
                let xy = (g.translation.x, g.translation.y);
                if let Some(l) = last_xy
                    && self.kidnap_stamp.is_none_or(|k| *t != k)
                {
                    travelled += (xy.0 - l.0).hypot(xy.1 - l.1);
                }
                last_xy = Some(xy);
            }
            self.travel.insert(*i, travelled);
        }
    }

    /// Stamp of the first event (the stream's time zero).
    fn t0(&self) -> StampNs {
        self.events.first().map_or(0, |e| e.0)
    }

    /// Whether an answer for `stamp` comes after the kidnapping.
    fn kidnapped(&self, stamp: StampNs) -> bool {
        self.kidnap_stamp.is_some_and(|k| stamp >= k)
    }

    /// Ground truth and planar error of a fix, when its stamp is one of the streamed scans.
    fn score(&self, e: &PoseEstimate) -> Option<(usize, Pose, Pose)> {
        let (p, &i) = (pose_of(e)?, self.scan_index.get(&e.stamp_ns)?);
        let gt = self.session.ground_truth_at(i)?;
        Some((i, p, *gt))
    }
}

/// Whether an answer is a fix (coarse, fine or tracked), not an odometry-fused pose or a rejection.
fn is_fix(e: &PoseEstimate) -> bool {
    matches!(
        PoseSource::from_u32(e.source),
        Some(PoseSource::Coarse | PoseSource::Fine | PoseSource::Tracked)
    )
}

pub fn run(args: ReplayArgs) -> anyhow::Result<()> {
    let speed = parse_rate(&args.rate)?;
    let drive = Drive::plan(&args)?;
    if args.dump {
        return dump(&args.out, &drive.session, &drive.events);
    }
    let mut client = connect(&args.robot, args.wait_daemon_s, args.zenoh()?.as_ref())?;
    if args.reset {
        client.reset_global()?;
    }
    if let Some(h) = &args.hint {
        let &[x, y, yaw] = h.as_slice() else {
            anyhow::bail!("--hint takes x,y,yaw (3 values), got {}", h.len());
        };
        client.set_pose_hint(&wire(&pose_from_xy_yaw(x, y, yaw)), 3.0, 0.5)?;
    }
    if args.hint_ground_truth {
        let gt = drive
            .session
            .ground_truth_at(args.start_scan)
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "--hint-ground-truth: scan {} has no ground truth",
                    args.start_scan
                )
            })?;
        client.set_pose_hint(&wire(gt), 1.0, 0.1)?;
    }
    std::fs::create_dir_all(&args.out)?;
    let mut summary = Summary {
        robot: args.robot.clone(),
        session: drive.session.name.clone(),
        ..Default::default()
    };
    let t_wall = Instant::now();
    let poses = stream(&args, &drive, speed, &mut client, &mut summary)?;
    summary.wall_s = t_wall.elapsed().as_secs_f64();
    summary.poses_received = poses.len();
    write_results(&args.out.join("results.csv"), &drive, &poses, &mut summary)?;
    summary.fine_accepted = FineFigures::of(&with_fine_result(&poses, WireFineResult::Accepted));
    summary.fine_rejected = FineFigures::of(&with_fine_result(&poses, WireFineResult::Rejected));
    summary.scans_dropped = client.status().ok().and_then(|st| {
        st.robot_entries()
            .iter()
            .find(|r| r.robot_id == *client.robot())
            .map(|r| r.scans_dropped)
    });
    let json = serde_json::to_string_pretty(&summary)?;
    std::fs::write(args.out.join("summary.json"), &json)?;
    if args.json {
        println!("{json}");
    } else {
        print_table(&summary, &args.out);
    }
    Ok(())
}

/// When each scan went out, and how long its fix took to come back; the odometry round trips.
#[derive(Default)]
struct Latency {
    sent: HashMap<i64, Instant>,
    ms: Vec<f64>,
    odometry_ms: Vec<f64>,
}

impl Latency {
    /// Waits (up to 1 s, polling every 20 µs) for the answer to odometry message `seq`, timing it.
    fn wait_odometry(
        &mut self,
        client: &mut Client,
        seq: u64,
        poses: &mut Vec<PoseEstimate>,
    ) -> anyhow::Result<()> {
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(1) {
            let from = poses.len();
            self.receive(client, poses)?;
            if poses[from..]
                .iter()
                .any(|e| e.input_seq == seq && !is_fix(e))
            {
                self.odometry_ms.push(t0.elapsed().as_secs_f64() * 1e3);
                return Ok(());
            }
            std::thread::sleep(Duration::from_micros(20));
        }
        Ok(())
    }

    fn sent(&mut self, stamp_ns: i64) {
        self.sent.insert(stamp_ns, Instant::now());
    }

    /// Receives what arrived into `poses`, timing the fixes of scans sent.
    fn receive(
        &mut self,
        client: &mut Client,
        poses: &mut Vec<PoseEstimate>,
    ) -> anyhow::Result<()> {
        let fresh = client.receive_poses()?;
        let now = Instant::now();
        for e in fresh.iter().filter(|e| is_fix(e)) {
            if let Some(at) = self.sent.remove(&e.stamp_ns) {
                self.ms.push(now.duration_since(at).as_secs_f64() * 1e3);
            }
        }
        poses.extend(fresh);
        Ok(())
    }
}

/// Streams the drive (paced by `speed`, or lock-step without), collecting the daemon's answers, then waits
/// `--settle-s` for the last ones. Counts what was sent into `summary`.
fn stream(
    args: &ReplayArgs,
    drive: &Drive,
    speed: Option<f64>,
    client: &mut Client,
    summary: &mut Summary,
) -> anyhow::Result<Vec<PoseEstimate>> {
    // The daemon's scan counters for this robot before this run (lock-step counts from here).
    let base_accounted = client.robot_status().map_or(0, |r| accounted(&r));
    let mut poses: Vec<PoseEstimate> = Vec::new();
    let mut latency = Latency::default();
    let t_wall = Instant::now();
    let t0 = drive.t0();
    for (stamp, _, ev) in &drive.events {
        if let Some(s) = speed {
            let due = Duration::from_secs_f64((stamp - t0) as f64 * 1e-9 / s);
            if let Some(wait) = due.checked_sub(t_wall.elapsed()) {
                std::thread::sleep(wait);
            }
        }
        match ev {
            Event::Odometry(t, p) => {
                let seq = client.publish_odometry(*t, &wire(p))?;
                summary.odometry_sent += 1;
                if speed.is_none() {
                    latency.wait_odometry(client, seq, &mut poses)?;
                }
            }
            Event::Scan(i) => {
                send_scan(client, &drive.session, *i, *stamp)?;
                latency.sent(*stamp);
                summary.scans_sent += 1;
                if speed.is_none() {
                    let done = base_accounted + summary.scans_sent as u64;
                    let timeout = Duration::from_secs_f64(args.answer_timeout_s.max(0.0));
                    if !wait_accounted(client, done, timeout, &mut poses, &mut latency)? {
                        summary.lockstep_timeouts += 1;
                    }
                }
            }
        }
        let before = poses.len();
        latency.receive(client, &mut poses)?;
        if args.reconnect_s > 0.0
            && client.keep_registered(Duration::from_secs_f64(args.reconnect_s.min(3600.0)))?
        {
            summary.reregistered += 1;
            tracing::info!(
                "registered again after {:.1} s without a pose from the daemon",
                args.reconnect_s
            );
        }
        if args.progress
            && let Some(e) = poses[before..].iter().rev().find(|e| is_fix(e))
        {
            println!("{}", progress_line(drive, e, summary.scans_sent));
        }
    }
    let settle = Instant::now();
    while settle.elapsed().as_secs_f64() < args.settle_s {
        std::thread::sleep(Duration::from_millis(20));
        latency.receive(client, &mut poses)?;
    }
    summary.fix_latency_ms = Spread::of(latency.ms);
    summary.odometry_rtt_ms = Spread::of(latency.odometry_ms);
    Ok(poses)
}

/// Publishes scan `i` of the session, written straight into the loaned sample.
fn send_scan(
    client: &mut Client,
    session: &Session,
    i: usize,
    stamp: StampNs,
) -> anyhow::Result<()> {
    let cloud = session.read_scan(i)?;
    let pts = &cloud.points;
    let intensity = cloud.intensity.as_deref();
    client.publish_scan(stamp, pts.len(), &WirePose::IDENTITY, |k| LidarPoint {
        x: pts[k].x,
        y: pts[k].y,
        z: pts[k].z,
        intensity: intensity.map_or(0.0, |v| v[k]),
    })?;
    Ok(())
}

/// The `--progress` line of a fix: scans sent, status, error against the ground truth, kidnapped.
fn progress_line(drive: &Drive, e: &PoseEstimate, scans_sent: usize) -> serde_json::Value {
    let scored = drive.score(e);
    let error_m = scored.map(|(_, p, gt)| planar_error(&p, &gt).position_m);
    let gt = scored.map(|(_, _, gt)| [gt.translation.x, gt.translation.y]);
    let unix_ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64);
    serde_json::json!({
        "scan": scans_sent,
        "scans": drive.scan_index.len(),
        "status": status_name(e.status),
        "error_m": error_m,
        "kidnapped": drive.kidnapped(e.stamp_ns),
        "gt": gt,
        "unix_ms": unix_ms,
    })
}

/// The fixes whose fine stage ended with `result`.
fn with_fine_result(poses: &[PoseEstimate], result: WireFineResult) -> Vec<&PoseEstimate> {
    poses
        .iter()
        .filter(|e| is_fix(e) && e.quality.fine_result == result as u32)
        .collect()
}

/// Writes `results.csv` (one row per scored fix) and fills the error figures of `summary`.
fn write_results(
    path: &Path,
    drive: &Drive,
    poses: &[PoseEstimate],
    summary: &mut Summary,
) -> anyhow::Result<()> {
    let mut csv = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(
        csv,
        "stamp_ns,scan_index,source,status,x,y,yaw,gt_x,gt_y,gt_yaw,error_m,error_yaw_deg,particle_spread_m,travel_m,kidnapped,fine_method,fine_result,fitness,inlier_rmse_m,inliers"
    )?;
    let mut all_errors = Vec::new();
    let mut tracking_errors = Vec::new();
    let mut last_fix: Option<(PoseEstimate, Pose, Pose)> = None;
    for e in poses {
        if e.source == PoseSource::Rejection as u32 {
            if e.error == ErrorCode::ScanDropped as u32 {
                summary.drop_notices += 1;
                summary.drop_notices_tracking +=
                    usize::from(e.status == WireStatus::Tracking as u32);
            } else {
                summary.rejections += 1;
            }
            continue;
        }
        if !is_fix(e) {
            continue;
        }
        summary.fixes += 1;
        let Some((i, p, gt)) = drive.score(e) else {
            continue;
        };
        let err = planar_error(&p, &gt);
        write_row(&mut csv, drive, e, i, &p, &gt)?;
        all_errors.push(err.position_m);
        if e.status == WireStatus::Tracking as u32 {
            tracking_errors.push(err.position_m);
            if summary.first_tracking_s.is_none() {
                summary.first_tracking_s = Some((e.stamp_ns - drive.t0()) as f64 * 1e-9);
            }
        }
        last_fix = Some((*e, p, gt));
    }
    csv.flush()?;
    summarize_errors(summary, all_errors, tracking_errors, last_fix);
    Ok(())
}

/// One row of `results.csv`.
fn write_row(
    csv: &mut impl Write,
    drive: &Drive,
    e: &PoseEstimate,
    i: usize,
    p: &Pose,
    gt: &Pose,
) -> std::io::Result<()> {
    let err = planar_error(p, gt);
    writeln!(
        csv,
        "{},{},{},{},{:.4},{:.4},{:.5},{:.4},{:.4},{:.5},{:.4},{:.3},{:.3},{:.2},{},{},{},{:.4},{:.4},{}",
        e.stamp_ns,
        i,
        match PoseSource::from_u32(e.source) {
            Some(PoseSource::Fine) => "fine",
            Some(PoseSource::Tracked) => "tracked",
            _ => "coarse",
        },
        status_name(e.status),
        p.translation.x,
        p.translation.y,
        yaw_of(p),
        gt.translation.x,
        gt.translation.y,
        yaw_of(gt),
        err.position_m,
        err.yaw_deg,
        e.quality.particle_spread_m,
        drive.travel.get(&i).copied().unwrap_or(0.0),
        u8::from(drive.kidnapped(e.stamp_ns)),
        fine_method_name(e.quality.fine_method),
        fine_result_name(e.quality.fine_result),
        e.quality.fitness,
        e.quality.inlier_rmse_m,
        e.quality.inliers,
    )
}

/// The error figures of the summary: over every scored fix, over the tracking ones, and of the last fix.
fn summarize_errors(
    summary: &mut Summary,
    mut all_errors: Vec<f64>,
    mut tracking_errors: Vec<f64>,
    last_fix: Option<(PoseEstimate, Pose, Pose)>,
) {
    summary.tracking_fixes = tracking_errors.len();
    summary.mean_error_m =
        (!all_errors.is_empty()).then(|| all_errors.iter().sum::<f64>() / all_errors.len() as f64);
    all_errors.sort_by(f64::total_cmp);
    summary.median_error_m = percentile(&all_errors, 0.5);
    tracking_errors.sort_by(f64::total_cmp);
    summary.median_error_tracking_m = percentile(&tracking_errors, 0.5);
    summary.p90_error_tracking_m = percentile(&tracking_errors, 0.9);
    if let Some((e, p, gt)) = last_fix {
        let err = planar_error(&p, &gt);
        summary.final_status = status_name(e.status).to_string();
        summary.final_error_m = Some(err.position_m);
        summary.final_yaw_error_deg = Some(err.yaw_deg);
    } else {
        summary.final_status = "none".into();
    }
}

/// Scans the daemon has accounted for: taken up by the worker, dropped for a newer one, or rejected.
fn accounted(r: &mcl_dlf_proto::RobotStatus) -> u64 {
    r.scans_processed + r.scans_dropped + r.scans_rejected
}

/// Lock-step: waits until the daemon has accounted for `done` scans of this robot, collecting poses meanwhile;
/// false when `timeout` passed first.
fn wait_accounted(
    client: &mut Client,
    done: u64,
    timeout: Duration,
    poses: &mut Vec<PoseEstimate>,
    latency: &mut Latency,
) -> anyhow::Result<bool> {
    let t0 = Instant::now();
    loop {
        latency.receive(client, poses)?;
        if client.robot_status().is_ok_and(|r| accounted(&r) >= done) {
            latency.receive(client, poses)?;
            return Ok(true);
        }
        if t0.elapsed() >= timeout {
            return Ok(false);
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// Connects (over iceoryx2, or over zenoh with `remote`) and registers, retrying for up to `wait_s` seconds
/// while the daemon is not there yet.
fn connect(
    robot: &str,
    wait_s: f64,
    remote: Option<&mcl_dlf_client::ZenohOptions>,
) -> anyhow::Result<Client> {
    let env = mcl_dlf::service::ipc_env::IpcConfig::for_client()?;
    tracing::debug!("{env}");
    let t = Instant::now();
    // A zenoh session is kept across attempts (only the register is tried again); iceoryx2's ports are opened
    // afresh, as the daemon's services may not exist yet.
    let mut held: Option<Client> = None;
    loop {
        let opened = match (held.take(), remote) {
            (Some(c), _) => Ok(c),
            (None, Some(options)) => Client::connect_zenoh(robot, options),
            (None, None) => Client::connect(robot),
        };
        let e = match opened {
            Ok(mut c) => match c.register() {
                Ok(_) => return Ok(c),
                Err(e) => {
                    if c.is_remote() {
                        held = Some(c);
                    }
                    e
                }
            },
            Err(e) => e,
        };
        match e {
            mcl_dlf_client::ClientError::Ipc { .. }
                if let Some(p) = mcl_dlf::service::ipc_env::root_problem(&env.root) =>
            {
                // Not the daemon's absence: iceoryx2's folder belongs to another user.
                return Err(p.into());
            }
            e if t.elapsed().as_secs_f64() < wait_s => {
                tracing_like_note(&e);
                std::thread::sleep(Duration::from_millis(250));
            }
            e @ mcl_dlf_client::ClientError::Ipc { .. } => {
                return Err(anyhow::Error::new(e)
                    .context(format!("iceoryx2 (resources under {})", env.root.display())));
            }
            e => return Err(e.into()),
        }
    }
}

/// Logs to stderr at `default` level (or `RUST_LOG`), with colour codes only when stderr is a terminal, and
/// routes iceoryx2's log through it.
pub fn init_logging(default: &str) {
    use std::io::IsTerminal;
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(quiet_zenoh(default))),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    mcl_dlf::service::ipc_env::install_logger();
}

/// `default`, with zenoh's own crates at warnings only (their info lines are per session and per link).
fn quiet_zenoh(default: &str) -> String {
    let crates = [
        "zenoh",
        "zenoh_transport",
        "zenoh_link_tcp",
        "zenoh_config",
        "zenoh_runtime",
    ];
    let quiet: Vec<String> = crates.iter().map(|c| format!("{c}=warn")).collect();
    format!("{default},{}", quiet.join(","))
}

fn tracing_like_note(e: &dyn std::fmt::Display) {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| eprintln!("waiting for the daemon: {e}"));
}

/// The events of a kidnapped drive: everything before scan `at` of the streamed range, then everything from
/// scan `to` on, shifted back in time to follow on directly and with odometry re-based so that it continues
/// smoothly from where the robot was taken (the daemon sees no jump). Returns the events and the first stamp
/// after the kidnapping.
fn kidnap_events(
    events: Stream,
    session: &Session,
    first: usize,
    end: usize,
    at: f64,
    to: f64,
) -> anyhow::Result<(Stream, StampNs)> {
    anyhow::ensure!(
        (0.0..1.0).contains(&at) && (0.0..1.0).contains(&to) && to > at,
        "--kidnap AT,TO needs 0 ≤ AT < TO < 1, got {at},{to}"
    );
    let n = end - first;
    let k = first + (at * n as f64) as usize;
    let j = first + (to * n as f64) as usize;
    anyhow::ensure!(
        j > k + 1 && j < end,
        "--kidnap {at},{to}: the drive is too short"
    );
    let (t_k, t_j) = (session.scans[k].stamp_ns, session.scans[j].stamp_ns);
    let odo_at = |t: StampNs, before: bool| -> Option<Pose> {
        let mut it = events.iter().filter_map(|(s, _, e)| match e {
            Event::Odometry(_, p) => Some((*s, *p)),
            Event::Scan(_) => None,
        });
        if before {
            it.take_while(|(s, _)| *s <= t).last().map(|x| x.1)
        } else {
            it.find(|(s, _)| *s >= t).map(|x| x.1)
        }
    };
    let (Some(o_k), Some(o_j)) = (odo_at(t_k, true), odo_at(t_j, false)) else {
        anyhow::bail!("--kidnap: no odometry around the kidnapping");
    };
    let rebase = o_k * o_j.inverse();
    // Time continues 100 ms after the last message before the kidnapping.
    let shift = t_j - t_k - 100_000_000;
    let mut out = Vec::with_capacity(events.len());
    for (t, order, ev) in events {
        if t < t_k {
            out.push((t, order, ev));
        } else if t >= t_j {
            let ev = match ev {
                Event::Odometry(s, p) => Event::Odometry(s - shift, rebase * p),
                e => e,
            };
            out.push((t - shift, order, ev));
        }
    }
    Ok((out, t_j - shift))
}

fn print_table(s: &Summary, out: &Path) {
    let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
    println!("robot {} · session {}", s.robot, s.session);
    println!(
        "  sent         {} scans, {} odometry",
        s.scans_sent, s.odometry_sent
    );
    println!(
        "  received     {} poses, {} fixes, {} rejections, {} drop notices",
        s.poses_received, s.fixes, s.rejections, s.drop_notices
    );
    println!(
        "  final        {} (error {} m, {} deg)",
        s.final_status,
        f(s.final_error_m),
        f(s.final_yaw_error_deg)
    );
    println!(
        "  tracking     from {} s, median {} m, p90 {} m over {} fixes",
        f(s.first_tracking_s),
        f(s.median_error_tracking_m),
        f(s.p90_error_tracking_m),
        s.tracking_fixes
    );
    println!(
        "  all fixes    median {} m, mean {} m; {} scans dropped by the daemon",
        f(s.median_error_m),
        f(s.mean_error_m),
        s.scans_dropped.map_or("?".to_string(), |d| d.to_string())
    );
    if let Some(fit) = &s.fine_accepted.fitness {
        println!(
            "  fine         {} accepted (fitness median {:.2}), {} rejected",
            s.fine_accepted.fixes, fit.median, s.fine_rejected.fixes
        );
    }
    if let Some(l) = &s.fix_latency_ms {
        println!(
            "  latency      scan → fix median {:.1} ms, mean {:.1} ms, max {:.1} ms",
            l.median, l.mean, l.max
        );
    }
    if let Some(l) = &s.odometry_rtt_ms {
        println!(
            "  round trip   odometry → pose median {:.2} ms, max {:.2} ms",
            l.median, l.max
        );
    }
    println!("  report       {}", out.display());
}

/// Runs `replay`, reporting the error as the CLI does.
pub fn main_with(args: ReplayArgs) -> ExitCode {
    match run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", mcl_dlf::errors::error_text(e.as_ref()));
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_are_a_positive_factor_or_max() {
        assert_eq!(parse_rate("max").unwrap(), None);
        assert_eq!(parse_rate("2.5").unwrap(), Some(2.5));
        for bad in ["0", "-1", "fast", "inf", "NaN", ""] {
            assert!(parse_rate(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn the_summary_scores_every_fix_and_the_tracking_ones_apart() {
        let mut s = Summary::default();
        let e = PoseEstimate {
            protocol_version: mcl_dlf_proto::PROTOCOL_VERSION,
            status: WireStatus::Tracking as u32,
            source: PoseSource::Fine as u32,
            error: 0,
            robot_id: mcl_dlf_proto::RobotId::new("r").unwrap(),
            seq: 1,
            input_seq: 1,
            stamp_ns: 5,
            fix_stamp_ns: 5,
            pose: WirePose::IDENTITY,
            covariance: [0.0; 36],
            quality: mcl_dlf_proto::WireQuality::default(),
        };
        let gt = pose_from_xy_yaw(1.0, 0.0, 0.0);
        summarize_errors(
            &mut s,
            vec![3.0, 1.0, 2.0, 10.0],
            vec![1.0, 2.0],
            Some((e, Pose::identity(), gt)),
        );
        assert_eq!(s.mean_error_m, Some(4.0));
        // The median of an even count is the upper middle value (index rounded), as the daemon's report.
        assert_eq!(s.median_error_m, Some(3.0));
        assert_eq!(
            (s.tracking_fixes, s.median_error_tracking_m),
            (2, Some(2.0))
        );
        assert_eq!(s.final_status, "tracking");
        assert!((s.final_error_m.unwrap() - 1.0).abs() < 1e-12);
        let mut none = Summary::default();
        summarize_errors(&mut none, vec![], vec![], None);
        assert_eq!(
            (none.final_status.as_str(), none.median_error_m),
            ("none", None)
        );
    }

    #[test]
    fn spreads_and_percentiles_of_nothing_are_none() {
        assert!(Spread::of(vec![]).is_none());
        let s = Spread::of(vec![4.0, 1.0, 2.0]).unwrap();
        assert_eq!((s.min, s.median, s.max), (1.0, 2.0, 4.0));
        assert_eq!(percentile(&[], 0.5), None);
    }
}
