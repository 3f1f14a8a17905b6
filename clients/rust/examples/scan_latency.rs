//! Scan hand-off latency: a `[LidarPoint]` slice of N points published over iceoryx2 shared memory (the way
//! clients send scans to the daemon: loaned sample, then a notification on an event the receiver waits on)
//! against the same bytes over a Unix domain socket, in the same run. The receiver is a second process (this
//! binary re-executed) that touches the payload and acks; the one-way figure is the round trip minus the round
//! trip of an empty ping on the same path (so the ack's own cost is not counted).
//! Prints p50 / p99 for each size. Standalone: needs no daemon.
//!
//! ```sh
//! cargo run --release -p mcl-dlf-client --example scan_latency -- 7000,70000,300000 300
//! ```

use iceoryx2::prelude::*;
use mcl_dlf_proto::LidarPoint;
use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::time::{Duration, Instant};

type Svc = ipc::Service;

fn svc_name(tag: &str, s: &str) -> Result<ServiceName, Box<dyn std::error::Error>> {
    Ok(ServiceName::new(&format!("mcl-dlf-bench/{tag}/{s}"))?)
}

fn quantiles(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    let q = |f: f64| v[((v.len() - 1) as f64 * f).round() as usize];
    (q(0.5), q(0.99))
}

/// The receiving process: iceoryx2 subscriber woken by a listener, then the socket; acks each message.
fn child(
    tag: &str,
    sizes: &[usize],
    reps: usize,
    sock: &str,
) -> Result<(), Box<dyn std::error::Error>> {
    let node = NodeBuilder::new().create::<Svc>()?;
    let max = *sizes.iter().max().unwrap_or(&1);
    let data = node
        .service_builder(&svc_name(tag, "data")?)
        .publish_subscribe::<[LidarPoint]>()
        .subscriber_max_buffer_size(2)
        .open_or_create()?;
    let sub = data.subscriber_builder().create()?;
    let wake = node
        .service_builder(&svc_name(tag, "wake")?)
        .event()
        .open_or_create()?;
    let listener = wake.listener_builder().create()?;
    let ack_svc = node
        .service_builder(&svc_name(tag, "ack")?)
        .event()
        .open_or_create()?;
    let ack = ack_svc.notifier_builder().create()?;
    let mut stream = UnixStream::connect(sock)?;
    // Ready.
    stream.write_all(&[1])?;
    let mut sum = 0.0f32;
    // iceoryx2 phase: ping (1-byte equivalent: empty wake-up) first, then the sizes.
    for _ in 0..reps {
        listener.blocking_wait(|_| {})?;
        ack.notify()?;
    }
    for _ in sizes {
        for _ in 0..reps {
            loop {
                if let Some(s) = sub.receive()? {
                    let p = s.payload();
                    sum += p[0].x + p[p.len() - 1].y;
                    break;
                }
                listener.blocking_wait(|_| {})?;
            }
            ack.notify()?;
        }
    }
    // Socket phase: ping, then the sizes (read every byte: the socket has to copy them).
    let mut buf = vec![0u8; max * 16];
    let mut one = [0u8; 1];
    for _ in 0..reps {
        stream.read_exact(&mut one)?;
        stream.write_all(&one)?;
    }
    for &n in sizes {
        for _ in 0..reps {
            stream.read_exact(&mut buf[..n * 16])?;
            sum += buf[0] as f32;
            stream.write_all(&one)?;
        }
    }
    std::hint::black_box(sum);
    Ok(())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("--child") {
        let sizes: Vec<usize> = args[3]
            .split(',')
            .map(str::parse)
            .collect::<Result<_, _>>()?;
        return child(&args[2], &sizes, args[4].parse()?, &args[5]);
    }
    let sizes_arg = args
        .get(1)
        .cloned()
        .unwrap_or_else(|| "7000,70000,300000".into());
    let sizes: Vec<usize> = sizes_arg
        .split(',')
        .map(str::parse)
        .collect::<Result<_, _>>()?;
    let reps: usize = args.get(2).map_or(Ok(300), |a| a.parse())?;
    let max = *sizes.iter().max().ok_or("no sizes")?;
    let tag = format!("p{}", std::process::id());
    let dir = std::env::temp_dir().join(format!("mcl-dlf-scan-latency-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let sock = dir.join("s.sock");
    let listener_sock = UnixListener::bind(&sock)?;

    let node = NodeBuilder::new().create::<Svc>()?;
    let data = node
        .service_builder(&svc_name(&tag, "data")?)
        .publish_subscribe::<[LidarPoint]>()
        .subscriber_max_buffer_size(2)
        .open_or_create()?;
    let publisher = data
        .publisher_builder()
        .initial_max_slice_len(max)
        .create()?;
    let wake = node
        .service_builder(&svc_name(&tag, "wake")?)
        .event()
        .open_or_create()?;
    let notifier = wake.notifier_builder().create()?;
    let ack_svc = node
        .service_builder(&svc_name(&tag, "ack")?)
        .event()
        .open_or_create()?;
    let ack = ack_svc.listener_builder().create()?;

    let mut child = std::process::Command::new(&args[0])
        .args(["--child", &tag, &sizes_arg, &reps.to_string()])
        .arg(&sock)
        .spawn()?;
    let (mut stream, _) = listener_sock.accept()?;
    let mut one = [0u8; 1];
    stream.read_exact(&mut one)?;
    std::thread::sleep(Duration::from_millis(200));

    let points: Vec<LidarPoint> = (0..max)
        .map(|i| LidarPoint {
            x: i as f32 * 0.001,
            y: 1.0,
            z: 0.5,
            intensity: 7.0,
        })
        .collect();
    let mut rows = Vec::new();
    // iceoryx2: ping round trips, then each size (the payload is written into the loan before the clock starts:
    // the client fills a buffer either way).
    let mut ping = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t = Instant::now();
        notifier.notify()?;
        ack.blocking_wait(|_| {})?;
        ping.push(t.elapsed().as_secs_f64() * 1e6);
    }
    let (ping_iox, _) = quantiles(ping);
    for &n in &sizes {
        let mut lat = Vec::with_capacity(reps);
        for _ in 0..reps {
            let sample = publisher.loan_slice_uninit(n)?;
            let sample = sample.write_from_fn(|i| points[i]);
            let t = Instant::now();
            sample.send()?;
            notifier.notify()?;
            ack.blocking_wait(|_| {})?;
            lat.push(t.elapsed().as_secs_f64() * 1e6 - ping_iox);
        }
        rows.push(("iceoryx2", n, quantiles(lat)));
    }
    // Socket.
    let bytes: Vec<u8> = points
        .iter()
        .flat_map(|p| [p.x, p.y, p.z, p.intensity])
        .flat_map(f32::to_le_bytes)
        .collect();
    let mut ping = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t = Instant::now();
        stream.write_all(&[1])?;
        stream.read_exact(&mut one)?;
        ping.push(t.elapsed().as_secs_f64() * 1e6);
    }
    let (ping_uds, _) = quantiles(ping);
    for &n in &sizes {
        let mut lat = Vec::with_capacity(reps);
        for _ in 0..reps {
            let t = Instant::now();
            stream.write_all(&bytes[..n * 16])?;
            stream.read_exact(&mut one)?;
            lat.push(t.elapsed().as_secs_f64() * 1e6 - ping_uds);
        }
        rows.push(("unix socket", n, quantiles(lat)));
    }
    child.wait()?;
    let _ = std::fs::remove_dir_all(&dir);
    println!(
        "one-way hand-off latency (round trip minus a 1-byte ping: iceoryx2 {ping_iox:.0} us, socket {ping_uds:.0} us), {reps} reps"
    );
    println!("| transport | points | MB | p50 us | p99 us |");
    println!("|---|---:|---:|---:|---:|");
    for (t, n, (p50, p99)) in rows {
        println!(
            "| {t} | {n} | {:.2} | {p50:.0} | {p99:.0} |",
            n as f64 * 16.0 / 1e6
        );
    }
    Ok(())
}
