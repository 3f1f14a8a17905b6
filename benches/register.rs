//! Registration benchmark on the real pairs (small_gicp, KITTI 00 94→95 and 198→199), side by side with the peers
//! of `benches/peers/register_peers.py` (Open3D point-to-plane ICP, Open3D correspondence RANSAC on **our**
//! correspondences, small_gicp point-to-plane ICP, KISS-ICP) on the same clouds in the same run, plus the fine step
//! without the network (matching + RANSAC + ICP) on ~5k-point clouds.
//! `cargo bench --bench register [-- --repeat N] [--no-peer] [--fine-only] [--tracking] [--icp-only]`; prints Markdown tables. Timings are medians of N runs
//! after one warm-up; never used in pass/fail tests.

use mcl_dlf::cloud::filters::voxel_downsample;
use mcl_dlf::cloud::normals::estimate_normals;
use mcl_dlf::cloud::{PointCloud, read_cloud};
use mcl_dlf::dataset::kitti::{read_calib_tr, read_poses};
use mcl_dlf::geometry::{kitti_lidar_pose, pose_to_4x4};
use mcl_dlf::register::icp::{
    CorrespondenceSearch, IcpParams, IcpTarget, RobustKernel, point_to_plane,
};
use mcl_dlf::register::local_map::{LocalMap, Neighbourhood};
use mcl_dlf::register::matching::{MatchParams, match_features};
use mcl_dlf::register::pipeline::{Polish, fpfh_features};
use mcl_dlf::register::ransac::{RansacParams, ransac};
use mcl_dlf::register::{Features, Method, PipelineConfig, register_clouds, register_features};
use nalgebra::{Isometry3, Matrix4, Point3, Vector3};
use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

const REAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data/real");
const VOXEL: f32 = 0.3;
const RUNS: u64 = 10;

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

/// CPU time (user + system, all threads) of this process so far, milliseconds, from `/proc/self/stat` (clock
/// ticks of 10 ms); NaN where unavailable.
fn cpu_ms() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the parenthesised command name: state is field 3, utime 14, stime 15.
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<f64> = rest
        .split_whitespace()
        .skip(11)
        .take(2)
        .filter_map(|x| x.parse().ok())
        .collect();
    if f.len() == 2 {
        (f[0] + f[1]) * 10.0
    } else {
        f64::NAN
    }
}

/// Mean CPU time per call of `f` over `calls` calls, milliseconds (wall time on a loaded machine overstates the
/// work; CPU time summed over threads is what an idle 2-core machine would spread over its cores).
fn cpu_per_call<T>(calls: usize, mut f: impl FnMut() -> T) -> f64 {
    let c0 = cpu_ms();
    for _ in 0..calls {
        std::hint::black_box(f());
    }
    (cpu_ms() - c0) / calls as f64
}

fn err(est: &Isometry3<f64>, truth: &Isometry3<f64>) -> (f64, f64) {
    let e = est.inverse() * truth;
    (e.translation.vector.norm(), e.rotation.angle().to_degrees())
}

fn load(rel: &str) -> PointCloud {
    match read_cloud(&Path::new(REAL).join(rel), None) {
        Ok(r) => r.cloud,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    }
}

fn pairs() -> Vec<(&'static str, PointCloud, PointCloud, Isometry3<f64>)> {
    let text = std::fs::read_to_string(Path::new(REAL).join("small_gicp/T_target_source.txt"))
        .unwrap_or_default();
    let v: Vec<f64> = text
        .split_whitespace()
        .filter_map(|s| s.parse().ok())
        .collect();
    let m = if v.len() == 16 {
        Matrix4::from_row_slice(&v)
    } else {
        Matrix4::identity()
    };
    let rot = nalgebra::Rotation3::from_matrix(&m.fixed_view::<3, 3>(0, 0).into_owned());
    let sg = Isometry3::from_parts(
        Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]).into(),
        nalgebra::UnitQuaternion::from_rotation_matrix(&rot),
    );
    let mut out = vec![(
        "small_gicp",
        load("small_gicp/source.ply"),
        load("small_gicp/target.ply"),
        sg,
    )];
    let tr = read_calib_tr(&Path::new(REAL).join("kitti/sequences/00/calib.txt"));
    let poses = read_poses(&Path::new(REAL).join("kitti/poses/00.txt"));
    if let (Ok(tr), Ok(poses)) = (tr, poses) {
        for (name, s, t) in [
            ("kitti 94→95", 94usize, 95usize),
            ("kitti 198→199", 198, 199),
        ] {
            let truth =
                kitti_lidar_pose(&poses[t], &tr).inverse() * kitti_lidar_pose(&poses[s], &tr);
            out.push((
                name,
                load(&format!("kitti/sequences/00/velodyne/{s:06}.bin")),
                load(&format!("kitti/sequences/00/velodyne/{t:06}.bin")),
                truth,
            ));
        }
    }
    out
}

fn write_xyz(path: &Path, pts: &[Point3<f32>]) {
    let bytes: Vec<u8> = pts
        .iter()
        .flat_map(|p| [p.x, p.y, p.z])
        .flat_map(|v| v.to_le_bytes())
        .collect();
    if let Err(e) = std::fs::write(path, bytes) {
        eprintln!("error: writing {}: {e}", path.display());
        std::process::exit(1);
    }
}

fn row_f(v: &Value, k: &str) -> f64 {
    v[k].as_f64().unwrap_or(f64::NAN)
}

