//! The fine stage on synthetic scenes: composition of the fine pose, the cache, the acceptance rules.

use super::*;
use crate::map::format::write_map;
use crate::map::{MapData, MapMeta, MapNode, Preprocess, encode_cloud};
use crate::net::descriptor::DescriptorKind;
use nalgebra::Point3;

/// A structured scene seen from the origin: a 30 m × 20 m room (walls 4 m high), pillars and boxes.
pub(crate) fn scene() -> PointCloud {
    let mut pts = Vec::new();
    let mut add = |x: f64, y: f64, z: f64| pts.push(Point3::new(x as f32, y as f32, z as f32));
    for i in 0..=150 {
        let t = i as f64 * 0.2;
        for k in 0..=10 {
            let z = k as f64 * 0.4 - 1.0;
            add(t - 12.0, -8.0, z);
            add(t - 12.0, 12.0, z);
        }
    }
    for i in 0..=100 {
        let t = i as f64 * 0.2;
        for k in 0..=10 {
            let z = k as f64 * 0.4 - 1.0;
            add(-12.0, t - 8.0, z);
            add(18.0, t - 8.0, z);
        }
    }
    for (cx, cy, r) in [
        (4.0, 3.0, 0.5),
        (-6.0, -3.0, 0.8),
        (10.0, -5.0, 0.3),
        (-3.0, 7.0, 0.6),
    ] {
        for a in 0..40 {
            let a = a as f64 * std::f64::consts::TAU / 40.0;
            for k in 0..15 {
                add(cx + r * a.cos(), cy + r * a.sin(), k as f64 * 0.25 - 1.0);
            }
        }
    }
    // A box 2 × 1 × 1.5 m with its faces sampled.
    for i in 0..=20 {
        for j in 0..=15 {
            let (u, v) = (i as f64 * 0.1, j as f64 * 0.1);
            add(7.0 + u, 6.0, v - 1.0);
            add(7.0 + u, 7.0, v - 1.0);
            add(7.0, 6.0 + (u / 2.0), v - 1.0);
            add(9.0, 6.0 + (u / 2.0), v - 1.0);
        }
    }
    PointCloud::from_points(pts)
}

/// A one-node map whose node sits at `node_pose` and stores `cloud`; no ground removal.
pub(crate) fn one_node_map(dir: &std::path::Path, node: MapNode, cloud: &PointCloud) -> Arc<Map> {
    nodes_map(dir, &[(node, cloud.clone())])
}

/// A map of these nodes, each with its cloud (in its own frame), one drive.
fn nodes_map(dir: &std::path::Path, nodes: &[(MapNode, PointCloud)]) -> Arc<Map> {
    let mut cloud_points = Vec::new();
    let mut cloud_offsets = vec![0];
    for (_, cloud) in nodes {
        let (cm, _) = encode_cloud(cloud);
        cloud_points.extend(cm);
        cloud_offsets.push((cloud_points.len() / 3) as u64);
    }
    let data = MapData {
        meta: MapMeta {
            weights_id: "test".into(),
            descriptor_kind: DescriptorKind::Scancontext,
            spacing: 1.0,
            preprocess: Preprocess {
                ground_threshold: 0.0,
                ..Preprocess::default()
            },
            drives: vec!["d".into()],
            fine_calibration: None,
        },
        nodes: nodes.iter().map(|(n, _)| *n).collect(),
        descriptor_dim: 2,
        descriptors: nodes.iter().flat_map(|_| [0.0, 1.0]).collect(),
        cloud_offsets,
        cloud_points,
    };
    let path = dir.join("nodes.map.safetensors");
    write_map(&path, &data).expect("write map");
    Arc::new(Map::open(&path).expect("open map"))
}

fn node() -> MapNode {
    MapNode {
        x: 40.0,
        y: -15.0,
        z: 0.5,
        yaw: 0.6,
        roll: 0.0,
        pitch: 0.0,
        drive: 0,
        stamp_ns: 0,
    }
}

