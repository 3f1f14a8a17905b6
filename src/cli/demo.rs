//! `mcl-dlf demo [--out DIR] [--quick]`: the whole system on its embedded default, in one command.
//!
//! 1. a simulated campus (the `demo` world, or the `tiny` world with `--quick`), cached under DIR;
//! 2. a map of its winter mapping drives: global descriptors from Scan Context by default (`--coarse minkunext`
//!    uses the shipped MinkUNeXt model's, which does not yet recognise places well enough, models/MODEL.md),
//!    and the shipped model (embedded in the binary) for the fine stage's deep local features;
//! 3. the daemon (`mcl-dlf serve`) as a child process on the real iceoryx2 services, and one replay client
//!    process per robot (`mcl-dlf replay`), each robot on its own query drive from another month; the second robot
//!    is kidnapped in the middle of its drive (carried away without telling the daemon);
//! 4. live progress per robot, then the paper-style tables, `report.md`, `summary.json` and plots in DIR.
//!
//! Orchestration and reporting only: every step is a library call or one of our own commands.

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use mcl_dlf::map::builder::{BuildOptions, build_map};
use mcl_dlf::map::descriptor::build_descriptor;
use mcl_dlf::map::format::write_map;
use mcl_dlf::net::descriptor::DescriptorKind;
use mcl_dlf::register::Method;
use mcl_dlf::sim::{self, SimOptions, WorldPreset};
use serde::{Deserialize, Serialize};
use std::io::{BufRead, BufReader, IsTerminal};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The shipped model, embedded so that the demo runs from any folder.
const SHIPPED_MODEL: &[u8] = include_bytes!("../../models/minkunext-tiny-sim.safetensors");
/// File name of the shipped model.
const SHIPPED_MODEL_NAME: &str = "minkunext-tiny-sim.safetensors";

/// Arguments of `demo`.
#[derive(Args, Debug)]
pub struct DemoArgs {
    /// Output folder (world cache, map, logs, per-robot reports, report.md, summary.json, plots).
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Shorter drives (the `tiny` world): a run of about two minutes.
    #[arg(long)]
    pub quick: bool,
    /// MinkUNeXt weights instead of the shipped model.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Fine registration of the daemon's pipeline.
    #[arg(long, default_value = "dlf+icp")]
    pub fine: String,
    /// Global descriptor of the coarse stage. Scan Context by default: on the simulated campus it retrieves the
    /// right place far more often than the shipped MinkUNeXt model (see models/MODEL.md); the model's deep local
    /// features still drive the fine stage.
    #[arg(long, value_enum, default_value = "scancontext")]
    pub coarse: CoarseArg,
    /// Regenerate the world and the map even when cached copies match.
    #[arg(long)]
    pub fresh: bool,
}

/// The coarse stage's descriptor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum CoarseArg {
    /// Scan Context (training-free).
    Scancontext,
    /// The MinkUNeXt model's global descriptor.
    Minkunext,
}

/// Mapped road the kidnapped robot must have ahead of it, metres.
const KIDNAP_MAPPED_M: f64 = 15.0;

/// The first fraction of `session`'s drive at or after `to` from which the next [`KIDNAP_MAPPED_M`] of
/// ground-truth travel stay within 3 m of a map node (`to` itself when none does).
fn mapped_kidnap_target(
    map: &mcl_dlf::map::Map,
    session: &mcl_dlf::dataset::Session,
    to: f64,
) -> f64 {
    let nodes: Vec<[f64; 2]> = map
        .nodes()
        .iter()
        .map(|n| {
            let p = n.pose();
            [p.translation.x, p.translation.y]
        })
        .collect();
    let n = session.len();
    let gt: Vec<Option<[f64; 2]>> = (0..n)
        .map(|i| {
            session
                .ground_truth_at(i)
                .map(|p| [p.translation.x, p.translation.y])
        })
        .collect();
    let mapped = |q: [f64; 2]| {
        nodes
            .iter()
            .any(|m| (m[0] - q[0]).powi(2) + (m[1] - q[1]).powi(2) <= 9.0)
    };
    let start = (to * n as f64) as usize;
    for i in start..n {
        let mut travel = 0.0;
        let mut ok = true;
        let mut j = i;
        while travel < KIDNAP_MAPPED_M && j + 1 < n {
            match (gt[j], gt[j + 1]) {
                (Some(a), Some(b)) if mapped(b) => {
                    travel += (b[0] - a[0]).hypot(b[1] - a[1]);
                }
                _ => {
                    ok = false;
                    break;
                }
            }
            j += 1;
        }
        if ok && travel >= KIDNAP_MAPPED_M && gt[i].is_some_and(mapped) {
            return ((i as f64 + 0.5) / n as f64).min(0.99);
        }
    }
    to
}