/// Nanoseconds per exact nearest-point query of `source` at `at` against `tgt`: kiddo's k-d tree (what the ICP
/// used before), ours unbounded, and ours as a late ICP pass asks: within 1 m, seeded with the answer 2 cm and
/// 0.1° away (the last pass's).
fn nearest_query_ns(
    tgt: &PointCloud,
    target: &IcpTarget,
    source: &[Point3<f32>],
    at: &Isometry3<f64>,
    repeat: usize,
) -> Value {
    let pts: Vec<[f32; 3]> = tgt.points.iter().map(|p| [p.x, p.y, p.z]).collect();
    let Ok(kd) = kiddo::KdTree::<f32, u32, kiddo::Eytzinger, kiddo::FlatVec<f32, u32, 3, 16>, 3, 16>::new_from_slice(&pts)
    else {
        return Value::Null;
    };
    let q: Vec<[f32; 3]> = source
        .iter()
        .map(|p| {
            let t = at * p.cast::<f64>();
            [t.x as f32, t.y as f32, t.z as f32]
        })
        .collect();
    let last = at
        * Isometry3::new(
            Vector3::new(0.02, 0.0, 0.0),
            Vector3::new(0.0, 0.0, 0.1f64.to_radians()),
        );
    let seeds: Vec<usize> = source
        .iter()
        .map(|p| {
            let t = last * p.cast::<f64>();
            target.nearest(&[t.x as f32, t.y as f32, t.z as f32]).0
        })
        .collect();
    let ns = |f: &dyn Fn(&[f32; 3], usize) -> f32| {
        let mut runs: Vec<f64> = (0..repeat.max(1))
            .map(|_| {
                let t = Instant::now();
                let s: f32 = q.iter().zip(&seeds).map(|(p, &s)| f(p, s)).sum();
                std::hint::black_box(s);
                t.elapsed().as_secs_f64() * 1e9 / q.len().max(1) as f64
            })
            .collect();
        runs.sort_by(f64::total_cmp);
        runs[runs.len() / 2]
    };
    json!({
        "kiddo": ns(&|p, _| kd.query(p).nearest_one::<kiddo::SquaredEuclidean<f32>>().execute().distance),
        "ours": ns(&|p, _| target.nearest(p).1),
        "seeded": ns(&|p, s| target.nearest_within(p, 1.0, s).map_or(0.0, |b| b.1)),
    })
}

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    let repeat = args
        .iter()
        .position(|a| a == "--repeat")
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(5usize);
    if args.iter().any(|a| a == "--fine-only") {
        fine_step(repeat);
        return;
    }
    if args.iter().any(|a| a == "--tracking") {
        tracking_step(repeat);
        return;
    }
    // The ICP rows alone, without peers (for profiling the kernel).
    let icp_only = args.iter().any(|a| a == "--icp-only");
    if icp_only {
        println!(
            "| pair | source pts | graph-walk early-stop ms | err | iterations | k-d tree early-stop ms | err | iterations | k-d tree (Open3D rule) ms | err | iterations |"
        );
        println!("|---|---:|---:|---|---:|---:|---|---:|---:|---|---:|");
    }
    let work = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/target/register-bench"
    ));
    if let Err(e) = std::fs::create_dir_all(&work) {
        eprintln!("error: {}: {e}", work.display());
        std::process::exit(1);
    }
    let cfg = PipelineConfig::for_voxel(VOXEL);
    let turn = Isometry3::new(
        Vector3::zeros(),
        Vector3::new(0.0, 0.0, std::f64::consts::PI),
    );
    // The ICP comparison: single stage, 1 m, no kernel, Open3D's default 30 iterations and 1e-6 criteria.
    let icp_same = IcpParams {
        max_iterations: 30,
        min_update: 0.0,
        kernel: RobustKernel::None,
        ..IcpParams::reference()
    };
    let pert = Isometry3::new(
        Vector3::new(0.5, 0.3, 0.0),
        Vector3::new(0.0, 0.0, 5f64.to_radians()),
    );
    let mut manifest = Vec::new();
    let mut ours = Vec::new();
    for (name, source, target, truth) in pairs() {
        let slug = name.replace(['→', ' '], "_");
        let src = voxel_downsample(&source.without_non_finite().0, VOXEL);
        let tgt = voxel_downsample(&target.without_non_finite().0, VOXEL);
        write_xyz(&work.join(format!("{slug}_src.xyz")), &src.points);
        write_xyz(&work.join(format!("{slug}_tgt.xyz")), &tgt.points);
        let init = pert * truth;
        let Ok(icp_target) = IcpTarget::new(&tgt, &cfg.icp.normals) else {
            eprintln!("error: ICP target for {name}");
            continue;
        };
        let (icp_ms, r) = median_ms(repeat, || {
            point_to_plane(&src.points, &icp_target, &init, &icp_same)
        });
        let (icp_e, icp_it) = r.as_ref().map_or(((f64::NAN, f64::NAN), 0), |r| {
            (err(&r.transform, &truth), r.iterations)
        });
        // The same ICP with the graph-walk correspondence search (its kNN graph built once, timed apart).
        let icp_walk = IcpParams {
            correspondence: CorrespondenceSearch::GraphWalk { exact_every: 5 },
            ..icp_same
        };
        let t_graph = Instant::now();
        icp_target.prepare_graph();
        let graph_ms = t_graph.elapsed().as_secs_f64() * 1e3;
        let (walk_ms, r) = median_ms(repeat, || {
            point_to_plane(&src.points, &icp_target, &init, &icp_walk)
        });
        let walk_e = r
            .as_ref()
            .map_or((f64::NAN, f64::NAN), |r| err(&r.transform, &truth));
        // The graph walk with small_gicp's kind of stopping rule (an update below 1e-3 m and 1e-3 rad) instead of
        // Open3D's (fitness and RMSE changing by less than 1e-6), which is what small_gicp is timed with.
        let icp_early = IcpParams {
            min_update: 1e-3,
            ..icp_walk
        };
        let (early_ms, r) = median_ms(repeat, || {
            point_to_plane(&src.points, &icp_target, &init, &icp_early)
        });
        let (early_e, early_it) = r.as_ref().map_or(((f64::NAN, f64::NAN), 0), |r| {
            (err(&r.transform, &truth), r.iterations)
        });
        let nn_row = nearest_query_ns(&tgt, &icp_target, &src.points, &truth, repeat);
        // The exact search every pass with the same stopping rule.
        let icp_exact_early = IcpParams {
            correspondence: CorrespondenceSearch::KdTree,
            ..icp_early
        };
        let (xearly_ms, r) = median_ms(repeat, || {
            point_to_plane(&src.points, &icp_target, &init, &icp_exact_early)
        });
        let (xearly_e, xearly_it) = r.as_ref().map_or(((f64::NAN, f64::NAN), 0), |r| {
            (err(&r.transform, &truth), r.iterations)
        });
        if icp_only {
            println!(
                "| {name} | {} | {early_ms:.2} | {:.3} m / {:.2}° | {early_it} | {xearly_ms:.2} | {:.3} m / {:.2}° | {xearly_it} | {icp_ms:.2} | {:.3} m / {:.2}° | {icp_it} |",
                src.len(),
                early_e.0,
                early_e.1,
                xearly_e.0,
                xearly_e.1,
                icp_e.0,
                icp_e.1
            );
            continue;
        }
        // The same ICP on the voxel-hash search of `register::local_map` (1 m cells: 27 of them are exact within
        // the 1 m threshold, 7 are the face neighbours), on the same points and normals.
        let normals = estimate_normals(&tgt, &cfg.icp.normals);
        let mut voxel_rows = Vec::new();
        for (label, hood) in [
            ("27", Neighbourhood::TwentySeven),
            ("7", Neighbourhood::Seven),
        ] {
            let t_build = Instant::now();
            let Ok(mut local) = LocalMap::new(1.0, 0.001, hood) else {
                continue;
            };
            if local
                .insert(0, &Isometry3::identity(), &tgt.points, &normals.normals)
                .is_err()
            {
                continue;
            }
            let build_ms = t_build.elapsed().as_secs_f64() * 1e3;
            let (ms, r) = median_ms(repeat, || local.align(&src.points, &init, &icp_same));
            let (e, it) = r.as_ref().map_or(((f64::NAN, f64::NAN), 0), |r| {
                (err(&r.transform, &truth), r.iterations)
            });
            voxel_rows.push(
                json!({"cells": label, "ms": ms, "err": [e.0, e.1], "it": it,
                "build_ms": build_ms, "points": local.len()}),
            );
        }
        let (def_ms, r) = median_ms(repeat, || {
            register_clouds(&source, &target, Method::Icp, Some(&init), &cfg)
        });
        let def_e = r
            .as_ref()
            .map_or((f64::NAN, f64::NAN), |r| err(&r.transform, &truth));
        // RANSAC on our FPFH correspondences, as is and with the source turned 180° about z.
        let mut ransac_rows = Vec::new();
        for (label, s_cloud, t_truth) in [
            ("as is", source.clone(), truth),
            ("180°", source.transformed(&turn), truth * turn.inverse()),
        ] {
            let (Ok(fs), Ok(ft)) = (fpfh_features(&s_cloud, &cfg), fpfh_features(&target, &cfg))
            else {
                eprintln!("error: FPFH for {name}");
                continue;
            };
            let Ok(m) = match_features(&fs, &ft, &MatchParams::default()) else {
                continue;
            };
            let cs: Vec<Point3<f64>> = m
                .iter()
                .map(|x| fs.points()[x.source as usize].cast())
                .collect();
            let ct: Vec<Point3<f64>> = m
                .iter()
                .map(|x| ft.points()[x.target as usize].cast())
                .collect();
            let tag = format!(
                "{slug}_{}",
                if label == "as is" { "asis" } else { "turned" }
            );
            write_xyz(
                &work.join(format!("{tag}_csrc.xyz")),
                &cs.iter().map(|p| p.cast()).collect::<Vec<_>>(),
            );
            write_xyz(
                &work.join(format!("{tag}_ctgt.xyz")),
                &ct.iter().map(|p| p.cast()).collect::<Vec<_>>(),
            );
            let thr = cfg.ransac.inlier_threshold;
            let mut stats = Vec::new();
            for (variant, base) in [
                ("open3d preset", RansacParams::open3d(thr)),
                ("default", cfg.ransac),
            ] {
                let mut ok = 0;
                let mut times = Vec::new();
                for seed in 0..RUNS {
                    let p = RansacParams { seed, ..base };
                    let t0 = Instant::now();
                    let r = ransac(&cs, &ct, &p);
                    times.push(t0.elapsed().as_secs_f64() * 1e3);
                    if let Ok(r) = r {
                        let (et, er) = err(&r.transform, &t_truth);
                        if et < 0.2 && er < 2.0 {
                            ok += 1;
                        }
                    }
                }
                times.sort_by(f64::total_cmp);
                stats.push(json!({"variant": variant, "success": ok, "runs": RUNS, "ms": times[times.len() / 2]}));
            }
            manifest.push(
                json!({"kind": "ransac", "pair": name, "case": label, "tag": tag, "threshold": thr,
                "truth": pose_to_4x4(&t_truth), "runs": RUNS}),
            );
            ransac_rows.push(
                json!({"case": label, "correspondences": m.len(), "ours": stats, "tag": tag}),
            );
        }
        manifest.push(json!({"kind": "icp", "pair": name, "slug": slug, "init": pose_to_4x4(&init),
            "truth": pose_to_4x4(&truth), "threshold": 1.0, "normal_radius": 1.0, "normal_nn": 20, "max_iterations": 30}));
        ours.push(
            json!({"pair": name, "slug": slug, "src_pts": src.len(), "tgt_pts": tgt.len(),
            "icp_ms": icp_ms, "icp_err": [icp_e.0, icp_e.1], "icp_it": icp_it, "default_ms": def_ms,
            "walk_ms": walk_ms, "walk_err": [walk_e.0, walk_e.1], "graph_ms": graph_ms,
            "early_ms": early_ms, "early_err": [early_e.0, early_e.1], "early_it": early_it,
            "xearly_ms": xearly_ms, "xearly_err": [xearly_e.0, xearly_e.1], "xearly_it": xearly_it,
            "nn": nn_row, "default_err": [def_e.0, def_e.1], "ransac": ransac_rows, "voxel": voxel_rows}),
        );
    }
    if icp_only {
        return;
    }
    let manifest_path = work.join("manifest.json");
    if let Err(e) = std::fs::write(
        &manifest_path,
        json!({"repeat": repeat, "cases": manifest}).to_string(),
    ) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
    let peer: Option<Value> = if args.iter().any(|a| a == "--no-peer") {
        None
    } else {
        let script = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/benches/peers/register_peers.py"
        );
        match Command::new("python3")
            .arg(script)
            .arg(&manifest_path)
            .output()
        {
            Ok(o) if o.status.success() => serde_json::from_slice(&o.stdout).ok(),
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
    let peer_of = |kind: &str, pair: &str, case: Option<&str>| -> Value {
        peer.as_ref()
            .and_then(|p| p["results"].as_array())
            .and_then(|a| {
                a.iter()
                    .find(|r| {
                        r["kind"] == kind
                            && r["pair"] == pair
                            && case.is_none_or(|c| r["case"] == c)
                    })
                    .cloned()
            })
            .unwrap_or(Value::Null)
    };
    if let Some(p) = &peer {
        println!("Peers: {}\n", p["versions"]);
    }
    println!(
        "ICP from a (0.5 m, 0.3 m, 5°) perturbed guess, voxel {VOXEL} m, 1 m threshold, ≤ 30 iterations:\n"
    );
    println!(
        "| pair | src / tgt pts | ours ms | ours err | Open3D ms | Open3D err | Open3D/ours | small_gicp ms | small_gicp err | KISS-ICP ms | KISS-ICP err | ours default (2-stage, incl. normals) ms | err |"
    );
    println!("|---|---|---:|---|---:|---|---:|---:|---|---:|---|---:|---|");
    let e2 = |v: &Value| -> String {
        match v.as_array() {
            Some(a) if a.len() == 2 => format!(
                "{:.3} m / {:.2}°",
                a[0].as_f64().unwrap_or(f64::NAN),
                a[1].as_f64().unwrap_or(f64::NAN)
            ),
            _ => "-".into(),
        }
    };
    for o in &ours {
        let pair = o["pair"].as_str().unwrap_or("");
        let p = peer_of("icp", pair, None);
        println!(
            "| {pair} | {} / {} | {:.1} | {} | {:.1} | {} | {:.2} | {:.1} | {} | {:.1} | {} | {:.1} | {} |",
            o["src_pts"],
            o["tgt_pts"],
            row_f(o, "icp_ms"),
            e2(&o["icp_err"]),
            row_f(&p["open3d"], "ms"),
            e2(&p["open3d"]["err"]),
            row_f(&p["open3d"], "ms") / row_f(o, "icp_ms"),
            row_f(&p["small_gicp"], "ms"),
            e2(&p["small_gicp"]["err"]),
            row_f(&p["kiss_icp"], "ms"),
            e2(&p["kiss_icp"]["err"]),
            row_f(o, "default_ms"),
            e2(&o["default_err"]),
        );
    }
    println!(
        "\nThe same ICP with the graph-walk correspondence search (k-d tree every 5th and the final pass):\n"
    );
    println!(
        "| pair | ours graph-walk ms | err | graph build ms (once per target) | Open3D / ours graph-walk | ours k-d tree / graph-walk |"
    );
    println!("|---|---:|---|---:|---:|---:|");
    for o in &ours {
        let pair = o["pair"].as_str().unwrap_or("");
        let p = peer_of("icp", pair, None);
        println!(
            "| {pair} | {:.1} | {} | {:.1} | {:.2} | {:.2} |",
            row_f(o, "walk_ms"),
            e2(&o["walk_err"]),
            row_f(o, "graph_ms"),
            row_f(&p["open3d"], "ms") / row_f(o, "walk_ms"),
            row_f(o, "icp_ms") / row_f(o, "walk_ms"),
        );
    }
    println!(
        "\nOurs stopping on an update below 1e-3 m and 1e-3 rad (small_gicp's kind of rule), beside small_gicp's single-stage point-to-plane ICP on the same clouds (its `KdTree` and normals from 20 neighbours built before timing):\n"
    );
    println!(
        "| pair | ours graph-walk ms | err | iterations | ours k-d tree every pass ms | err | iterations | small_gicp ms | small_gicp err | iterations | small_gicp / ours graph-walk | small_gicp / ours k-d tree |"
    );
    println!("|---|---:|---|---:|---:|---|---:|---:|---|---:|---:|---:|");
    for o in &ours {
        let pair = o["pair"].as_str().unwrap_or("");
        let p = peer_of("icp", pair, None);
        println!(
            "| {pair} | {:.1} | {} | {} | {:.1} | {} | {} | {:.1} | {} | {} | {:.2} | {:.2} |",
            row_f(o, "early_ms"),
            e2(&o["early_err"]),
            o["early_it"],
            row_f(o, "xearly_ms"),
            e2(&o["xearly_err"]),
            o["xearly_it"],
            row_f(&p["small_gicp"], "ms"),
            e2(&p["small_gicp"]["err"]),
            p["small_gicp"]["iterations"],
            row_f(&p["small_gicp"], "ms") / row_f(o, "early_ms"),
            row_f(&p["small_gicp"], "ms") / row_f(o, "xearly_ms"),
        );
    }
    println!(
        "\nThe exact nearest-point query of the ICP passes, one thread, the source points at the true pose (ns per query, median of {repeat} rounds over all points):\n"
    );
    println!(
        "| pair | queries | kiddo `KdTree` (Eytzinger, 16-point flat leaves) | ours, unbounded | ours within 1 m, seeded with the answer at the truth | kiddo / ours seeded |"
    );
    println!("|---|---:|---:|---:|---:|---:|");
    for o in &ours {
        let nn = &o["nn"];
        println!(
            "| {} | {} | {:.0} | {:.0} | {:.0} | {:.2} |",
            o["pair"].as_str().unwrap_or(""),
            o["src_pts"],
            row_f(nn, "kiddo"),
            row_f(nn, "ours"),
            row_f(nn, "seeded"),
            row_f(nn, "kiddo") / row_f(nn, "seeded"),
        );
    }
    println!(
        "\nThe same ICP with the voxel-hash search of the tracking local map (1 m cells; 27 cells: exact within 1 m, 7: the face neighbours):\n"
    );
    println!(
        "| pair | cells | ours voxel ms | err | iterations | map build ms (once per target) | small_gicp ms | small_gicp / ours voxel | ours k-d tree / voxel |"
    );
    println!("|---|---:|---:|---|---:|---:|---:|---:|---:|");
    for o in &ours {
        let pair = o["pair"].as_str().unwrap_or("");
        let p = peer_of("icp", pair, None);
        for v in o["voxel"].as_array().into_iter().flatten() {
            println!(
                "| {pair} | {} | {:.1} | {} | {} | {:.1} | {:.1} | {:.2} | {:.2} |",
                v["cells"].as_str().unwrap_or(""),
                row_f(v, "ms"),
                e2(&v["err"]),
                v["it"],
                row_f(v, "build_ms"),
                row_f(&p["small_gicp"], "ms"),
                row_f(&p["small_gicp"], "ms") / row_f(v, "ms"),
                row_f(o, "icp_ms") / row_f(v, "ms"),
            );
        }
    }
    println!(
        "\nRANSAC on our FPFH mutual matches ({RUNS} seeds each; success = within 0.2 m / 2°):\n"
    );
    println!(
        "| pair | case | matches | ours (Open3D preset) ok / ms | ours (default: edge check + refit) ok / ms | Open3D ok / ms | Open3D / ours-preset time |"
    );
    println!("|---|---|---:|---:|---:|---:|---:|");
    for o in &ours {
        let pair = o["pair"].as_str().unwrap_or("");
        for r in o["ransac"].as_array().into_iter().flatten() {
            let case = r["case"].as_str().unwrap_or("");
            let p = peer_of("ransac", pair, Some(case));
            let s = &r["ours"];
            println!(
                "| {pair} | {case} | {} | {}/{} / {:.2} | {}/{} / {:.2} | {}/{} / {:.1} | {:.1} |",
                r["correspondences"],
                s[0]["success"],
                RUNS,
                row_f(&s[0], "ms"),
                s[1]["success"],
                RUNS,
                row_f(&s[1], "ms"),
                p["success"],
                RUNS,
                row_f(&p, "ms"),
                row_f(&p, "ms") / row_f(&s[0], "ms"),
            );
        }
    }
    fine_step(repeat);
}