#[test]
fn fine_pose_is_map_node_times_node_query() {
    let dir = tempfile::tempdir().expect("tmp");
    let node = node();
    let map = one_node_map(dir.path(), node, &scene());
    // The query robot stands 1.2 m ahead and 0.7 m left of the node, turned by 12°, slightly tilted.
    let t_node_query = pose_from_xyz_rpy(1.2, 0.7, 0.05, 0.01, -0.005, 12f64.to_radians());
    let query = scene().transformed(&t_node_query.inverse());
    let truth = node.pose() * t_node_query;
    // Coarse: 1 m off and 8° off in yaw.
    let coarse = pose_from_xyz_rpy(
        truth.translation.x + 0.8,
        truth.translation.y - 0.6,
        0.0,
        0.0,
        0.0,
        yaw_of(&truth) - 8f64.to_radians(),
    );
    for method in [Method::Icp, Method::FpfhIcp, Method::Fpfh] {
        let cfg = FineConfig {
            method: FineMethod::Register(method),
            initial_guess: InitialGuess::Particles,
            ..FineConfig::default()
        };
        let stage = FineStage::new(map.clone(), None, cfg).expect("stage");
        let guess = FineGuess {
            coarse,
            heading_yaw: None,
            node: 0,
        };
        let o = stage.refine(&query, &guess).expect("a method");
        assert!(o.accepted(), "{method}: {:?}", o.rejection);
        let pose = o.pose.expect("pose");
        let e = pose.inverse() * truth;
        let (tol_m, tol_deg) = if method == Method::Fpfh {
            (0.2, 2.0)
        } else {
            (0.02, 0.2)
        };
        assert!(
            e.translation.vector.norm() < tol_m && e.rotation.angle().to_degrees() < tol_deg,
            "{method}: {} m / {}°",
            e.translation.vector.norm(),
            e.rotation.angle().to_degrees()
        );
        // T_node_query is what registration returned; composing it with the node's pose gives the fix.
        let tnq = o.t_node_query.expect("t_node_query");
        assert!(((node.pose() * tnq).translation.vector - pose.translation.vector).norm() < 1e-9);
        // A second call hits the cache.
        let before = stage.cache_stats();
        stage.refine(&query, &guess).expect("again");
        let after = stage.cache_stats();
        assert!(
            after.hits > before.hits && after.misses == before.misses,
            "{after:?}"
        );
    }
}

#[test]
fn icp_start_yaws_list_the_other_source_then_a_fan_without_repeats() {
    let deg = f64::to_radians;
    let cfg = FineConfig::default(); // heading first, 4 hypotheses 20° apart
    let yaws = icp_start_yaws(&cfg, deg(10.0), Some(deg(40.0)));
    let want = [40.0, 10.0, 60.0, 20.0, 80.0];
    assert_eq!(yaws.len(), want.len(), "{yaws:?}");
    for (y, w) in yaws.iter().zip(want) {
        assert!((y.to_degrees() - w).abs() < 1e-9, "{yaws:?}");
    }
    // The particles' yaw equal to the heading (within 2°) is not tried twice; the fan fills in.
    let yaws = icp_start_yaws(&cfg, deg(41.0), Some(deg(40.0)));
    let got: Vec<f64> = yaws.iter().map(|y| y.to_degrees().round()).collect();
    assert_eq!(got, [40.0, 60.0, 20.0, 80.0, 0.0]);
    // Particles first; no heading: the fan around the particles' yaw. Zero hypotheses: one start.
    let p = FineConfig {
        initial_guess: InitialGuess::Particles,
        icp_yaw_hypotheses: 2,
        icp_yaw_step_deg: 30.0,
        ..cfg
    };
    let got: Vec<f64> = icp_start_yaws(&p, deg(-170.0), None)
        .iter()
        .map(|y| wrap_angle(*y).to_degrees().round())
        .collect();
    assert_eq!(got, [-170.0, -140.0, 160.0]);
    let one = FineConfig {
        icp_yaw_hypotheses: 0,
        ..cfg
    };
    assert_eq!(icp_start_yaws(&one, 0.3, Some(1.0)), [1.0]);
}