/// One robot of the demo.
#[derive(Debug, Clone, Serialize)]
struct RobotPlan {
    id: String,
    session: String,
    /// Kidnapping: after this fraction of the drive's scans the robot is carried to `to` of the drive.
    kidnap: Option<(f64, f64)>,
}

/// What the demo runs.
#[derive(Debug, Clone, Serialize)]
struct Plan {
    preset: WorldPreset,
    seed: u64,
    scan_spacing: f64,
    drives: usize,
    mapping: Vec<String>,
    robots: Vec<RobotPlan>,
    node_spacing: f64,
    /// The offline comparison replays only the first N scans of each drive (`None`: all).
    offline_max_scans: Option<usize>,
    /// Replay speed as a factor of real time: the daemon keeps up with two robots on 2 cores (scans are
    /// latest-wins, so a faster stream would only drop them).
    rate: f64,
    /// Localizer update distance: scans arrive every `scan_spacing` metres of ground truth, and drifting
    /// odometry reads a little short of that, so the update fires a little below one scan spacing.
    update_distance: f64,
}

fn plan(quick: bool) -> Plan {
    let (preset, drives, mapping, q1, q2) = if quick {
        (
            WorldPreset::Tiny,
            5,
            vec!["2025-01-15", "2025-02-04", "2025-02-19"],
            "2025-06-15",
            "2025-10-28",
        )
    } else {
        (
            WorldPreset::Demo,
            5,
            vec!["2025-01-15", "2025-02-04", "2025-02-19"],
            "2025-04-29",
            "2025-06-15",
        )
    };
    Plan {
        preset,
        seed: 1,
        scan_spacing: 1.0,
        drives,
        mapping: mapping.into_iter().map(String::from).collect(),
        robots: vec![
            RobotPlan {
                id: "alpha".into(),
                session: q1.into(),
                kidnap: None,
            },
            RobotPlan {
                id: "bravo".into(),
                session: q2.into(),
                kidnap: Some((0.35, 0.65)),
            },
        ],
        node_spacing: 1.0,
        offline_max_scans: Some(if quick { 50 } else { 300 }),
        // The tiny world's drives are short: stream them at 2× real time so fewer scans are dropped on a busy
        // machine (the full demo's 1.1 km drives need 4× to fit its time budget).
        rate: if quick { 2.0 } else { 4.0 },
        update_distance: 0.9,
    }
}

#[derive(Debug, Deserialize)]
struct WorldJson {
    preset: String,
    seed: u64,
    scan_spacing_m: Option<f64>,
}

/// True when `dir` holds the plan's world: same preset, seed, spacing, and every needed session.
fn world_matches(dir: &Path, p: &Plan) -> bool {
    let Ok(text) = std::fs::read_to_string(dir.join("world.json")) else {
        return false;
    };
    let Ok(w) = serde_json::from_str::<WorldJson>(&text) else {
        return false;
    };
    let needed = p.mapping.iter().chain(p.robots.iter().map(|r| &r.session));
    w.preset == p.preset.name()
        && w.seed == p.seed
        && w.scan_spacing_m == Some(p.scan_spacing)
        && needed
            .into_iter()
            .all(|s| dir.join(s).join("velodyne_sync").is_dir())
}

/// How often a progress line is printed when stdout is not a terminal, seconds.
const HEARTBEAT_S: u64 = 5;

