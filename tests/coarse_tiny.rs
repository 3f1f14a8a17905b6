//! Coarse localization on the simulator's `tiny` world (seed 1, generated once per test binary into a folder
//! that is removed at exit): a map from the three mapping drives, the query drive replayed from global initialisation, the
//! map / eval command lines, and bad input (too few points, odometry gaps and jumps, empty maps).

use mcl_dlf::eval::{Protocol, replay_session};
use mcl_dlf::geometry::pose_from_xyz_rpy;
use mcl_dlf::localizer::{Localizer, LocalizerConfig, OdometryEvent, OdometryIssue, SkipReason};
use mcl_dlf::map::builder::{BuildOptions, build_map};
use mcl_dlf::map::descriptor::build_descriptor;
use mcl_dlf::map::format::write_map;
use mcl_dlf::map::{Map, MapData, MapError};
use mcl_dlf::mcl::search::DescriptorMatrix;
use mcl_dlf::mcl::{MapNodes, MclError};
use mcl_dlf::net::descriptor::DescriptorKind;
use std::path::Path;
use std::process::Command;
use std::sync::{Arc, OnceLock};

mod common;

use common::MAPPING;
const QUERY: &str = "2025-06-15";

fn world() -> &'static common::TinyWorld {
    static W: OnceLock<common::TinyWorld> = OnceLock::new();
    W.get_or_init(|| common::tiny_scancontext_world("coarse_tiny", 1.0))
}

#[test]
fn converges_within_3m_in_20_updates_from_global_init() {
    let w = world();
    let map = Map::open(&w.map).unwrap();
    let (d, id) = build_descriptor(map.meta().descriptor_kind, None).unwrap();
    map.check_descriptor(DescriptorKind::Scancontext, &id)
        .unwrap();
    let session = mcl_dlf::dataset::open(&w.data.join(QUERY)).unwrap();
    let run = replay_session(
        &session,
        Arc::new(map.nodes_for_mcl().unwrap()),
        d,
        LocalizerConfig::default(),
        &Protocol::default(),
        &|| {},
    )
    .unwrap();
    // First cycle of the paper's protocol: 20 updates from particles on every node.
    let first: Vec<_> = run.records.iter().take(20).collect();
    assert_eq!(first.len(), 20);
    assert!(first.iter().all(|r| r.iteration == r.update));
    let errors: Vec<f64> = first.iter().map(|r| r.coarse.error_m).collect();
    // Converged: from update k + 1 on, every estimate of the cycle lies within 3 m (with 5 updates to spare).
    let k = errors.iter().rposition(|&e| e >= 3.0).map_or(0, |i| i + 1);
    assert!(
        k <= 15,
        "not converged within 3 m by update 15 of 20: {errors:?}"
    );
    assert!(errors[19] < 3.0);
    // Snapshots at iterations 0, 1, 10, 20; re-initialisation after 20 updates.
    let its: Vec<usize> = run.snapshots.iter().map(|s| s.iteration).collect();
    assert_eq!(its, vec![0, 1, 10, 20]);
    assert_eq!(run.snapshots[0].particles.len(), 4 * map.len());
    assert_eq!(run.records[20].iteration, 1);
    assert!(run.skipped.is_empty() && run.odometry_rejected.is_empty());
}

#[test]
fn map_file_from_real_drives() {
    let w = world();
    let map = Map::open(&w.map).unwrap();
    assert_eq!(map.meta().drives, MAPPING);
    assert_eq!(map.descriptor_dim(), 160);
    // About one node per metre of each ~220 m drive.
    assert!((500..800).contains(&map.len()), "{}", map.len());
    for i in [0, map.len() / 2, map.len() - 1] {
        let c = map.node_cloud(i).unwrap();
        assert!(c.len() > 1000, "node {i}: {} points", c.len());
        assert!(c.points.iter().all(|p| p.coords.norm() < 80.5));
    }
    assert!(matches!(
        map.check_descriptor(DescriptorKind::Scancontext, "scancontext-other"),
        Err(MapError::WeightsMismatch { .. })
    ));
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mcl-dlf"))
}

