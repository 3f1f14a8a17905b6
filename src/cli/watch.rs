//! `mcl-dlf watch --connect tcp/10.0.0.1:7447 [--prefix mcl-dlf] [--robot R] [--for-s S] [--json]`: the fleet's
//! state as its daemons publish it. Every daemon with `[zenoh]` publishes each robot's status on
//! `<prefix>/robot/<id>/status`, naming itself in the sample's attachment; this prints one line per status
//! received: which daemon holds which robot, in what state, at what pose. An operator's view of the fleet, and how
//! the fleet tests check that no robot is held by two daemons at once. Argument handling and printing only.

use anyhow::{Context, Result, bail};
use clap::Args;
use mcl_dlf::service::fleet::config::{ZenohMode, check_endpoint, check_prefix};
use mcl_dlf::service::fleet::session::{StatusSample, read_status, zenoh_config};
use mcl_dlf_proto::WireStatus;
use mcl_dlf_proto::fleet_keys::{RemoteTopic, every_robot_key};
use std::io::Write;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use zenoh::Wait;

/// Arguments of `watch`.
#[derive(Args, Debug)]
pub struct WatchArgs {
    /// The endpoint of a zenoh router or of a daemon that listens, e.g. `tcp/10.0.0.1:7447` (repeat for several).
    #[arg(long, value_name = "ENDPOINT", required = true)]
    pub connect: Vec<String>,
    /// The fleet's key prefix (the daemons' `[zenoh] prefix`).
    #[arg(long, default_value = "mcl-dlf")]
    pub prefix: String,
    /// Only this robot's statuses.
    #[arg(long)]
    pub robot: Option<String>,
    /// Stop after this many seconds (0: run until interrupted).
    #[arg(long, default_value_t = 0.0)]
    pub for_s: f64,
    /// One JSON object per line (`unix_ms`, `robot`, `daemon`, `status`, `last_fix_stamp_ns`, `x`, `y`, `yaw`)
    /// instead of text.
    #[arg(long)]
    pub json: bool,
}

fn unix_ms() -> u128 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis())
}

fn line(s: &StatusSample, json: bool) -> String {
    let st = &s.status;
    let state = WireStatus::from_u32(st.status).map_or("unknown", WireStatus::as_str);
    let q = st.pose.orientation;
    let yaw = (2.0 * (q[3] * q[2] + q[0] * q[1])).atan2(1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2]));
    let [x, y, _] = st.pose.position;
    if json {
        serde_json::json!({
            "unix_ms": unix_ms() as u64,
            "robot": s.robot.as_str(),
            "daemon": s.daemon,
            "status": state,
            "last_fix_stamp_ns": st.last_fix_stamp_ns,
            "updates": st.updates,
            "x": x,
            "y": y,
            "yaw": yaw,
        })
        .to_string()
    } else {
        format!(
            "{:<16} {:<34} {:<12} ({x:.2}, {y:.2}, {yaw:.3}) updates {}",
            s.robot.as_str(),
            s.daemon,
            state,
            st.updates
        )
    }
}

/// Prints statuses until `--for-s` has passed (or forever).
pub fn run(args: WatchArgs) -> Result<()> {
    for e in &args.connect {
        check_endpoint(e).map_err(|r| anyhow::anyhow!("--connect {e}: {r}"))?;
    }
    check_prefix(&args.prefix).map_err(|r| anyhow::anyhow!("--prefix {}: {r}", args.prefix))?;
    if !(args.for_s.is_finite() && args.for_s >= 0.0) {
        bail!(
            "--for-s must be a finite number of seconds ≥ 0, not {}",
            args.for_s
        );
    }
    let c = zenoh_config(ZenohMode::Client, &[], &args.connect, false)?;
    let session = zenoh::open(c)
        .wait()
        .map_err(|e| anyhow::anyhow!("connecting to {:?}: {e}", args.connect))?;
    let key = every_robot_key(&args.prefix, RemoteTopic::Status);
    let sub = session
        .declare_subscriber(&key)
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribing to {key}: {e}"))?;
    let until = (args.for_s > 0.0).then(|| Instant::now() + Duration::from_secs_f64(args.for_s));
    let mut out = std::io::stdout().lock();
    loop {
        let wait = match until {
            Some(t) => match t.checked_duration_since(Instant::now()) {
                Some(d) => d,
                None => break,
            },
            None => Duration::from_secs(3600),
        };
        let sample = match sub.recv_timeout(wait) {
            Ok(Some(s)) => s,
            Ok(None) => continue,
            Err(e) => bail!("the zenoh session closed: {e}"),
        };
        let Some(s) = read_status(&args.prefix, &sample) else {
            continue;
        };
        if args.robot.as_ref().is_some_and(|r| r != s.robot.as_str()) {
            continue;
        }
        writeln!(out, "{}", line(&s, args.json)).context("writing to stdout")?;
        out.flush().context("writing to stdout")?;
    }
    Ok(())
}