/// Prints `line()` to stdout every [`HEARTBEAT_S`] seconds while it lives, when stdout is not a terminal (a log
/// file or a pipe gets progress too; a terminal has the progress bars).
struct Heartbeat {
    stop: Option<std::sync::mpsc::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Heartbeat {
    fn start(line: impl Fn() -> String + Send + 'static) -> Self {
        if std::io::stdout().is_terminal() {
            return Self {
                stop: None,
                thread: None,
            };
        }
        let (tx, rx) = std::sync::mpsc::channel::<()>();
        let t0 = Instant::now();
        let thread = std::thread::spawn(move || {
            while let Err(std::sync::mpsc::RecvTimeoutError::Timeout) =
                rx.recv_timeout(Duration::from_secs(HEARTBEAT_S))
            {
                println!("{} [{:.0} s]", line(), t0.elapsed().as_secs_f64());
            }
        });
        Self {
            stop: Some(tx),
            thread: Some(thread),
        }
    }
}

impl Drop for Heartbeat {
    fn drop(&mut self) {
        drop(self.stop.take());
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Removes the `.NAME.partial-PID` and `.NAME.old-PID` folders that an interrupted simulation (`sim::generate`)
/// left beside `world`, for every PID that is no longer running; returns what it removed.
fn remove_stale_partials(world: &Path) -> Vec<PathBuf> {
    let (Some(parent), Some(name)) = (world.parent(), world.file_name()) else {
        return Vec::new();
    };
    let name = name.to_string_lossy();
    let Ok(entries) = std::fs::read_dir(parent) else {
        return Vec::new();
    };
    let mut removed = Vec::new();
    for e in entries.flatten() {
        let file = e.file_name().to_string_lossy().into_owned();
        let pid = [".partial-", ".old-"].iter().find_map(|tag| {
            file.strip_prefix(&format!(".{name}{tag}"))
                .and_then(|p| p.parse::<u32>().ok())
        });
        let Some(pid) = pid else { continue };
        let running = pid == std::process::id() || Path::new(&format!("/proc/{pid}")).exists();
        if !running && e.path().is_dir() && std::fs::remove_dir_all(e.path()).is_ok() {
            removed.push(e.path());
        }
    }
    removed
}

fn spinner(mp: &MultiProgress, msg: &str) -> ProgressBar {
    let pb = mp.add(ProgressBar::new_spinner());
    pb.set_style(
        ProgressStyle::with_template("{spinner} {msg} [{elapsed}]")
            .unwrap_or_else(|_| ProgressStyle::default_spinner()),
    );
    pb.set_message(msg.to_string());
    pb.enable_steady_tick(Duration::from_millis(200));
    pb
}

/// Kills the daemon when the demo ends early (an error, Ctrl-C of the demo's own flow).
struct DaemonGuard(Option<Child>);

impl DaemonGuard {
    /// SIGTERM, then wait (the daemon drains and exits 0); kill after a timeout.
    fn stop(&mut self) -> Result<Option<i32>> {
        let Some(mut child) = self.0.take() else {
            return Ok(None);
        };
        // SAFETY-free: `kill -TERM` through the standard tool keeps us off libc.
        let _ = Command::new("kill")
            .args(["-TERM", &child.id().to_string()])
            .status();
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(20) {
            if let Some(status) = child.try_wait()? {
                return Ok(status.code());
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = child.kill();
        let _ = child.wait();
        bail!("the daemon did not exit within 20 s of SIGTERM");
    }
}

impl Drop for DaemonGuard {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// The latest progress line of a replay client (`mcl-dlf replay --progress`).
#[derive(Debug, Clone, Default, Deserialize)]
struct ProgressLine {
    scan: usize,
    scans: usize,
    status: String,
    error_m: Option<f64>,
    #[serde(default)]
    kidnapped: bool,
}

/// Runs `demo`.
pub fn run(args: DemoArgs) -> Result<()> {
    let t_start = Instant::now();
    let mut plan = plan(args.quick);
    let out = &args.out;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mp = MultiProgress::new();
    println!(
        "mcl-dlf demo: {} world (seed {}), {} mapping drives, robots {} → {}",
        plan.preset.name(),
        plan.seed,
        plan.mapping.len(),
        plan.robots
            .iter()
            .map(|r| format!("{} on {}", r.id, r.session))
            .collect::<Vec<_>>()
            .join(", "),
        out.display()
    );

    // 1. World.
    let world = out.join(format!("world-{}", plan.preset.name()));
    if !args.fresh && world_matches(&world, &plan) {
        println!("[1/6] world: reusing {}", world.display());
    } else {
        for p in remove_stale_partials(&world) {
            println!(
                "[1/6] world: removed {}, left by an interrupted run",
                p.display()
            );
        }
        let pb = spinner(&mp, "[1/6] world: simulating drives");
        let _beat = Heartbeat::start(|| "[1/6] world: simulating drives".to_string());
        let t = Instant::now();
        let opts = SimOptions {
            scan_spacing: plan.scan_spacing,
            max_drives: Some(plan.drives),
            replace: true,
            ..SimOptions::default()
        };
        let summary = sim::generate(plan.preset, plan.seed, &opts, &world)
            .with_context(|| format!("simulating the {} world", plan.preset.name()))?;
        pb.finish_and_clear();
        println!(
            "[1/6] world: {} drives simulated in {:.0} s → {}",
            summary.drives.len(),
            t.elapsed().as_secs_f64(),
            world.display()
        );
    }

    // 2. Weights and map.
    let weights = match &args.weights {
        Some(w) => w.clone(),
        None => {
            let p = out.join(SHIPPED_MODEL_NAME);
            let same = std::fs::read(&p).is_ok_and(|b| b == SHIPPED_MODEL);
            if !same {
                std::fs::write(&p, SHIPPED_MODEL)
                    .with_context(|| format!("writing {}", p.display()))?;
            }
            p
        }
    };
    let (kind, map_weights) = match args.coarse {
        CoarseArg::Scancontext => (DescriptorKind::Scancontext, None),
        CoarseArg::Minkunext => (DescriptorKind::Minkunext, Some(weights.as_path())),
    };
    let (descriptor, weights_id) =
        build_descriptor(kind, map_weights).context("loading the coarse descriptor")?;
    let map_path = out.join(match args.coarse {
        CoarseArg::Scancontext => "map-scancontext.safetensors",
        CoarseArg::Minkunext => "map-minkunext.safetensors",
    });
    let map_ok = !args.fresh
        && mcl_dlf::map::Map::open(&map_path).is_ok_and(|m| {
            m.meta().weights_id == weights_id
                && m.meta().fine_calibration.is_some()
                && m.meta().drives == plan.mapping
                && (m.meta().spacing - plan.node_spacing).abs() < 1e-9
        });
    if map_ok {
        println!("[2/6] map: reusing {}", map_path.display());
    } else {
        let id = weights_id.clone();
        let total: usize = plan
            .mapping
            .iter()
            .map(|s| {
                mcl_dlf::dataset::open(&world.join(s)).map(|sess| {
                    mcl_dlf::map::builder::select_nodes(&sess.ground_truth, plan.node_spacing).len()
                })
            })
            .collect::<Result<Vec<_>, _>>()?
            .iter()
            .sum();
        let pb = mp.add(ProgressBar::new(total as u64));
        pb.set_style(
            ProgressStyle::with_template("[2/6] map: {bar:30} {pos}/{len} nodes, eta {eta}")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        let t = Instant::now();
        let pb2 = pb.clone();
        let _beat =
            Heartbeat::start(move || format!("[2/6] map: {}/{} nodes", pb2.position(), total));
        let mut data = build_map(
            &world,
            &plan.mapping,
            descriptor.as_ref(),
            &id,
            &BuildOptions {
                spacing: plan.node_spacing,
                ..BuildOptions::default()
            },
            &|| pb.inc(1),
        )?;
        pb.finish_and_clear();
        // The fine stage's thresholds, measured on this map's own drives (what `map build` does).
        super::calibrate::calibrate_data(
            &mut data,
            &map_path,
            &world,
            Some(weights.as_path()),
            &super::calibrate::CalibrationArgs {
                calibration_samples: 60,
                calibration_lookalikes: 3,
                calibrate: vec![Method::Icp, Method::Dlf, Method::DlfIcp],
                false_accept: 0.01,
                local_weights: None,
                config: None,
            },
        )
        .context("calibrating the fine stage on the map")?;
        write_map(&map_path, &data)?;
        println!(
            "[2/6] map: {} nodes in {:.0} s → {}",
            data.nodes.len(),
            t.elapsed().as_secs_f64(),
            map_path.display()
        );
    }

    // The kidnapped robot is carried to a mapped place: a kidnapping into unmapped terrain measures how long
    // the robot stays off the map, not how fast the localizer recovers.
    {
        let map = mcl_dlf::map::Map::open(&map_path)?;
        for r in plan.robots.iter_mut() {
            if let Some((at, to)) = r.kidnap {
                let session = mcl_dlf::dataset::open(&world.join(&r.session))?;
                let to2 = mapped_kidnap_target(&map, &session, to);
                if to2 - to > 0.005 {
                    println!(
                        "[2/6] {}: kidnap target moved from {:.0} % to {:.1} % of the drive (the first place \
                         with {KIDNAP_MAPPED_M:.0} m of mapped road ahead)",
                        r.id,
                        100.0 * to,
                        100.0 * to2
                    );
                }
                r.kidnap = Some((at, to2));
            }
        }
    }

    // 3. Daemon.
    let exe = std::env::current_exe().context("locating the mcl-dlf executable")?;
    let logs = out.join("logs");
    std::fs::create_dir_all(&logs)?;
    let state = out.join("state");
    let _ = std::fs::remove_dir_all(&state);
    std::fs::create_dir_all(&state)?;
    let config = out.join("serve.toml");
    std::fs::write(
        &config,
        daemon_config(&plan, &map_path, &weights, &state, &args.fine),
    )
    .with_context(|| format!("writing {}", config.display()))?;
    let daemon_log = std::fs::File::create(logs.join("daemon.log"))?;
    let child = Command::new(&exe)
        .args(["serve", "--config"])
        .arg(&config)
        .stdout(Stdio::from(daemon_log.try_clone()?))
        .stderr(Stdio::from(daemon_log))
        .spawn()
        .context("starting the daemon")?;
    let mut daemon = DaemonGuard(Some(child));
    println!(
        "[3/6] daemon: pid {} (log {})",
        daemon.0.as_ref().map_or(0, |c| c.id()),
        logs.join("daemon.log").display()
    );

    // 4. Robots.
    let t_robots = Instant::now();
    let mut clients = Vec::new();
    let live: Arc<Mutex<Vec<(String, ProgressLine)>>> = Arc::new(Mutex::new(
        plan.robots
            .iter()
            .map(|r| (r.id.clone(), ProgressLine::default()))
            .collect(),
    ));
    let live2 = live.clone();
    let beat = Heartbeat::start(move || {
        let rows = live2.lock().map(|v| v.clone()).unwrap_or_default();
        let parts: Vec<String> = rows
            .iter()
            .map(|(id, p)| {
                format!(
                    "{id} {}/{} scans {} error {}{}",
                    p.scan,
                    p.scans,
                    if p.status.is_empty() {
                        "waiting"
                    } else {
                        &p.status
                    },
                    p.error_m.map_or("-".into(), |e| format!("{e:.2} m")),
                    if p.kidnapped { " (kidnapped)" } else { "" }
                )
            })
            .collect();
        format!("[4/6] {}", parts.join(" | "))
    });
    let style = ProgressStyle::with_template("[4/6] {prefix:>6} {bar:30} {pos}/{len} scans {msg}")
        .unwrap_or_else(|_| ProgressStyle::default_bar());
    for r in &plan.robots {
        let report = out.join("robots").join(&r.id);
        let mut cmd = Command::new(&exe);
        cmd.arg("replay")
            .arg("--dataset")
            .arg(&world)
            .args([
                "--session",
                &r.session,
                "--robot",
                &r.id,
                "--rate",
                &plan.rate.to_string(),
            ])
            .arg("--out")
            .arg(&report)
            .args(["--progress", "--wait-daemon-s", "60"]);
        if let Some((at, to)) = r.kidnap {
            cmd.args(["--kidnap", &format!("{at},{to}")]);
        }
        let log = std::fs::File::create(logs.join(format!("{}.log", r.id)))?;
        let mut child = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::from(log))
            .spawn()
            .with_context(|| format!("starting the replay client of {}", r.id))?;
        let stdout = child.stdout.take().context("replay stdout")?;
        let pb = mp.add(ProgressBar::new(1));
        pb.set_style(style.clone());
        pb.set_prefix(r.id.clone());
        let pb2 = pb.clone();
        let live = live.clone();
        let slot = clients.len();
        let reader = std::thread::spawn(move || {
            let mut last = ProgressLine::default();
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if let Ok(p) = serde_json::from_str::<ProgressLine>(&line) {
                    pb2.set_length(p.scans as u64);
                    pb2.set_position(p.scan as u64);
                    pb2.set_message(format!(
                        "{:<12} error {}{}",
                        p.status,
                        p.error_m.map_or("-".into(), |e| format!("{e:.2} m")),
                        if p.kidnapped { " (kidnapped)" } else { "" }
                    ));
                    if let Ok(mut v) = live.lock()
                        && let Some(row) = v.get_mut(slot)
                    {
                        row.1 = p.clone();
                    }
                    last = p;
                }
            }
            last
        });
        clients.push((r.clone(), child, reader, pb, report));
    }
    let mut robot_reports = Vec::new();
    for (r, mut child, reader, pb, report) in clients {
        let status = child.wait()?;
        let last = reader.join().unwrap_or_default();
        pb.finish();
        if !status.success() {
            bail!(
                "the replay client of {} failed ({status}); see {}",
                r.id,
                logs.join(format!("{}.log", r.id)).display()
            );
        }
        robot_reports.push((r, report, last.scans));
    }
    drop(beat);
    let robots_s = t_robots.elapsed().as_secs_f64();
    let code = daemon.stop()?;
    if code != Some(0) {
        bail!(
            "the daemon exited with {code:?} after SIGTERM; see {}",
            logs.join("daemon.log").display()
        );
    }

    // 5. Offline comparison: every fine pipeline on the same drives with the paper's protocol.
    let offline = out.join("offline");
    let sessions: Vec<&str> = plan.robots.iter().map(|r| r.session.as_str()).collect();
    let pb = spinner(
        &mp,
        "[5/6] offline eval: MCL-ICP, MCL-DLF, MCL-DLF+ICP on the same drives",
    );
    let t = Instant::now();
    let beat = Heartbeat::start(|| "[5/6] offline eval: running".to_string());
    let mut eval = Command::new(&exe);
    eval.args(["eval", "--map"])
        .arg(&map_path)
        .arg("--dataset")
        .arg(&world)
        .args(["--sessions", &sessions.join(","), "--weights"])
        .arg(&weights)
        .args([
            "--fine",
            "icp,dlf,dlf+icp",
            "--reinit-every",
            "20",
            "--json",
            "--out",
        ])
        .arg(&offline);
    if let Some(m) = plan.offline_max_scans {
        eval.args(["--max-scans", &m.to_string()]);
    }
    let eval_log = std::fs::File::create(logs.join("eval.log"))?;
    let status = eval
        .stdout(Stdio::null())
        .stderr(Stdio::from(eval_log))
        .status()
        .context("running mcl-dlf eval")?;
    drop(beat);
    pb.finish_and_clear();
    if !status.success() {
        bail!(
            "the offline eval failed ({status}); see {}",
            logs.join("eval.log").display()
        );
    }
    println!(
        "[5/6] offline eval: {:.0} s → {}",
        t.elapsed().as_secs_f64(),
        offline.display()
    );

    // 6. Report.
    let notes = format!(
        "World `{}` (seed {}), scans every {} m; map of {} drives, a node every {} m, global descriptor {}, \
         deep local features from {}. \
         Robots: {}. The daemon runs the fine pipeline `{}`; robot bravo is carried from {:.0} % to {:.0} % of \
         its drive without telling the daemon.",
        plan.preset.name(),
        plan.seed,
        plan.scan_spacing,
        plan.mapping.len(),
        plan.node_spacing,
        match args.coarse {
            CoarseArg::Scancontext => "Scan Context",
            CoarseArg::Minkunext => "MinkUNeXt (the shipped model)",
        },
        weights.display(),
        plan.robots
            .iter()
            .map(|r| format!("{} on {}", r.id, r.session))
            .collect::<Vec<_>>()
            .join(", "),
        args.fine,
        100.0 * plan.robots[1].kidnap.map_or(0.0, |k| k.0),
        100.0 * plan.robots[1].kidnap.map_or(0.0, |k| k.1),
    );
    let mut runs = Vec::new();
    for (r, dir, scans) in &robot_reports {
        let session = mcl_dlf::dataset::open(&world.join(&r.session))?;
        let truth = (0..session.len())
            .filter_map(|i| session.ground_truth_at(i))
            .map(|p| [p.translation.x, p.translation.y])
            .collect();
        runs.push(super::demo_report::RobotRun {
            id: r.id.clone(),
            session: r.session.clone(),
            kidnapped: r.kidnap.is_some(),
            dir: dir.clone(),
            scans: *scans,
            truth,
        });
    }
    let files = super::demo_report::DemoFiles {
        world: world.clone(),
        map: map_path.clone(),
        weights: weights.clone(),
        config: config.clone(),
        logs: logs.clone(),
        offline: Some(offline.clone()),
    };
    let written = super::demo_report::write(
        out,
        &files,
        &runs,
        &args.fine,
        robots_s,
        t_start.elapsed().as_secs_f64(),
        &notes,
    )?;
    println!("[6/6] report: {}", written.report.display());
    for r in &written.robots {
        println!(
            "  {:<6} {}: {} fixes for {} scans streamed, position median {} m, tracking {:.0} %",
            r.robot,
            r.session,
            r.fixes,
            r.scans,
            if r.position.count == 0 {
                "-".to_string()
            } else {
                format!("{:.2}", r.position.median)
            },
            100.0 * r.tracking_share
        );
    }
    if written.overall.count > 0 {
        println!(
            "  overall: position median {:.2} m over {} fixes",
            written.overall.median, written.overall.count
        );
    }
    if !written.failures.is_empty() {
        bail!(
            "demo failed after {:.0} s: {} (report: {})",
            t_start.elapsed().as_secs_f64(),
            written.failures.join("; "),
            written.report.display()
        );
    }
    println!(
        "demo finished in {:.0} s: every robot localized; report {}",
        t_start.elapsed().as_secs_f64(),
        written.report.display()
    );
    Ok(())
}

/// The daemon configuration of the demo (every other key at its documented default).
fn daemon_config(p: &Plan, map: &Path, weights: &Path, state: &Path, fine: &str) -> String {
    let abs = |q: &Path| std::fs::canonicalize(q).unwrap_or_else(|_| q.to_path_buf());
    format!(
        "# Written by `mcl-dlf demo`.\n\
         weights = {:?}\n\
         state_dir = {:?}\n\
         \n\
         [map]\n\
         path = {:?}\n\
         \n\
         [localizer]\n\
         update_distance = {}\n\
         \n\
         [localizer.fine]\n\
         method = {:?}\n",
        abs(weights).display().to_string(),
        abs(state).display().to_string(),
        abs(map).display().to_string(),
        p.update_distance,
        fine
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn partial_worlds_of_dead_runs_are_removed_and_live_ones_kept() {
        let dir = tempfile::tempdir().unwrap();
        let world = dir.path().join("world-demo");
        // No process has a pid this high (Linux caps pids at 2^22).
        let dead = dir.path().join(".world-demo.partial-4000000000");
        let old = dir.path().join(".world-demo.old-4000000001");
        let live = dir
            .path()
            .join(format!(".world-demo.partial-{}", std::process::id()));
        let other = dir.path().join(".world-tiny.partial-4000000000");
        for d in [&dead, &old, &live, &other] {
            std::fs::create_dir_all(d.join("2025-01-15")).unwrap();
        }
        let mut removed = remove_stale_partials(&world);
        removed.sort();
        assert_eq!(removed, vec![old.clone(), dead.clone()]);
        assert!(!dead.exists() && !old.exists());
        assert!(live.exists() && other.exists());
    }
}
