//! The fine stage on the simulator's `tiny` world (seed 1, 2 m scan spacing, generated once per test binary): a
//! Scan Context map of the three mapping drives, the query drive replayed with `icp` and `fpfh+icp` on the same
//! coarse updates, the localizer's own fine path (`with_fine`), `dlf+icp` end to end with Kaiming weights, and
//! scans that register to nothing. About 40 s in the dev profile on 2 loaded cores.

use mcl_dlf::cloud::PointCloud;
use mcl_dlf::eval::{FineEval, Protocol, replay_session_fine};
use mcl_dlf::localizer::{
    FineConfig, FineMethod, FineStage, FixSource, Localizer, LocalizerConfig, SkipReason,
};
use mcl_dlf::map::Map;
use mcl_dlf::map::descriptor::build_descriptor;
use mcl_dlf::net::descriptor::DescriptorKind;
use mcl_dlf::net::{MinkConfig, MinkUNeXt, MinkUNeXtDescriptor};
use mcl_dlf::register::Method;
use nalgebra::Point3;
use std::sync::{Arc, OnceLock};

mod common;

const QUERY: &str = "2025-06-15";

fn world() -> &'static common::TinyWorld {
    static W: OnceLock<common::TinyWorld> = OnceLock::new();
    W.get_or_init(|| common::tiny_scancontext_world("fine_tiny", 2.0))
}