/// Matching + RANSAC + ICP on ~5k-point clouds (KITTI 94→95 downsampled to 0.75 m), with FPFH features and the ICP
/// target prepared beforehand (as a map node's would be), and the matching alone with 192-d features.
fn fine_step(repeat: usize) {
    let tr = read_calib_tr(&Path::new(REAL).join("kitti/sequences/00/calib.txt"));
    let poses = read_poses(&Path::new(REAL).join("kitti/poses/00.txt"));
    let (Ok(tr), Ok(poses)) = (tr, poses) else {
        return;
    };
    let truth = kitti_lidar_pose(&poses[95], &tr).inverse() * kitti_lidar_pose(&poses[94], &tr);
    let s = load("kitti/sequences/00/velodyne/000094.bin");
    let t = load("kitti/sequences/00/velodyne/000095.bin");
    let v = 0.75f32;
    let mut cfg = PipelineConfig::for_voxel(v);
    cfg.feature_voxel = v;
    cfg.feature_normals.radius = Some(2.0 * v);
    cfg.fpfh = mcl_dlf::register::fpfh::FpfhParams::for_voxel(v);
    cfg.ransac.inlier_threshold = 1.5 * v as f64;
    let (Ok(fs), Ok(ft)) = (fpfh_features(&s, &cfg), fpfh_features(&t, &cfg)) else {
        return;
    };
    let sd = voxel_downsample(&s, v);
    let Ok(target) = IcpTarget::new(&voxel_downsample(&t, v), &cfg.icp.normals) else {
        return;
    };
    let icp = IcpParams {
        max_correspondence_distance: 1.5,
        ..cfg.icp
    };
    let (ms, r) = median_ms(repeat, || {
        register_features(
            &fs,
            &ft,
            &cfg.matching,
            &cfg.ransac,
            Some(Polish {
                source: &sd.points,
                target: &target,
                params: &icp,
                coarse: None,
            }),
        )
    });
    println!(
        "\nFine step without the network, KITTI 94→95 at {v} m voxels ({} / {} feature points, FPFH 33-d):\n",
        fs.len(),
        ft.len()
    );
    let cpu = cpu_per_call(20, || {
        register_features(
            &fs,
            &ft,
            &cfg.matching,
            &cfg.ransac,
            Some(Polish {
                source: &sd.points,
                target: &target,
                params: &icp,
                coarse: None,
            }),
        )
    });
    println!("| stage | ms |\n|---|---:|");
    if let Ok(r) = &r {
        let (et, er) = err(&r.transform, &truth);
        println!(
            "| matching | {:.1} |\n| RANSAC | {:.1} |\n| ICP | {:.1} |\n| total (median of {repeat}) | {ms:.1} |\n\
             | CPU time per call, both threads (mean of 20) | {cpu:.1} |",
            r.timings.matching_ms, r.timings.ransac_ms, r.timings.icp_ms
        );
        println!(
            "\nresult: {et:.3} m / {er:.2}°, {} matches, {} ICP inliers",
            r.correspondences, r.inliers
        );
    }
    dlf_fine_step(repeat, &s, &t, &truth);
    // 192-d features of the same size, random: the matching cost for network features.
    let n = fs.len();
    let mut x = 1u64;
    let mut rnd = || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 40) as f32 / (1u64 << 24) as f32
    };
    let a = Features::new(
        "a",
        fs.points().to_vec(),
        (0..n * 192).map(|_| rnd()).collect(),
        192,
    );
    let b = Features::new(
        "b",
        fs.points().to_vec(),
        (0..n * 192).map(|_| rnd()).collect(),
        192,
    );
    if let (Ok(a), Ok(b)) = (a, b) {
        let (ms, _) = median_ms(repeat, || match_features(&a, &b, &MatchParams::default()));
        println!("\nmutual matching of {n} × {n} 192-d features: {ms:.1} ms");
    }
    // The matcher's variants on the FPFH features, same run: the fused one-pass argmins with the default blocks,
    // with the previous default blocks (256 × 2048), and the ratio-test path (best two per row, scalar).
    println!(
        "\n| matching of the FPFH features | wall ms (median) | CPU ms per call (mean of 20) |\n|---|---:|---:|"
    );
    for (label, p) in [
        ("fused, blocks 256 × 2048 (default)", MatchParams::default()),
        (
            "fused, blocks 128 × 1024",
            MatchParams {
                block_rows: 128,
                block_cols: 1024,
                ..MatchParams::default()
            },
        ),
        (
            "fused, blocks 64 × 512",
            MatchParams {
                block_rows: 64,
                block_cols: 512,
                ..MatchParams::default()
            },
        ),
        (
            "fused, blocks 32 × 4096",
            MatchParams {
                block_rows: 32,
                block_cols: 4096,
                ..MatchParams::default()
            },
        ),
        (
            "ratio test 0.999 (scalar best-two pass)",
            MatchParams {
                ratio: 0.999,
                ..MatchParams::default()
            },
        ),
    ] {
        let (ms, _) = median_ms(repeat, || match_features(&fs, &ft, &p));
        let cpu = cpu_per_call(20, || match_features(&fs, &ft, &p));
        println!("| {label} | {ms:.1} | {cpu:.1} |");
    }
    let (n, m, d) = (fs.len(), ft.len(), fs.dim());
    let mut out = vec![0.0f32; n * m];
    let (ms, _) = median_ms(repeat, || {
        mcl_dlf::linalg::matmul_abt(fs.data(), ft.data(), n, m, d, &mut out, true)
    });
    let cpu = cpu_per_call(20, || {
        mcl_dlf::linalg::matmul_abt(fs.data(), ft.data(), n, m, d, &mut out, true)
    });
    println!("| the {n} × {m} × {d} product alone (one parallel GEMM) | {ms:.1} | {cpu:.1} |");
}