#[test]
fn icp_from_a_bad_yaw_is_rescued_by_the_yaw_hypotheses() {
    let dir = tempfile::tempdir().expect("tmp");
    let node = node();
    let map = one_node_map(dir.path(), node, &scene());
    let t_node_query = pose_from_xyz_rpy(1.0, -0.5, 0.0, 0.0, 0.0, 5f64.to_radians());
    let query = scene().transformed(&t_node_query.inverse());
    let truth = node.pose() * t_node_query;
    // The coarse yaw is 45° off; the position is 0.5 m off.
    let coarse = pose_from_xyz_rpy(
        truth.translation.x + 0.4,
        truth.translation.y + 0.3,
        0.0,
        0.0,
        0.0,
        yaw_of(&truth) + 45f64.to_radians(),
    );
    let guess = FineGuess {
        coarse,
        heading_yaw: None,
        node: 0,
    };
    let stage = |hypotheses: usize| {
        let cfg = FineConfig {
            method: FineMethod::Register(Method::Icp),
            initial_guess: InitialGuess::Particles,
            icp_yaw_hypotheses: hypotheses,
            ..FineConfig::default()
        };
        FineStage::new(map.clone(), None, cfg).expect("stage")
    };
    let error = |o: &FineOutcome| {
        let e = o.pose.expect("pose").inverse() * truth;
        (e.translation.vector.norm(), e.rotation.angle().to_degrees())
    };
    // One start: ICP falls into a wrong minimum, which acceptance must not pass as a right pose.
    // (ICP may also give up: no pose.)
    let single = stage(0).refine(&query, &guess).expect("icp");
    assert_eq!(single.icp_starts, 1);
    assert!(
        !single.accepted(),
        "accepted from 45° off: {:?}",
        single.pose.map(|_| error(&single))
    );
    if single.pose.is_some() {
        let (m, d) = error(&single);
        assert!(m > 0.3 || d > 3.0, "one start converged: {m} m / {d}°");
    }
    // The default hypotheses (±20°, ±40°): the −40° start lies 5° from the truth and wins.
    let multi = stage(4).refine(&query, &guess).expect("icp");
    assert!(multi.accepted(), "{:?}", multi.rejection);
    assert!(
        multi.icp_starts > 1 && multi.icp_starts <= 5,
        "{}",
        multi.icp_starts
    );
    let (m, d) = error(&multi);
    assert!(m < 0.02 && d < 0.2, "{m} m / {d}°");
}

/// The scene as the map saw it before it changed: its half with y > 2 m (a wall, a pillar and the box) was
/// not there, so that a query of the whole scene finds correspondences for about half its points.
fn scene_before_the_change() -> PointCloud {
    PointCloud::from_points(scene().points.into_iter().filter(|p| p.y < 2.0).collect())
}

#[test]
fn a_track_accepts_a_changed_scene_within_its_gate_that_a_place_refuses() {
    let dir = tempfile::tempdir().expect("tmp");
    let node = node();
    let map = one_node_map(dir.path(), node, &scene_before_the_change());
    let t_node_query = pose_from_xyz_rpy(0.6, -0.4, 0.0, 0.0, 0.0, 5f64.to_radians());
    let query = scene().transformed(&t_node_query.inverse());
    let truth = node.pose() * t_node_query;
    let off = |dx: f64, dyaw_deg: f64| FineGuess {
        coarse: pose_from_xyz_rpy(
            truth.translation.x + dx,
            truth.translation.y,
            0.0,
            0.0,
            0.0,
            yaw_of(&truth) + dyaw_deg.to_radians(),
        ),
        heading_yaw: None,
        node: 0,
    };
    let error_m = |o: &FineOutcome| {
        (o.pose.expect("pose").inverse() * truth)
            .translation
            .vector
            .norm()
    };
    // The fitness at the right pose, measured: the changed half of the scene has no correspondence.
    let probe = FineStage::new(
        map.clone(),
        None,
        FineConfig {
            method: FineMethod::Register(Method::Icp),
            min_fitness: Some(0.0),
            ..FineConfig::default()
        },
    )
    .expect("stage");
    let f = probe
        .query(&query)
        .refine_track(Method::Icp, &off(0.1, 1.0))
        .fitness;
    assert!((0.3..0.7).contains(&f), "fitness at the right pose {f}");
    // A place threshold above it, a track threshold below it.
    let cfg = FineConfig {
        method: FineMethod::Register(Method::Icp),
        min_fitness: Some(f + 0.1),
        track_min_fitness: Some(f - 0.1),
        ..FineConfig::default()
    };
    let stage = FineStage::new(map.clone(), None, cfg).expect("stage");
    let mut q = stage.query(&query);
    let place = q.refine_with(Method::Icp, &off(0.1, 1.0));
    assert!(
        matches!(place.rejection, Some(FineRejection::LowFitness { .. })),
        "{:?}",
        place.rejection
    );
    let track = q.refine_track(Method::Icp, &off(0.1, 1.0));
    assert!(track.accepted(), "{:?}", track.rejection);
    assert_eq!(track.icp_starts, 1);
    assert!(error_m(&track) < 0.02, "{} m", error_m(&track));
    // A prediction 0.8 m off: ICP converges to the same right pose, but moves it beyond the 0.3 m gate, so
    // the place threshold decides, and refuses it.
    let far = q.refine_track(Method::Icp, &off(0.8, 0.0));
    assert!(error_m(&far) < 0.05, "{} m", error_m(&far));
    assert!(
        matches!(far.rejection, Some(FineRejection::LowFitness { need, .. }) if need > f),
        "{:?}",
        far.rejection
    );
    // And a prediction turned 6°, beyond the 3° gate: ICP turns it back to the right pose, and the place
    // threshold refuses it.
    let turned = q.refine_track(Method::Icp, &off(0.0, 6.0));
    assert!(error_m(&turned) < 0.05, "{} m", error_m(&turned));
    assert!(!turned.accepted(), "turned 6° back, accepted as a track");
}

