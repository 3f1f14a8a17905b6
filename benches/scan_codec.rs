//! The scan payload of a remote robot (`mcl_dlf_proto::scan_codec`) on a real HDL-32E scan (NCLT `velodyne_sync`):
//! bytes per scan and the link it needs at 10 Hz, encode and decode time with points/s, and the largest
//! coordinate error, for each encoding with and without LZ4. Baseline in the same run: a plain copy of the points
//! (what a transport of the raw `[LidarPoint]` slice costs). The sizing, a 70k-point HDL-32E scan on a
//! 100 Mbit/s link at 10 Hz, is the last column, scaled from this scan's bytes per point.
//! `cargo bench --bench scan_codec [-- SCAN.bin] [--repeat N]`; prints a Markdown table. Timings are medians of N
//! runs after one warm-up; never used in pass/fail tests.

use mcl_dlf::cloud::{CloudFormat, read_cloud};
use mcl_dlf_proto::{LidarPoint, PointEncoding, decode_points, encode_points};
use std::path::PathBuf;
use std::time::Instant;

fn median_ms<T>(repeat: usize, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut out = f();
    let mut times = Vec::with_capacity(repeat);
    for _ in 0..repeat {
        let t0 = Instant::now();
        out = f();
        times.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    (times[times.len() / 2], out)
}

fn max_error(a: &[LidarPoint], b: &[LidarPoint]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(p, q)| {
            (p.x - q.x)
                .abs()
                .max((p.y - q.y).abs())
                .max((p.z - q.z).abs())
        })
        .fold(0.0, f32::max)
}

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    let scan = args
        .iter()
        .find(|a| a.ends_with(".bin"))
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../shared/data/real/nclt/2012-01-15/velodyne_sync/1326652795280148.bin"
            ))
        });
    let repeat = args
        .iter()
        .position(|a| a == "--repeat")
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(20usize);
    let cloud = match read_cloud(&scan, Some(CloudFormat::Nclt)) {
        Ok(r) => r.cloud,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    let points: Vec<LidarPoint> = cloud
        .points
        .iter()
        .enumerate()
        .map(|(i, p)| LidarPoint {
            x: p.x,
            y: p.y,
            z: p.z,
            intensity: cloud.intensity.as_ref().map_or(0.0, |v| v[i]),
        })
        .collect();
    let n = points.len();
    println!(
        "scan {} ({n} points), median of {repeat} runs\n",
        scan.display()
    );
    println!(
        "| encoding | LZ4 | bytes / scan | of raw | Mbit/s at 10 Hz | encode ms | decode ms | decode Mpoints/s | max error mm | 70k points at 10 Hz, Mbit/s |"
    );
    println!("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|");
    let (copy_ms, copied) = median_ms(repeat, || points.clone());
    let raw_bytes = n * std::mem::size_of::<LidarPoint>();
    let mbit = |bytes: usize| bytes as f64 * 8.0 * 10.0 / 1e6;
    println!(
        "| copy of the `[LidarPoint]` slice (baseline) | – | {raw_bytes} | 1.00 | {:.1} | {copy_ms:.3} | – | {:.0} | 0 | {:.1} |",
        mbit(raw_bytes),
        n as f64 / copy_ms / 1e3,
        mbit(raw_bytes) * 70_000.0 / n as f64
    );
    drop(copied);
    for (name, encoding) in [
        ("f32", PointEncoding::F32),
        ("f16", PointEncoding::F16),
        ("quantized 5 mm", PointEncoding::Quantized { step_m: 0.005 }),
    ] {
        for lz4 in [false, true] {
            let (enc_ms, bytes) = median_ms(repeat, || encode_points(&points, encoding, lz4));
            let bytes = match bytes {
                Ok(b) => b,
                Err(e) => {
                    eprintln!("{name}: {e}");
                    std::process::exit(1);
                }
            };
            let (dec_ms, back) = median_ms(repeat, || decode_points(&bytes, n));
            let back = back.unwrap_or_default();
            println!(
                "| {name} | {} | {} | {:.2} | {:.1} | {enc_ms:.3} | {dec_ms:.3} | {:.0} | {:.1} | {:.1} |",
                if lz4 { "yes" } else { "no" },
                bytes.len(),
                bytes.len() as f64 / raw_bytes as f64,
                mbit(bytes.len()),
                n as f64 / dec_ms / 1e3,
                max_error(&points, &back) * 1e3,
                mbit(bytes.len()) * 70_000.0 / n as f64
            );
        }
    }
}