/// The fine step of `dlf+icp` as the localizer runs it, without the network: the shipped model's local features of
/// KITTI 94 and 95 cropped to 30 m (voxel chosen for about 5k feature points, the node-cloud size),
/// mutual matching, RANSAC and the ICP polish on the 0.3 m clouds of the same crop.
fn dlf_fine_step(repeat: usize, s: &PointCloud, t: &PointCloud, truth: &Isometry3<f64>) {
    let weights =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("models/minkunext-tiny-sim.safetensors");
    let Ok((model, _)) = mcl_dlf::net::weights::load_any(&weights) else {
        println!(
            "(no shipped model at {}: DLF fine step skipped)",
            weights.display()
        );
        return;
    };
    let mut net = mcl_dlf::net::MinkUNeXtDescriptor::new(model);
    net.local.voxel = 0.3;
    net.local.max_range = 22.0;
    // Node-sized clouds for ICP too: the same 30 m crop.
    let s = &mcl_dlf::cloud::filters::crop_range(s, 0.0, net.local.max_range);
    let t = &mcl_dlf::cloud::filters::crop_range(t, 0.0, net.local.max_range);
    let layer = mcl_dlf::localizer::fine::LocalLayer::default();
    let features = |c: &PointCloud| {
        let lf = net
            .local_features(&c.without_non_finite().0, layer.name())
            .ok()?;
        Features::new("local features", lf.coords_m, lf.features, lf.dim).ok()
    };
    let (Some(fs), Some(ft)) = (features(s), features(t)) else {
        return;
    };
    let cfg = PipelineConfig::default();
    // The localizer matches every point by default; 2500 is the cap its `max_match_points` setting was tried at.
    let capped = 2500;
    let (Ok(src), Ok(tgt)) = (
        mcl_dlf::register::IcpSource::new(s, &cfg),
        mcl_dlf::register::IcpTargets::new(t, &cfg),
    ) else {
        return;
    };
    println!(
        "\nFine step of dlf+icp without the network, KITTI 94→95 within {} m, the shipped model's `{}` features ({} / {} points, {}-d, voxel {} m), ICP on {} / {} points:",
        net.local.max_range,
        layer.name(),
        fs.len(),
        ft.len(),
        fs.dim(),
        net.local.voxel,
        src.fine.len(),
        tgt.fine.len()
    );
    for cap in [0, capped] {
        let matching = MatchParams {
            max_points: cap,
            ..cfg.matching
        };
        let run = || {
            register_features(
                &fs,
                &ft,
                &matching,
                &cfg.ransac,
                Some(Polish::prepared(&src, &tgt, &cfg)),
            )
        };
        let (ms, r) = median_ms(repeat, run);
        let cpu = cpu_per_call(20, run);
        fine_step_table(
            &format!(
                "{}matching {}",
                if cap == 0 {
                    ""
                } else {
                    "the localizer's default: "
                },
                if cap == 0 {
                    "every point".to_string()
                } else {
                    format!("at most {cap} source points")
                }
            ),
            repeat,
            ms,
            cpu,
            &r,
            truth,
        );
    }
}