#[test]
fn the_track_threshold_comes_from_the_maps_wrong_registrations_and_never_exceeds_the_place_one() {
    let right = [0.8, 0.85, 0.9, 0.7];
    let wrong: Vec<f32> = (0..100).map(|i| 0.1 + i as f32 * 0.004).collect();
    let cal = crate::map::acceptance::icp_example(&right, &wrong);
    let icp = FineConfig {
        method: FineMethod::Register(Method::Icp),
        ..FineConfig::default()
    };
    let a = Acceptance::resolve(Method::Icp, &icp, Some(&cal));
    assert_eq!(a.track_source, ThresholdSource::Map);
    // The 90 % quantile of 0.100, 0.104, … 0.496 (nearest rank: the 90th of 100).
    assert!(
        (a.track_min_fitness - 0.456).abs() < 1e-3,
        "{}",
        a.track_min_fitness
    );
    assert!(a.min_fitness > 0.49 && a.track_min_fitness < a.min_fitness);
    // No calibration: the default; a config value wins; never above the place threshold.
    let none = Acceptance::resolve(Method::Icp, &icp, None);
    assert_eq!(
        (none.track_min_fitness, none.track_source),
        (DEFAULT_TRACK_MIN_FITNESS, ThresholdSource::Default)
    );
    let set = FineConfig {
        track_min_fitness: Some(0.2),
        ..icp
    };
    let a = Acceptance::resolve(Method::Icp, &set, Some(&cal));
    assert_eq!(
        (a.track_min_fitness, a.track_source),
        (0.2, ThresholdSource::Config)
    );
    let low_place = FineConfig {
        min_fitness: Some(0.25),
        ..icp
    };
    assert_eq!(
        Acceptance::resolve(Method::Icp, &low_place, Some(&cal)).track_min_fitness,
        0.25
    );
    for (bad, key) in [
        (
            FineConfig {
                track_min_fitness: Some(1.5),
                ..icp
            },
            "track_min_fitness",
        ),
        (
            FineConfig {
                track_gate_m: -1.0,
                ..icp
            },
            "track_gate_m",
        ),
        (
            FineConfig {
                track_gate_deg: f64::NAN,
                ..icp
            },
            "track_gate_deg",
        ),
    ] {
        assert!(
            matches!(bad.validate(), Err(FineError::InvalidConfig { name, .. }) if name == key),
            "{key}"
        );
    }
}