fn median(mut v: Vec<f64>) -> f64 {
    assert!(!v.is_empty());
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn stage(map: &Arc<Map>, method: Method) -> Arc<FineStage> {
    let cfg = FineConfig {
        method: FineMethod::Register(method),
        ..FineConfig::default()
    };
    Arc::new(FineStage::new(map.clone(), None, cfg).unwrap())
}

#[test]
fn icp_and_fpfh_icp_bring_the_error_well_below_the_coarse_one() {
    let w = world();
    let map = Arc::new(Map::open(&w.map).unwrap());
    let (d, _) = build_descriptor(DescriptorKind::Scancontext, None).unwrap();
    let session = mcl_dlf::dataset::open(&w.data.join(QUERY)).unwrap();
    let fine = FineEval {
        stage: stage(&map, Method::Icp),
        methods: vec![Method::Icp, Method::FpfhIcp],
    };
    let run = replay_session_fine(
        &session,
        Arc::new(map.nodes_for_mcl().unwrap()),
        d,
        LocalizerConfig::default(),
        &Protocol {
            max_scans: Some(70),
            ..Protocol::default()
        },
        Some(&fine),
        &|| {},
    )
    .unwrap();
    // Converged updates: the filter says tracking and the coarse estimate is on the right place (< 3 m).
    let conv: Vec<_> = run
        .records
        .iter()
        .filter(|r| r.status == mcl_dlf::localizer::Status::Tracking && r.coarse.error_m < 3.0)
        .collect();
    assert!(conv.len() >= 15, "{} converged updates", conv.len());
    let coarse = median(conv.iter().map(|r| r.coarse.error_m).collect());
    for (k, name) in ["icp", "fpfh+icp"].iter().enumerate() {
        assert!(conv.iter().all(|r| r.fine_methods[k].method == *name));
        let fine = median(
            conv.iter()
                .map(|r| r.fine_methods[k].output.error_m)
                .collect(),
        );
        let yaw = median(
            conv.iter()
                .map(|r| r.fine_methods[k].output.error_deg)
                .collect(),
        );
        let accepted = conv.iter().filter(|r| r.fine_methods[k].accepted).count();
        assert!(
            fine < 0.25 * coarse && fine < 0.3,
            "{name}: median {fine:.3} m vs coarse {coarse:.3} m"
        );
        assert!(yaw < 1.0, "{name}: median yaw {yaw:.2}°");
        assert!(
            accepted * 2 > conv.len(),
            "{name}: {accepted} of {} accepted",
            conv.len()
        );
    }
    // The first method fills the record's fine pose and timing; the cache served revisited nodes.
    let r = conv.iter().find(|r| r.fine_methods[0].accepted).unwrap();
    assert_eq!(r.fine, r.fine_methods[0].fine);
    assert!(r.timing.fine_ms.unwrap() > 0.0);
    let c = fine.stage.cache_stats();
    assert!(c.hits > 0 && c.misses > 0, "{c:?}");
    // The report carries the per-method rows and columns.
    let dir = tempfile::tempdir().unwrap();
    let s =
        mcl_dlf::eval::report::write_report(dir.path(), &run.records, "t", serde_json::json!({}))
            .unwrap();
    assert!(s.fine_methods["fpfh+icp"].overall.output.is_some());
    let md = std::fs::read_to_string(dir.path().join("tables.md")).unwrap();
    assert!(
        md.contains("| MCL-ICP |") && md.contains("| MCL-FPFH+ICP |"),
        "{md}"
    );
    let csv = std::fs::read_to_string(dir.path().join("results.csv")).unwrap();
    let header = csv.lines().next().unwrap();
    assert!(header.starts_with(mcl_dlf::eval::report::RESULTS_HEADER));
    assert!(header.contains(",icp_error_m,") && header.contains(",fpfh_icp_accepted,"));
    let cols = header.split(',').count();
    assert!(csv.lines().all(|l| l.split(',').count() == cols));
}

#[test]
fn the_localizer_publishes_fine_fixes_and_keeps_coarse_with_the_reason() {
    let w = world();
    let map = Arc::new(Map::open(&w.map).unwrap());
    let (d, _) = build_descriptor(DescriptorKind::Scancontext, None).unwrap();
    let session = mcl_dlf::dataset::open(&w.data.join(QUERY)).unwrap();
    let odo = session.odometry.as_ref().unwrap();
    let mut l = Localizer::new(
        Arc::new(map.nodes_for_mcl().unwrap()),
        d,
        LocalizerConfig::default(),
    )
    .with_fine(stage(&map, Method::FpfhIcp));
    let mut fine = 0;
    let mut last_odom = None;
    for (i, pose) in odo.iter().enumerate().take(40) {
        let stamp = session.scans[i].stamp_ns;
        l.on_odometry(stamp, pose);
        last_odom = Some((stamp, *pose));
        if !l.update_due() {
            continue;
        }
        let fix = match l.on_scan(stamp, &session.read_scan(i).unwrap()) {
            Ok(f) => f,
            Err(SkipReason::NotDue { .. }) => continue,
            Err(e) => panic!("{e:?}"),
        };
        let o = fix.fine.as_ref().expect("fine ran on every update");
        if fix.source == FixSource::Fine {
            fine += 1;
            assert!(o.accepted());
            assert_eq!(Some(fix.pose), o.pose);
            // t_map_odom follows the fine pose: the fused pose of this scan's odometry is the fix pose.
            let fused = l.fused_pose(pose);
            assert!((fused.translation.vector - fix.pose.translation.vector).norm() < 1e-9);
            assert!(fix.timing.fine_ms > 0.0);
        } else {
            assert!(o.rejection.is_some(), "coarse fix without a reason: {o:?}");
        }
    }
    assert!(fine >= 5, "{fine} fine fixes");
    // A scan that registers to nothing (points on one line): the fix stays coarse and says why.
    let (stamp, pose) = last_odom.unwrap();
    let mut moved = pose;
    moved.translation.x += 1.5;
    l.on_odometry(stamp + 500_000_000, &moved);
    let line = PointCloud::from_points(
        (0..400)
            .map(|i| Point3::new(3.0 + i as f32 * 0.05, 0.0, 0.5))
            .collect(),
    );
    let fix = l.on_scan(stamp + 500_000_000, &line).unwrap();
    assert_eq!(fix.source, FixSource::Coarse);
    let o = fix.fine.expect("fine ran");
    assert!(!o.accepted() && o.rejection.is_some(), "{o:?}");
}

#[test]
fn dlf_runs_end_to_end_with_kaiming_weights() {
    let w = world();
    let map = Arc::new(Map::open(&w.map).unwrap());
    let net = Arc::new(MinkUNeXtDescriptor::new(
        MinkUNeXt::init(MinkConfig::Tiny, 3).unwrap(),
    ));
    let cfg = FineConfig::default();
    assert_eq!(cfg.method, FineMethod::Register(Method::DlfIcp));
    let stage = FineStage::new(map.clone(), Some(net), cfg).unwrap();
    let session = mcl_dlf::dataset::open(&w.data.join(QUERY)).unwrap();
    let scan = session.read_scan(0).unwrap();
    let truth = session.ground_truth[0];
    let node = map.nearest_node(truth.translation.x, truth.translation.y);
    let guess = mcl_dlf::localizer::FineGuess {
        coarse: truth,
        heading_yaw: None,
        node,
    };
    // Untrained features need not align the scans: a result or a specific rejection, never a panic.
    for o in stage.refine_many(&[Method::Dlf, Method::DlfIcp], &scan, &guess) {
        assert!(o.accepted() || o.rejection.is_some());
        assert!(o.timing.features_ms > 0.0, "{o:?}");
    }
}

#[test]
fn eval_command_line_with_a_list_of_fine_methods() {
    let w = world();
    let tmp = tempfile::tempdir().unwrap();
    let report = tmp.path().join("report");
    let bin = || std::process::Command::new(env!("CARGO_BIN_EXE_mcl-dlf"));
    let out = bin()
        .args(["eval", "--map"])
        .arg(&w.map)
        .arg("--dataset")
        .arg(&w.data)
        .args([
            "--sessions",
            QUERY,
            "--max-scans",
            "24",
            "--fine",
            "icp,fpfh+icp",
            "--json",
            "--out",
        ])
        .arg(&report)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // The coarse keys are unchanged; the fine methods are added.
    assert!(s["overall"]["coarse"]["position_m"]["median"].is_number());
    for m in ["icp", "fpfh+icp"] {
        let g = &s["fine_methods"][m]["overall"];
        assert!(g["updates"].as_u64().unwrap() > 5, "{m}: {g}");
        assert!(g["output"]["position_m"]["median"].is_number(), "{m}: {g}");
    }
    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(report.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(file["fine"], "icp,fpfh+icp");
    // Bad --fine values are refused by name.
    for (fine, needle) in [("gicp", "gicp"), ("dlf", "--weights"), ("none,icp", "none")] {
        let out = bin()
            .args(["eval", "--map"])
            .arg(&w.map)
            .arg("--dataset")
            .arg(&w.data)
            .args([
                "--sessions",
                QUERY,
                "--max-scans",
                "4",
                "--fine",
                fine,
                "--out",
            ])
            .arg(&report)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains(needle),
            "{fine}: {err}"
        );
        assert!(!err.contains("panicked"), "{fine}: {err}");
    }
}

#[test]
fn a_kidnapped_robot_is_reported_lost_and_found_again_within_20_m() {
    let w = world();
    let map = Arc::new(Map::open(&w.map).unwrap());
    let (d, _) = build_descriptor(DescriptorKind::Scancontext, None).unwrap();
    let session = mcl_dlf::dataset::open(&w.data.join(QUERY)).unwrap();
    let odo = session.odometry.as_ref().unwrap();
    let mut l = Localizer::new(
        Arc::new(map.nodes_for_mcl().unwrap()),
        d,
        LocalizerConfig::default(),
    )
    .with_fine(stage(&map, Method::FpfhIcp));
    // Scans 0..KIDNAP_AT, then the robot is carried to scan RESUME (about 60 m on, still on the map) while its
    // odometry runs on continuously from where it was.
    const KIDNAP_AT: usize = 16;
    const RESUME: usize = 46;
    let rebase = odo[KIDNAP_AT - 1] * odo[RESUME].inverse();
    let gt = |i: usize| *session.ground_truth_at(i).unwrap();
    let mut tracking_before = false;
    let mut updates_after = 0;
    let (mut lost_at, mut found_at) = (None, None);
    let mut travel = 0.0;
    let mut prev_gt: Option<mcl_dlf::geometry::Pose> = None;
    let mut stamp = session.scans[0].stamp_ns;
    let indices = (0..KIDNAP_AT).chain(RESUME..session.len().min(RESUME + 30));
    for i in indices {
        let kidnapped = i >= RESUME;
        let pose = if kidnapped { rebase * odo[i] } else { odo[i] };
        stamp += 1_600_000_000; // 2 m per scan at 1.25 m/s
        if kidnapped {
            if let Some(p) = prev_gt {
                travel += (gt(i).translation.vector - p.translation.vector)
                    .xy()
                    .norm();
            }
            prev_gt = Some(gt(i));
        }
        l.on_odometry(stamp, &pose);
        if !l.update_due() {
            continue;
        }
        let fix = match l.on_scan(stamp, &session.read_scan(i).unwrap()) {
            Ok(f) => f,
            Err(SkipReason::NotDue { .. }) => continue,
            Err(e) => panic!("{e:?}"),
        };
        let err = (fix.pose.translation.vector - gt(i).translation.vector)
            .xy()
            .norm();
        use mcl_dlf::localizer::Status;
        eprintln!(
            "scan {i}: {:?} {:?} error {err:.2} m, travel after kidnapping {travel:.0} m",
            fix.status, fix.source
        );
        if !kidnapped {
            tracking_before |= fix.status == Status::Tracking && err < 3.0;
            continue;
        }
        updates_after += 1;
        if fix.status == Status::Lost && lost_at.is_none() {
            lost_at = Some(updates_after);
        }
        if lost_at.is_some() && found_at.is_none() && fix.status == Status::Tracking {
            assert!(err < 3.0, "tracking again, but {err:.1} m off");
            found_at = Some(travel);
        }
    }
    assert!(tracking_before, "never tracked before the kidnapping");
    let lost = lost_at.expect("the kidnapping was never reported");
    assert!(
        lost <= 4,
        "reported lost only at update {lost} after the kidnapping"
    );
    let found = found_at.expect("never tracking again after the kidnapping");
    assert!(
        found <= 20.0,
        "tracking again only after {found:.1} m of travel"
    );
}

#[test]
fn the_map_calibrates_icp_acceptance_on_its_own_drives_and_the_stage_uses_it() {
    use mcl_dlf::localizer::calibrate::{CalibrationOptions, calibrate_map};
    use mcl_dlf::localizer::fine::ThresholdSource;
    use mcl_dlf::map::acceptance::Criterion;
    let w = world();
    let map = Arc::new(Map::open(&w.map).unwrap());
    // The shared map has no calibration: the built-in thresholds, from the default source.
    let plain = stage(&map, Method::Icp);
    assert_eq!(
        plain.acceptance(Method::Icp).fitness_source,
        ThresholdSource::Default
    );
    let opts = CalibrationOptions {
        samples: 40,
        ..CalibrationOptions::default()
    };
    let cal = calibrate_map(&plain, &w.data, &[Method::Icp], &opts, &|| {}).unwrap();
    let icp = cal.method("icp").unwrap();
    assert_eq!(icp.criterion, Criterion::Fitness);
    // Every sampled node of the three overlapping drives has a revisit; the tiny world is large enough for
    // look-alikes beyond 25 m.
    assert!(icp.true_pairs >= 20 && icp.false_pairs >= 30, "{icp:?}");
    // From 1 m / 5° off, ICP lands right on most true pairs and the threshold keeps most of them.
    assert!(
        icp.right.len() as f64 >= 0.7 * icp.true_pairs as f64,
        "{} right",
        icp.right.len()
    );
    let t = icp.min_fitness.unwrap();
    assert!(t > 0.0 && t < 1.0, "{t}");
    assert!(icp.true_accept >= 0.5, "true accept {}", icp.true_accept);
    // At most 1 % of the wrong registrations reach the threshold, checked on the stored scores.
    let passing = icp.wrong.iter().filter(|s| s.fitness as f64 >= t).count();
    assert!(
        passing as f64 <= 0.01 * icp.wrong.len() as f64,
        "{passing} of {}",
        icp.wrong.len()
    );
    // Right registrations score above wrong ones in the median.
    assert!(icp.quantile(true, 0.5).unwrap() > icp.quantile(false, 0.5).unwrap());

    // A map carrying the calibration: the stage takes the map's threshold unless the config sets one.
    let mut data = map.to_data();
    data.meta.fine_calibration = Some(cal.clone());
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("calibrated.safetensors");
    mcl_dlf::map::format::write_map(&path, &data).unwrap();
    let calibrated = Arc::new(Map::open(&path).unwrap());
    let s = stage(&calibrated, Method::Icp);
    let a = s.acceptance(Method::Icp);
    assert_eq!(a.fitness_source, ThresholdSource::Map);
    assert_eq!(a.min_fitness, t);
    // fpfh+icp was not calibrated: the default.
    assert_eq!(
        s.acceptance(Method::FpfhIcp).fitness_source,
        ThresholdSource::Default
    );
    let overridden = FineStage::new(
        calibrated,
        None,
        FineConfig {
            method: FineMethod::Register(Method::Icp),
            min_fitness: Some(0.9),
            ..FineConfig::default()
        },
    )
    .unwrap();
    let a = overridden.acceptance(Method::Icp);
    assert_eq!(
        (a.min_fitness, a.fitness_source),
        (0.9, ThresholdSource::Config)
    );
}

/// Replays the first `n` scans of the query drive with `icp` on `map`; `(accepted share, median output error m,
/// median error of the accepted fixes m)` over the updates after the filter first reported tracking.
fn replay_icp(data: &std::path::Path, map: &Arc<Map>, n: usize) -> (f64, f64, f64) {
    let (d, _) = build_descriptor(DescriptorKind::Scancontext, None).unwrap();
    let session = mcl_dlf::dataset::open(&data.join(QUERY)).unwrap();
    let fine = FineEval {
        stage: stage(map, Method::Icp),
        methods: vec![Method::Icp],
    };
    let run = replay_session_fine(
        &session,
        Arc::new(map.nodes_for_mcl().unwrap()),
        d,
        LocalizerConfig::default(),
        &Protocol {
            max_scans: Some(n),
            ..Protocol::default()
        },
        Some(&fine),
        &|| {},
    )
    .unwrap();
    let first = run
        .records
        .iter()
        .position(|r| r.status == mcl_dlf::localizer::Status::Tracking)
        .expect("the filter tracks");
    let after = &run.records[first..];
    let accepted = after.iter().filter(|r| r.fine_methods[0].accepted).count();
    let errors = after
        .iter()
        .map(|r| r.fine_methods[0].output.error_m)
        .collect();
    let accepted_errors = after
        .iter()
        .filter(|r| r.fine_methods[0].accepted)
        .map(|r| r.fine_methods[0].output.error_m)
        .collect();
    (
        accepted as f64 / after.len() as f64,
        median(errors),
        median(accepted_errors),
    )
}

#[test]
fn a_sparser_sensor_calibrates_its_own_threshold_and_both_maps_localize() {
    use mcl_dlf::localizer::calibrate::{CalibrationOptions, calibrate_map};
    use mcl_dlf::sim::{self, SensorKind, SimOptions, WorldPreset};
    let tmp = tempfile::tempdir().unwrap();
    let opts = CalibrationOptions {
        samples: 30,
        ..CalibrationOptions::default()
    };
    // The shared HDL-32E world, and the same world seen by a VLP-16 (16 rings, 3 cm noise).
    let hdl = world();
    let vlp_data = tmp.path().join("tiny-vlp16");
    sim::generate(
        WorldPreset::Tiny,
        1,
        &SimOptions {
            sensor: SensorKind::VLP16,
            scan_spacing: 2.0,
            max_drives: Some(5),
            ..SimOptions::default()
        },
        &vlp_data,
    )
    .unwrap();
    let vlp_map_data = common::scancontext_map(&vlp_data);
    let mut thresholds = Vec::new();
    for (data, map_data) in [
        (&hdl.data, Map::open(&hdl.map).unwrap().to_data()),
        (&vlp_data, vlp_map_data),
    ] {
        let path = tmp
            .path()
            .join(format!("map-{}.safetensors", thresholds.len()));
        let bytes = mcl_dlf::map::format::map_bytes(&path, &map_data).unwrap();
        let plain = stage(
            &Arc::new(Map::from_bytes(&path, bytes).unwrap()),
            Method::Icp,
        );
        let cal = calibrate_map(&plain, data, &[Method::Icp], &opts, &|| {}).unwrap();
        let mut calibrated = map_data;
        calibrated.meta.fine_calibration = Some(cal.clone());
        mcl_dlf::map::format::write_map(&path, &calibrated).unwrap();
        let map = Arc::new(Map::open(&path).unwrap());
        let icp = cal.method("icp").unwrap();
        // The stage that replays takes the map's own threshold.
        let a = stage(&map, Method::Icp).acceptance(Method::Icp);
        assert_eq!(
            (a.min_fitness, a.fitness_source),
            (
                icp.min_fitness.unwrap(),
                mcl_dlf::localizer::fine::ThresholdSource::Map
            )
        );
        let (accepted, median_error, accepted_error) = replay_icp(data, &map, 40);
        eprintln!(
            "sensor {}: min_fitness {:?}, right median {:?}, wrong median {:?}, accepted {accepted:.2}, \
             output median {median_error:.3} m, accepted median {accepted_error:.3} m",
            thresholds.len(),
            icp.min_fitness,
            icp.quantile(true, 0.5),
            icp.quantile(false, 0.5)
        );
        // The map's threshold separates its own registrations: at most 1 % of the wrong ones pass, and most
        // right ones do.
        assert!(
            icp.wrong_accepted <= 0.01 && icp.wrong.len() >= 15,
            "{icp:?}"
        );
        assert!(icp.true_accept >= 0.6, "true accept {}", icp.true_accept);
        // Each map localizes with its own threshold: at least half of the tracked updates get a fine fix, the
        // fixes are right (HDL-32E about 2 cm; the VLP-16's 2° rings leave ICP about 0.2 m off on this world),
        // and the output (fine or coarse) is under a metre.
        assert!(accepted >= 0.5, "accepted {accepted}");
        assert!(accepted_error < 0.3, "accepted median {accepted_error} m");
        assert!(median_error < 1.0, "output median {median_error} m");
        thresholds.push(icp.min_fitness.unwrap());
    }
    // Measured per map: the two sensors' maps do not share one number.
    assert_ne!(thresholds[0], thresholds[1]);
}