fn fine_step_table(
    label: &str,
    repeat: usize,
    ms: f64,
    cpu: f64,
    r: &Result<mcl_dlf::register::Registration, mcl_dlf::register::RegistrationError>,
    truth: &Isometry3<f64>,
) {
    println!("\n{label}:\n");
    println!("| stage | ms |\n|---|---:|");
    if let Ok(r) = r {
        let (et, er) = err(&r.transform, truth);
        println!(
            "| matching | {:.1} |\n| RANSAC | {:.1} |\n| ICP | {:.1} |\n| total (median of {repeat}) | {ms:.1} |\n\
             | CPU time per call, both threads (mean of 20) | {cpu:.1} |",
            r.timings.matching_ms, r.timings.ransac_ms, r.timings.icp_ms
        );
        println!(
            "\nresult: {et:.3} m / {er:.2}°, {} matches, {} ICP inliers",
            r.correspondences, r.inliers
        );
    } else if let Err(e) = r {
        println!("| failed | {e} |");
    }
}

/// The scan-to-local-map step of scan tracking on a simulated drive (the `tiny` world, HDL-32E, seed 1): a
/// Scan Context map of the three mapping drives, the local map of the 3 nodes nearest to each scan of a later drive
/// (points every 0.25 m, normals from 20 neighbours), the scan at 0.5 m voxels, a warm start off the ground truth
/// by what odometry drifts between two scans (2 cm, 1 cm, 0.2°), ≤ 15 iterations, 0.5 m threshold, Huber 0.1 m.
/// Ours (voxel-hash search, 7 cells) beside the same ICP on a k-d tree over the same local map.
fn tracking_step(repeat: usize) {
    const MAPPING: [&str; 3] = ["2025-01-15", "2025-02-04", "2025-02-19"];
    use mcl_dlf::map::Map;
    use mcl_dlf::map::builder::{BuildOptions, build_map};
    use mcl_dlf::map::descriptor::build_descriptor;
    use mcl_dlf::map::format::write_map;
    use mcl_dlf::net::descriptor::DescriptorKind;
    use mcl_dlf::sim::{self, SimOptions, WorldPreset};
    let work = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/target/register-bench/tracking"
    ));
    let data = work.join("tiny");
    let map_path = work.join("map.safetensors");
    if !work.join(".complete").exists() {
        let opts = SimOptions {
            scan_spacing: 1.0,
            ..SimOptions::default()
        };
        let _ = std::fs::remove_dir_all(&data);
        let built = sim::generate(WorldPreset::Tiny, 1, &opts, &data)
            .map_err(|e| e.to_string())
            .and_then(|_| {
                build_descriptor(DescriptorKind::Scancontext, None).map_err(|e| e.to_string())
            })
            .and_then(|(d, id)| {
                build_map(
                    &data,
                    &MAPPING.map(String::from),
                    d.as_ref(),
                    &id,
                    &BuildOptions::default(),
                    &|| {},
                )
                .map_err(|e| e.to_string())
            })
            .and_then(|m| write_map(&map_path, &m).map_err(|e| e.to_string()))
            .and_then(|_| std::fs::write(work.join(".complete"), b"").map_err(|e| e.to_string()));
        if let Err(e) = built {
            eprintln!("error: tracking world: {e}");
            std::process::exit(1);
        }
    }
    let (Ok(map), Ok(session)) = (
        Map::open(&map_path),
        mcl_dlf::dataset::open(&data.join("2025-06-15")),
    ) else {
        eprintln!("error: tracking world unreadable");
        std::process::exit(1);
    };
    let Ok(nodes) = map.nodes_for_mcl() else {
        eprintln!("error: map nodes");
        std::process::exit(1);
    };
    let params = IcpParams {
        max_correspondence_distance: 0.5,
        max_iterations: 15,
        kernel: RobustKernel::Huber(0.1),
        min_update: 1e-4,
        correspondence: CorrespondenceSearch::KdTree,
        ..IcpParams::default()
    };
    let normal_params = mcl_dlf::cloud::normals::NormalParams {
        k: 20,
        radius: Some(1.0),
        viewpoint: Point3::origin(),
    };
    let drift = Isometry3::new(
        Vector3::new(0.02, 0.01, 0.0),
        Vector3::new(0.0, 0.0, 0.2f64.to_radians()),
    );
    let (mut ours_ms, mut kd_ms, mut refresh_ms) = (Vec::new(), Vec::new(), Vec::new());
    let (mut ours_err, mut kd_err, mut raw_pts, mut scan_pts, mut map_pts) =
        (Vec::new(), Vec::new(), 0, 0, 0);
    let (mut ours_z, mut kd_z) = (Vec::new(), Vec::new());
    let mut local = match LocalMap::new(0.5, 0.25, Neighbourhood::Seven) {
        Ok(l) => l,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    let n = session.len().min(60);
    for i in 0..n {
        let (Ok(scan), Some(gt)) = (session.read_scan(i), session.ground_truth_at(i)) else {
            continue;
        };
        let gt = *gt;
        let t0 = Instant::now();
        let want = nodes.nearest_nodes([gt.translation.x, gt.translation.y], 3);
        let stale: Vec<usize> = local.sources().filter(|s| !want.contains(s)).collect();
        for s in stale {
            local.remove(s);
        }
        for &j in &want {
            if local.contains(j) {
                continue;
            }
            let Ok(cloud) = map.node_cloud(j) else {
                continue;
            };
            let cloud = voxel_downsample(&cloud, 0.25);
            let nrm = estimate_normals(&cloud, &normal_params);
            let _ = local.insert(j, &map.nodes()[j].pose(), &cloud.points, &nrm.normals);
        }
        refresh_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        let src = voxel_downsample(&scan.without_non_finite().0, 0.5);
        raw_pts += scan.len();
        scan_pts += src.len();
        map_pts += local.len();
        let init = gt * drift;
        let (ms, r) = median_ms(repeat, || local.align(&src.points, &init, &params));
        let xy = |t: &Isometry3<f64>| (t.translation.vector - gt.translation.vector).xy().norm();
        if let Ok(r) = r {
            ours_ms.push(ms);
            ours_err.push(xy(&r.transform));
            ours_z.push((r.transform.translation.z - gt.translation.z).abs());
        }
        let pts: Vec<Point3<f32>> = local
            .points()
            .iter()
            .map(|p| Point3::new(p[0], p[1], p[2]))
            .collect();
        let Ok(kd) = IcpTarget::with_normals(&pts, local.normals()) else {
            continue;
        };
        let (ms, r) = median_ms(repeat, || point_to_plane(&src.points, &kd, &init, &params));
        if let Ok(r) = r {
            kd_ms.push(ms);
            kd_err.push(xy(&r.transform));
            kd_z.push((r.transform.translation.z - gt.translation.z).abs());
        }
    }
    let med = |v: &mut Vec<f64>| -> f64 {
        if v.is_empty() {
            return f64::NAN;
        }
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let k = n.max(1);
    println!(
        "Scan-to-local-map ICP, simulated HDL-32E drive (tiny world, {n} scans; {} raw points, {} after the 0.5 m voxel; local map {} points from 3 nodes):\n",
        raw_pts / k,
        scan_pts / k,
        map_pts / k
    );
    println!(
        "| search | ICP ms median | p90 | planar error median | z error median | local-map refresh ms median | k-d tree / voxel |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|");
    let p90 = |v: &[f64]| {
        if v.is_empty() {
            f64::NAN
        } else {
            v[(v.len() * 9 / 10).min(v.len() - 1)]
        }
    };
    let (om, km) = (med(&mut ours_ms), med(&mut kd_ms));
    let (oe, ke, rm) = (med(&mut ours_err), med(&mut kd_err), med(&mut refresh_ms));
    let (oz, kz) = (med(&mut ours_z), med(&mut kd_z));
    println!(
        "| voxel hash, 7 cells (ours) | {om:.2} | {:.2} | {oe:.3} m | {oz:.3} m | {rm:.1} | {:.2} |",
        p90(&ours_ms),
        km / om
    );
    println!(
        "| k-d tree (same ICP, same local map) | {km:.2} | {:.2} | {ke:.3} m | {kz:.3} m | - | 1.00 |",
        p90(&kd_ms)
    );
}