#[test]
fn a_search_pose_that_its_candidate_node_only_partly_covers_is_accepted_at_the_node_nearest_to_it()
{
    // Two nodes of a drive 6 m apart: the second keeps the whole room, the first only its part with y < 3
    // (what a scan 6 m back sees of it). The robot stands 0.4 m from the second; place recognition's
    // candidate is the first.
    let dir = tempfile::tempdir().expect("tmp");
    let shift = |x: f64| pose_from_xyz_rpy(x, 0.0, 0.0, 0.0, 0.0, 0.0);
    let room = scene();
    let near_end: Vec<usize> = (0..room.points.len())
        .filter(|&i| room.points[i].y < 3.0)
        .collect();
    let at = |x: f64| MapNode {
        x,
        y: 0.0,
        z: 0.0,
        yaw: 0.0,
        ..node()
    };
    let map = nodes_map(
        dir.path(),
        &[
            (at(-6.0), room.select(&near_end).transformed(&shift(6.0))),
            (at(0.0), room.clone()),
        ],
    );
    let t_map_query = pose_from_xyz_rpy(0.3, 0.25, 0.0, 0.0, 0.0, 4f64.to_radians());
    let query = room.transformed(&t_map_query.inverse());
    let guess = FineGuess {
        coarse: at(-6.0).pose(),
        heading_yaw: None,
        node: 0,
    };
    let stage_with = |min_fitness| {
        let cfg = FineConfig {
            method: FineMethod::Register(Method::Icp),
            min_fitness: Some(min_fitness),
            ..FineConfig::default()
        };
        FineStage::new(map.clone(), None, cfg).expect("stage")
    };
    let off = |o: &FineOutcome| {
        o.pose.map_or(f64::INFINITY, |p| {
            (p.inverse() * t_map_query).translation.vector.norm()
        })
    };
    // The fitness the search reaches against the candidate node (accepted at any), and ICP's from its pose
    // at the nearest node.
    let probe = stage_with(0.0);
    let mut q = probe.query(&query);
    let at_candidate = q.refine_search(Method::FpfhIcp, &guess);
    assert_eq!(at_candidate.node, 0, "{:?}", at_candidate.rejection);
    assert!(
        off(&at_candidate) < 0.1,
        "the search finds the pose: {} m",
        off(&at_candidate)
    );
    let from_pose = FineGuess {
        coarse: at_candidate.pose.expect("a pose"),
        heading_yaw: None,
        node: 1,
    };
    let at_nearest = q.refine_from(Method::Icp, &from_pose);
    assert!(
        at_nearest.fitness > at_candidate.fitness + 0.15,
        "the nearest node covers the scan better: {} against {}",
        at_nearest.fitness,
        at_candidate.fitness
    );
    // With a threshold between the two the search is refused at its candidate, and accepted at the nearest
    // node by the re-check, to centimetres.
    let stage = stage_with((at_candidate.fitness + at_nearest.fitness) / 2.0);
    let searched = stage.query(&query).refine_search(Method::FpfhIcp, &guess);
    assert!(searched.accepted(), "{:?}", searched.rejection);
    assert_eq!((searched.method, searched.node), (Method::Icp, 1));
    assert!(off(&searched) < 0.05, "{} m", off(&searched));
    // A search accepted at its candidate is the outcome itself: the node nearest to the robot's pose.
    let direct = stage.query(&query).refine_search(
        Method::FpfhIcp,
        &FineGuess {
            node: 1,
            coarse: at(0.0).pose(),
            ..guess
        },
    );
    assert!(direct.accepted(), "{:?}", direct.rejection);
    assert_eq!((direct.method, direct.node), (Method::FpfhIcp, 1));
}

#[test]
fn a_candidate_metres_from_its_node_is_verified_by_the_search_method_where_icp_fails() {
    let dir = tempfile::tempdir().expect("tmp");
    let node = node();
    let map = one_node_map(dir.path(), node, &scene());
    // The robot stands 7 m along the room from the node, turned by 30°: what place recognition's best match
    // is from the truth at a drive's start.
    let t_node_query = pose_from_xyz_rpy(7.0, 1.5, 0.0, 0.0, 0.0, 30f64.to_radians());
    let query = scene().transformed(&t_node_query.inverse());
    let truth = node.pose() * t_node_query;
    let guess = FineGuess {
        coarse: node.pose(),
        heading_yaw: None,
        node: 0,
    };
    let icp = FineConfig {
        method: FineMethod::Register(Method::Icp),
        min_fitness: Some(0.5),
        ..FineConfig::default()
    };
    let stage = FineStage::new(map.clone(), None, icp).expect("stage");
    assert_eq!(stage.search_method(), Some(Method::FpfhIcp));
    let mut q = stage.query(&query);
    let local = q.refine(&guess).expect("icp");
    let off = |o: &FineOutcome| {
        o.pose.map_or(f64::INFINITY, |p| {
            (p.inverse() * truth).translation.vector.norm()
        })
    };
    assert!(
        !local.accepted(),
        "ICP accepted from 7 m off ({} m from the truth): the test proves nothing",
        off(&local)
    );
    // As a correction of an estimate, 7 m is beyond max_correction_m (5 m); as a search, within 10 m.
    let as_estimate = q.refine_with(Method::FpfhIcp, &guess);
    assert!(
        matches!(
            as_estimate.rejection,
            Some(FineRejection::TooFarFromCoarse { .. })
        ),
        "{:?}",
        as_estimate.rejection
    );
    let global = q.refine_search(Method::FpfhIcp, &guess);
    assert!(global.accepted(), "{:?}", global.rejection);
    assert!(off(&global) < 0.05, "{} m", off(&global));
    // Not for a global configured method, not with `none`, and a local search method is refused.
    let dlf = FineStage::new(
        map.clone(),
        None,
        FineConfig {
            method: FineMethod::Register(Method::Fpfh),
            ..icp
        },
    )
    .expect("stage");
    assert_eq!(dlf.search_method(), None);
    let none = FineStage::new(
        map.clone(),
        None,
        FineConfig {
            search_method: FineMethod::None,
            ..icp
        },
    )
    .expect("stage");
    assert_eq!(none.search_method(), None);
    let needs_net = FineStage::new(
        map,
        None,
        FineConfig {
            search_method: FineMethod::Register(Method::DlfIcp),
            ..icp
        },
    )
    .expect("stage");
    assert_eq!(needs_net.search_method(), None, "no network: no dlf search");
    assert!(matches!(
        FineConfig {
            search_method: FineMethod::Register(Method::Icp),
            ..icp
        }
        .validate(),
        Err(FineError::InvalidConfig {
            name: "search_method",
            ..
        })
    ));
}

