//! Preprocessing benchmark on a real KITTI scan: crop 50 m, voxel 0.1 m and 0.5 m, RANSAC ground removal and k-NN
//! normals, with points/s, side by side with Open3D (benches/peers/preprocess_open3d.py) on the same scan in the same
//! run. `cargo bench --bench preprocess [-- SCAN.bin] [--repeat N] [--no-peer]`; prints a Markdown table.
//! Timings are medians of N runs after one warm-up; never used in pass/fail tests.

use mcl_dlf::cloud::filters::{PlaneRansacParams, crop_range, remove_ground, voxel_downsample};
use mcl_dlf::cloud::normals::{NormalParams, estimate_normals};
use mcl_dlf::cloud::{CloudFormat, PointCloud, read_cloud};
use std::path::PathBuf;
use std::process::Command;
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

struct Row {
    step: &'static str,
    input: usize,
    ms: f64,
    out: usize,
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
                "/../shared/data/real/kitti/sequences/00/velodyne/000094.bin"
            ))
        });
    let repeat = args
        .iter()
        .position(|a| a == "--repeat")
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(10usize);
    let cloud = match read_cloud(&scan, Some(CloudFormat::Kitti)) {
        Ok(r) => r.cloud,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    let ransac = PlaneRansacParams {
        distance_threshold: 0.1,
        iterations: 1000,
        seed: 0,
    };
    let mut rows = Vec::new();
    let (ms, cropped) = median_ms(repeat, || crop_range(&cloud, 0.0, 50.0));
    rows.push(Row {
        step: "crop_50m",
        input: cloud.len(),
        ms,
        out: cropped.len(),
    });
    for (step, v) in [("voxel_0.1", 0.1f32), ("voxel_0.5", 0.5)] {
        let (ms, out) = median_ms(repeat, || voxel_downsample(&cropped, v));
        rows.push(Row {
            step,
            input: cropped.len(),
            ms,
            out: out.len(),
        });
    }
    let (ms, (rest, fit)) = median_ms(repeat, || remove_ground(&cropped, &ransac));
    if let Some(f) = &fit {
        eprintln!(
            "our ground plane: normal ({:.4}, {:.4}, {:.4}), d {:.3}, {} inliers",
            f.normal.x,
            f.normal.y,
            f.normal.z,
            f.d,
            f.inliers.len()
        );
    }
    rows.push(Row {
        step: "ground_ransac",
        input: cropped.len(),
        ms,
        out: rest.len(),
    });
    let down: PointCloud = voxel_downsample(&cropped, 0.1);
    let params = NormalParams {
        k: 20,
        ..Default::default()
    };
    let (ms, nr) = median_ms(repeat, || estimate_normals(&down, &params));
    rows.push(Row {
        step: "normals_k20",
        input: down.len(),
        ms,
        out: nr.normals.len() - nr.undefined(),
    });

    let peer = if args.iter().any(|a| a == "--no-peer") {
        None
    } else {
        let script = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/benches/peers/preprocess_open3d.py"
        );
        match Command::new("python3")
            .arg(script)
            .arg(&scan)
            .args(["--repeat", &repeat.to_string()])
            .output()
        {
            Ok(o) if o.status.success() => {
                serde_json::from_slice::<serde_json::Value>(&o.stdout).ok()
            }
            Ok(o) => {
                eprintln!("peer failed: {}", String::from_utf8_lossy(&o.stderr));
                None
            }
            Err(e) => {
                eprintln!("peer not run: {e}");
                None
            }
        }
    };
    println!(
        "scan {} ({} points), median of {repeat} runs, {} rayon threads",
        scan.display(),
        cloud.len(),
        rayon::current_num_threads()
    );
    if let Some(p) = &peer {
        println!("peer: Open3D {}", p["open3d"].as_str().unwrap_or("?"));
    }
    println!();
    println!(
        "| step | input pts | ours ms | ours Mpts/s | ours out | Open3D ms | Open3D out | Open3D/ours time |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|");
    for r in &rows {
        let mpts = r.input as f64 / (r.ms * 1e-3) / 1e6;
        let (pms, pout) = peer
            .as_ref()
            .map(|p| {
                (
                    p["steps"][r.step]["ms"].as_f64(),
                    p["steps"][r.step]["out"].as_u64(),
                )
            })
            .unwrap_or((None, None));
        println!(
            "| {} | {} | {:.2} | {:.2} | {} | {} | {} | {} |",
            r.step,
            r.input,
            r.ms,
            mpts,
            r.out,
            pms.map_or("-".into(), |v| format!("{v:.2}")),
            pout.map_or("-".into(), |v| v.to_string()),
            pms.map_or("-".into(), |v| format!("{:.2}", v / r.ms)),
        );
    }
    if let Some(p) = &peer {
        println!();
        println!("Open3D steps: {}", p["steps"]);
    }
}
