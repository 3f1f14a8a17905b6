//! Odometry → fused-pose round trip through a running daemon: publishes `N` odometry messages at 200 Hz as robot
//! `latency-probe` and measures, per message, the time until the daemon's fused `PoseEstimate` answering it
//! (`input_seq`) arrives. Prints p50 / p99 / max in microseconds.
//!
//! ```sh
//! mcl-dlf serve --map MAP &
//! cargo run -p mcl-dlf-client --example odometry_latency -- 2000
//! ```

use mcl_dlf_client::Client;
use mcl_dlf_proto::{PoseSource, WirePose};
use std::time::{Duration, Instant};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let n: usize = std::env::args().nth(1).map_or(Ok(2000), |a| a.parse())?;
    let mut client = Client::connect("latency-probe")?;
    client.register()?;
    let mut lat_us = Vec::with_capacity(n);
    let t0 = Instant::now();
    for i in 0..n {
        let mut pose = WirePose::IDENTITY;
        pose.position[0] = i as f64 * 0.005;
        let sent = Instant::now();
        let seq = client.publish_odometry(1_000_000_000 + i as i64 * 5_000_000, &pose)?;
        'wait: loop {
            for p in client.receive_poses()? {
                if p.source == PoseSource::Odometry as u32 && p.input_seq == seq {
                    lat_us.push(sent.elapsed().as_secs_f64() * 1e6);
                    break 'wait;
                }
            }
            if sent.elapsed() > Duration::from_secs(1) {
                eprintln!("no answer to odometry {seq}");
                break;
            }
            // Poll without starving the daemon of the CPU it needs to answer (2-core machines).
            std::thread::yield_now();
        }
        let due = Duration::from_micros(5_000 * (i as u64 + 1));
        if let Some(w) = due.checked_sub(t0.elapsed()) {
            std::thread::sleep(w);
        }
    }
    client.unregister()?;
    lat_us.sort_by(f64::total_cmp);
    let q = |f: f64| lat_us[((lat_us.len() - 1) as f64 * f).round() as usize];
    println!(
        "odometry -> fused pose over {} messages: p50 {:.0} us, p99 {:.0} us, max {:.0} us",
        lat_us.len(),
        q(0.5),
        q(0.99),
        q(1.0)
    );
    Ok(())
}