#[test]
fn rejections_and_config_errors() {
    let dir = tempfile::tempdir().expect("tmp");
    let map = one_node_map(dir.path(), node(), &scene());
    assert!(matches!(
        FineStage::new(map.clone(), None, FineConfig::default()),
        Err(FineError::NeedsNetwork { method: "dlf+icp" })
    ));
    assert!(matches!(
        FineStage::new(
            map.clone(),
            None,
            FineConfig {
                voxel: -1.0,
                method: FineMethod::Register(Method::Icp),
                ..FineConfig::default()
            }
        ),
        Err(FineError::InvalidConfig { name: "voxel", .. })
    ));
    let icp = FineConfig {
        method: FineMethod::Register(Method::Icp),
        initial_guess: InitialGuess::Particles,
        max_correction_m: 0.5,
        ..FineConfig::default()
    };
    let stage = FineStage::new(map.clone(), None, icp).expect("stage");
    let truth = node().pose();
    // The coarse estimate is 0.8 m off: ICP recovers the truth, which is farther than 0.5 m from it.
    let coarse = pose_from_xyz_rpy(
        truth.translation.x + 0.8,
        truth.translation.y,
        0.0,
        0.0,
        0.0,
        yaw_of(&truth),
    );
    let g = FineGuess {
        coarse,
        heading_yaw: None,
        node: 0,
    };
    let o = stage.refine(&scene(), &g).expect("outcome");
    assert!(
        matches!(o.rejection, Some(FineRejection::TooFarFromCoarse { .. })),
        "{:?}",
        o.rejection
    );
    assert!(!o.accepted() && o.pose.is_some());
    // A scan of a few collinear points registers to nothing: a specific reason, no pose.
    let line = PointCloud::from_points(
        (0..300)
            .map(|i| Point3::new(2.0 + i as f32 * 0.05, 0.0, 0.0))
            .collect(),
    );
    for m in [Method::Icp, Method::Fpfh, Method::FpfhIcp] {
        let o = stage.refine_many(&[m], &line, &g).pop().expect("outcome");
        assert!(!o.accepted(), "{m}: {o:?}");
        assert!(o.rejection.is_some());
    }
    // A node index outside the map.
    let bad = FineGuess { node: 7, ..g };
    let o = stage.refine(&scene(), &bad).expect("outcome");
    assert!(matches!(o.rejection, Some(FineRejection::Error(_))));
    // dlf without a network in refine_many is a rejection, not a panic.
    let o = stage
        .refine_many(&[Method::Dlf], &scene(), &g)
        .pop()
        .expect("outcome");
    assert!(matches!(o.rejection, Some(FineRejection::Error(_))));
}