#[test]
fn map_and_eval_command_lines() {
    let w = world();
    let out = bin()
        .args(["map", "info", "--json"])
        .arg(&w.map)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let info: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(info["descriptor_dim"], 160);
    assert!(info["nodes"].as_u64().unwrap() > 500);
    assert!(
        info["weights_id"]
            .as_str()
            .unwrap()
            .starts_with("scancontext")
    );

    let tmp = tempfile::tempdir().unwrap();
    let png = tmp.path().join("map.png");
    let out = bin()
        .args(["map", "plot"])
        .arg(&w.map)
        .arg("--out")
        .arg(&png)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));

    let report = tmp.path().join("report");
    let out = bin()
        .args(["eval", "--map"])
        .arg(&w.map)
        .arg("--dataset")
        .arg(&w.data)
        .args(["--sessions", QUERY, "--max-scans", "60", "--json", "--out"])
        .arg(&report)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let n = s["updates"].as_u64().unwrap();
    assert!(n > 40, "{n} updates from 60 scans at 1 m");
    for k in ["median", "mean"] {
        assert!(s["overall"]["coarse"]["position_m"][k].is_number());
        assert!(s["overall"]["coarse"]["yaw_deg"][k].is_number());
    }
    assert!(s["overall"]["fine"].is_null());
    assert!(s["sessions"][QUERY]["updates"].as_u64() == Some(n));
    assert!(s["timing_ms"]["mcl"]["mean"].is_number());
    for f in [
        "results.csv",
        "summary.json",
        "tables.md",
        "trajectory.png",
        "error_cdf.png",
        "particles.png",
    ] {
        assert!(report.join(f).is_file(), "{f} missing");
    }
    let csv = std::fs::read_to_string(report.join("results.csv")).unwrap();
    assert_eq!(csv.lines().count() as u64, n + 1);
    let md = std::fs::read_to_string(report.join("tables.md")).unwrap();
    assert!(md.contains("**Overall**") && md.contains("outdoor"), "{md}");

    // A map queried with another descriptor's weights is refused by name.
    let out = bin()
        .args([
            "eval",
            "--descriptor",
            "minkunext",
            "--weights",
            "w.safetensors",
            "--map",
        ])
        .arg(&w.map)
        .arg("--dataset")
        .arg(&w.data)
        .args(["--sessions", QUERY, "--out"])
        .arg(tmp.path().join("r2"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("minkunext"));
}

fn localizer_on(map: &Path) -> (Localizer, Map) {
    let map = Map::open(map).unwrap();
    let (d, _) = build_descriptor(DescriptorKind::Scancontext, None).unwrap();
    let l = Localizer::new(
        Arc::new(map.nodes_for_mcl().unwrap()),
        d,
        LocalizerConfig::default(),
    );
    (l, map)
}

#[test]
fn bad_input_gives_statuses_and_errors() {
    let w = world();
    let (mut l, map) = localizer_on(&w.map);
    let session = mcl_dlf::dataset::open(&w.data.join(QUERY)).unwrap();
    let odo = session.odometry.as_ref().unwrap();
    assert_eq!(l.on_odometry(0, &odo[0]), OdometryEvent::First);
    // A scan with too few points after preprocessing: skipped, and the reason says so.
    let sparse = map.node_cloud(0).unwrap().select(&[0, 1, 2, 3, 4]);
    assert!(matches!(
        l.on_scan(0, &sparse),
        Err(SkipReason::TooFewPoints { got: 5, .. })
    ));
    assert_eq!(l.updates(), 0);
    // A jump and a gap in odometry are flagged, not applied.
    let far = odo[0] * pose_from_xyz_rpy(40.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    assert!(matches!(
        l.on_odometry(100_000_000, &far),
        OdometryEvent::Rejected(OdometryIssue::Jump { .. })
    ));
    assert!(matches!(
        l.on_odometry(60_000_000_000, &far),
        OdometryEvent::Rejected(OdometryIssue::Gap { .. })
    ));
    // The real first scan then updates normally.
    let fix = l
        .on_scan(60_000_000_000, &session.read_scan(0).unwrap())
        .unwrap();
    assert_eq!(fix.update_index, 1);

    // Empty maps: refused by the filter, by the file reader and by the builder.
    assert_eq!(
        MapNodes::new(vec![], DescriptorMatrix::new(vec![], 4)).unwrap_err(),
        MclError::EmptyMap
    );
    let tmp = tempfile::tempdir().unwrap();
    let empty = tmp.path().join("empty.safetensors");
    let data = MapData {
        meta: map.meta().clone(),
        nodes: vec![],
        descriptor_dim: 160,
        descriptors: vec![],
        cloud_offsets: vec![0],
        cloud_points: vec![],
    };
    write_map(&empty, &data).unwrap();
    assert!(matches!(Map::open(&empty), Err(MapError::Empty(_))));
    let (d, id) = build_descriptor(DescriptorKind::Scancontext, None).unwrap();
    let e = build_map(
        &w.data,
        &["1999-01-01".into()],
        d.as_ref(),
        &id,
        &BuildOptions::default(),
        &|| {},
    )
    .unwrap_err();
    assert!(matches!(e, MapError::Dataset(_)), "{e}");
}