#[test]
fn tracking_clouds_are_prepared_once_per_node_for_every_robot() {
    let dir = tempfile::tempdir().expect("tmp");
    let cloud = scene();
    let map = one_node_map(dir.path(), node(), &cloud);
    let cfg = FineConfig {
        method: FineMethod::Register(Method::Icp),
        ..FineConfig::default()
    };
    let stage = FineStage::new(map, None, cfg).expect("stage");
    let normals = NormalParams {
        k: 20,
        radius: Some(1.0),
        viewpoint: nalgebra::Point3::origin(),
    };
    let a = stage.tracking_cloud(0, 0.5, &normals).expect("cloud");
    let before = stage.cache_stats();
    let b = stage.tracking_cloud(0, 0.5, &normals).expect("cloud");
    assert!(
        Arc::ptr_eq(&a, &b),
        "a second robot gets the same prepared cloud"
    );
    assert_eq!(stage.cache_stats().hits, before.hits + 1);
    // One point per 0.5 m voxel, each with a normal; fewer than the scene's points.
    assert_eq!(a.points.len(), a.normals.len());
    assert!(
        a.points.len() < cloud.len() && a.points.len() > 100,
        "{}",
        a.points.len()
    );
    assert!(
        a.normals
            .iter()
            .filter(|n| (n.norm() - 1.0).abs() < 1e-3)
            .count()
            > a.points.len() * 9 / 10
    );
    // Another voxel: computed for the asker, not cached in place of the first.
    let c = stage.tracking_cloud(0, 0.25, &normals).expect("cloud");
    assert_eq!(c.voxel, 0.25);
    assert!(c.points.len() > a.points.len());
    assert!(Arc::ptr_eq(
        &a,
        &stage.tracking_cloud(0, 0.5, &normals).expect("cloud")
    ));
    assert!(stage.tracking_cloud(7, 0.5, &normals).is_err(), "no node 7");
}

#[test]
fn a_stage_for_another_method_uses_the_targets_this_one_prepared() {
    let dir = tempfile::tempdir().expect("tmp");
    let cloud = scene();
    let map = one_node_map(dir.path(), node(), &cloud);
    let cfg = FineConfig {
        method: FineMethod::Register(Method::Icp),
        ..FineConfig::default()
    };
    let icp = FineStage::new(map, None, cfg).expect("stage");
    // The robot stands on the node.
    let guess = FineGuess {
        coarse: node().pose(),
        heading_yaw: None,
        node: 0,
    };
    assert!(icp.refine(&cloud, &guess).is_some_and(|o| o.accepted()));
    let prepared = icp.cache_stats();
    assert_eq!((prepared.hits, prepared.misses), (0, 1), "{prepared:?}");
    // fpfh+icp refines with ICP last: its stage finds node 0's ICP targets prepared.
    let both = icp
        .with_method(FineMethod::Register(Method::FpfhIcp))
        .expect("stage");
    assert!(both.refine(&cloud, &guess).is_some_and(|o| o.accepted()));
    let after = icp.cache_stats();
    assert_eq!(after, both.cache_stats(), "one cache, one set of counters");
    assert!(after.hits >= 1, "{after:?}");
    assert_eq!(after.nodes, 1, "{after:?}");
    // Its FPFH features were new: one more miss, and no ICP target computed twice.
    assert_eq!(after.misses, prepared.misses + 1, "{after:?}");
}
#[test]
fn the_stage_is_shareable_between_robots() {
    fn shareable<T: Send + Sync>() {}
    shareable::<FineStage>();
    shareable::<Arc<FineStage>>();
}

#[test]
fn config_parses_from_toml_with_defaults() {
    let c: FineConfig =
        toml::from_str("method = \"fpfh+icp\"\nlayer = \"bntr5\"\ninitial_guess = \"particles\"")
            .expect("toml");
    assert_eq!(c.method, FineMethod::Register(Method::FpfhIcp));
    assert_eq!(c.layer.name(), "bntr5");
    assert_eq!(c.initial_guess, InitialGuess::Particles);
    assert_eq!(c.max_correction_m, FineConfig::default().max_correction_m);
    assert!(toml::from_str::<FineConfig>("layer = \"nope\"").is_err());
    assert!(toml::from_str::<FineConfig>("method = \"gicp\"").is_err());
    let none: FineConfig = toml::from_str("method = \"none\"").expect("toml");
    assert_eq!(none.method.method(), None);
    let text = toml::to_string(&FineConfig::default()).expect("serialise");
    assert_eq!(
        toml::from_str::<FineConfig>(&text).expect("round trip"),
        FineConfig::default()
    );
}
