//! Scan tracking (`[localizer.scan_tracking]`) on the simulator's `tiny` world with scans 0.5 m apart (two scans
//! per MCL update): once tracking, every scan gets a fix (the MCL updates and, between them, the tracked ones),
//! the tracked fixes stay on the ground truth, and a kidnapping in tracking mode is still reported and recovered
//! from within 20 m.

use mcl_dlf::cloud::PointCloud;
use mcl_dlf::geometry::Pose;
use mcl_dlf::localizer::{
    FineConfig, FineMethod, FineStage, Fix, FixSource, Localizer, LocalizerConfig,
    ScanTrackingConfig, SkipReason, Status,
};
use mcl_dlf::map::descriptor::build_descriptor;
use mcl_dlf::map::format::write_map;
use mcl_dlf::map::{Map, MapData};
use mcl_dlf::net::descriptor::DescriptorKind;
use mcl_dlf::register::Method;
use nalgebra::Point3;
use std::sync::{Arc, OnceLock};

mod common;

const QUERY: &str = "2025-06-15";
/// Seconds between scans: 0.5 m at 1.25 m/s.
const SCAN_DT_NS: i64 = 400_000_000;

fn world() -> &'static common::TinyWorld {
    static W: OnceLock<common::TinyWorld> = OnceLock::new();
    W.get_or_init(|| common::tiny_scancontext_world("scan_tracking_tiny", 0.5))
}

fn localizer(map: &Arc<Map>, tracking: bool, method: Method) -> Localizer {
    localizer_with(map, tracking, method, None)
}

fn localizer_with(
    map: &Arc<Map>,
    tracking: bool,
    method: Method,
    min_fitness: Option<f64>,
) -> Localizer {
    let tracking = ScanTrackingConfig {
        enabled: tracking,
        ..ScanTrackingConfig::default()
    };
    localizer_tracking(map, tracking, method, min_fitness)
}

fn localizer_tracking(
    map: &Arc<Map>,
    scan_tracking: ScanTrackingConfig,
    method: Method,
    min_fitness: Option<f64>,
) -> Localizer {
    let (d, _) = build_descriptor(DescriptorKind::Scancontext, None).unwrap();
    let config = LocalizerConfig {
        scan_tracking,
        ..LocalizerConfig::default()
    };
    // A test that sets the place threshold sets the track gate's to it as well: no lower fitness passes.
    let fine = FineConfig {
        method: FineMethod::Register(method),
        min_fitness,
        track_min_fitness: min_fitness,
        ..FineConfig::default()
    };
    let stage = Arc::new(FineStage::new(map.clone(), None, fine).unwrap());
    Localizer::new(Arc::new(map.nodes_for_mcl().unwrap()), d, config).with_fine(stage)
}

fn planar_error(a: &Pose, b: &Pose) -> f64 {
    (a.translation.vector - b.translation.vector).xy().norm()
}

fn median(mut v: Vec<f64>) -> f64 {
    assert!(!v.is_empty());
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Replays the first `n` scans: per scan, the localizer's answer and the ground truth.
fn replay_raw(l: &mut Localizer, n: usize) -> Vec<(Result<Fix, SkipReason>, Pose)> {
    let w = world();
    let session = mcl_dlf::dataset::open(&w.data.join(QUERY)).unwrap();
    let odo = session.odometry.as_ref().unwrap();
    let mut out = Vec::new();
    for (i, o) in odo.iter().enumerate().take(n.min(session.len())) {
        let stamp = i as i64 * SCAN_DT_NS;
        l.on_odometry(stamp, o);
        let gt = *session.ground_truth_at(i).unwrap();
        out.push((l.on_scan(stamp, &session.read_scan(i).unwrap()), gt));
    }
    out
}

/// Replays the first `n` scans; per scan: the fix's source and error, or `None` when no fix came.
fn replay(l: &mut Localizer, n: usize) -> Vec<Option<(FixSource, Status, f64)>> {
    replay_raw(l, n)
        .into_iter()
        .enumerate()
        .map(|(i, (fix, gt))| match fix {
            Ok(fix) => Some((fix.source, fix.status, planar_error(&fix.pose, &gt))),
            Err(SkipReason::NotDue { .. } | SkipReason::Tracking(_)) => None,
            Err(e) => panic!("scan {i}: {e:?}"),
        })
        .collect()
}

#[test]
fn once_tracking_every_scan_gets_a_fix_and_the_tracked_ones_stay_on_the_truth() {
    let map = Arc::new(Map::open(&world().map).unwrap());
    const N: usize = 160;
    let mut on = localizer(&map, true, Method::Icp);
    let with = replay(&mut on, N);
    let first = with
        .iter()
        .position(|f| matches!(f, Some((FixSource::Tracked, _, _))))
        .expect("scan tracking never armed");
    let after = &with[first..];
    let fixes = after.iter().filter(|f| f.is_some()).count();
    let tracked: Vec<f64> = after
        .iter()
        .filter_map(|f| match f {
            Some((FixSource::Tracked, _, e)) => Some(*e),
            _ => None,
        })
        .collect();
    eprintln!(
        "armed at scan {first}; {fixes} fixes for {} scans, {} tracked, median {:.3} m, max {:.3} m",
        after.len(),
        tracked.len(),
        median(tracked.clone()),
        tracked.iter().cloned().fold(0.0, f64::max)
    );
    assert!(first < 40, "armed only at scan {first}");
    assert!(
        fixes as f64 >= 0.95 * after.len() as f64,
        "{fixes} fixes for {} scans once tracking",
        after.len()
    );
    // Half the scans fall between two updates.
    assert!(
        tracked.len() as f64 >= 0.4 * after.len() as f64,
        "{} tracked",
        tracked.len()
    );
    assert!(median(tracked.clone()) < 0.10, "median {}", median(tracked));
    // Without tracking the same drive gets a fix only at the updates: every other scan.
    let mut off = localizer(&map, false, Method::Icp);
    let without = replay(&mut off, N);
    let plain = without[first..].iter().filter(|f| f.is_some()).count();
    assert!(
        (plain as f64) < 0.6 * after.len() as f64,
        "{plain} fixes without tracking"
    );
    assert!(
        without.iter().flatten().all(|f| f.0 != FixSource::Tracked),
        "tracked fixes with tracking off"
    );
}

#[test]
fn a_kidnapping_in_tracking_mode_is_reported_and_recovered_from_within_20_m() {
    let w = world();
    let map = Arc::new(Map::open(&w.map).unwrap());
    let session = mcl_dlf::dataset::open(&w.data.join(QUERY)).unwrap();
    let odo = session.odometry.as_ref().unwrap();
    let mut l = localizer(&map, true, Method::FpfhIcp);
    // Scans 0..KIDNAP_AT, then the robot is carried to scan RESUME (about 60 m on, on the map) while its odometry
    // runs on from where it was.
    const KIDNAP_AT: usize = 32;
    const RESUME: usize = 92;
    let rebase = odo[KIDNAP_AT - 1] * odo[RESUME].inverse();
    let gt = |i: usize| *session.ground_truth_at(i).unwrap();
    let (mut tracked_before, mut lost_at, mut found_at) = (false, None, None);
    let (mut travel, mut prev_gt): (f64, Option<Pose>) = (0.0, None);
    let mut stamp = 0i64;
    let mut updates_after = 0;
    // The registration method of each update before the kidnapping, and whether tracking was armed for it.
    let mut methods_before: Vec<(bool, Method)> = Vec::new();
    for i in (0..KIDNAP_AT).chain(RESUME..session.len().min(RESUME + 60)) {
        let kidnapped = i >= RESUME;
        stamp += SCAN_DT_NS;
        if kidnapped {
            if let Some(p) = prev_gt {
                travel += planar_error(&gt(i), &p);
            }
            prev_gt = Some(gt(i));
        }
        l.on_odometry(stamp, &if kidnapped { rebase * odo[i] } else { odo[i] });
        let armed = l.scan_tracking();
        let fix = match l.on_scan(stamp, &session.read_scan(i).unwrap()) {
            Ok(f) => f,
            Err(SkipReason::Tracking(why)) => {
                eprintln!("scan {i}: not tracked: {why}");
                continue;
            }
            Err(SkipReason::NotDue { .. }) => continue,
            Err(e) => panic!("{e:?}"),
        };
        let err = planar_error(&fix.pose, &gt(i));
        eprintln!(
            "scan {i}: {:?} {:?} error {err:.2} m, travel after kidnapping {travel:.1} m",
            fix.status, fix.source
        );
        if !kidnapped {
            tracked_before |= fix.source == FixSource::Tracked && err < 0.5;
            // An update's registration (a confirmed one while armed publishes its scan's tracked registration).
            if let Some(o) = fix.fine.as_ref().filter(|o| o.accepted()) {
                methods_before.push((armed, o.method));
            }
            continue;
        }
        // A tracked fix after the kidnapping is never confidently wrong for long: tracking is handed back.
        if fix.source != FixSource::Tracked || fix.fine.is_some() {
            updates_after += 1;
        }
        if fix.status == Status::Lost && lost_at.is_none() {
            lost_at = Some((updates_after, travel));
        }
        if lost_at.is_some() && found_at.is_none() && fix.status == Status::Tracking {
            assert!(err < 3.0, "tracking again, but {err:.1} m off");
            found_at = Some(travel);
        }
    }
    assert!(
        tracked_before,
        "scan tracking never ran before the kidnapping"
    );
    // An update while tracking is armed registers with ICP from the tracked pose (no FPFH matching and RANSAC);
    // one that is not armed runs the configured method.
    assert!(
        methods_before.contains(&(true, Method::Icp)),
        "{methods_before:?}"
    );
    assert!(
        methods_before.contains(&(false, Method::FpfhIcp)),
        "{methods_before:?}"
    );
    assert!(
        methods_before
            .iter()
            .all(|&(armed, m)| armed || m == Method::FpfhIcp),
        "{methods_before:?}"
    );
    // The kidnap test of `fine_tiny` (an update every 2 m) bounds this by 4 updates: 8 m of driving.
    let (lost, lost_travel) = lost_at.expect("the kidnapping was never reported");
    assert!(
        lost_travel <= 8.0,
        "reported lost only at update {lost}, {lost_travel:.1} m after it"
    );
    let found = found_at.expect("never tracking again after the kidnapping");
    assert!(found <= 20.0, "tracking again only after {found:.1} m");
}

/// An update whose registrations are all rejected while the robot is tracked (here: a fine acceptance stricter than
/// half the updates' fitness) publishes its scan's own tracked registration instead of the coarse pose, and
/// tracking stays armed; without scan tracking the same updates publish the coarse pose.
#[test]
fn an_update_without_an_accepted_registration_publishes_the_tracked_one() {
    let map = Arc::new(Map::open(&world().map).unwrap());
    const N: usize = 160;
    // Per fix: source, update index, the update's registration fitness (none between updates), error.
    let fitness = |l: &mut Localizer| {
        replay_raw(l, N)
            .into_iter()
            .filter_map(|(fix, gt)| fix.ok().map(|f| (f, gt)))
            .map(|(f, gt)| {
                let fit = f.fine.as_ref().map(|o| o.fitness);
                (f.source, f.update_index, fit, planar_error(&f.pose, &gt))
            })
            .collect::<Vec<_>>()
    };
    // Tracked, the updates' ICP fitness runs 0.50-0.84 on this drive, above 0.7 from about the 20th update to
    // the 60th: tracking arms there, and the updates after it that fall below 0.7 are rejected.
    const STRICT: Option<f64> = Some(0.7);
    let mut on = localizer_with(&map, true, Method::Icp, STRICT);
    let with = fitness(&mut on);
    let armed = with
        .iter()
        .position(|f| f.0 == FixSource::Tracked)
        .expect("scan tracking never armed");
    // Updates whose registration was rejected (they carry its outcome) published as tracked fixes: the fallback.
    let fell_back = |f: &(FixSource, usize, Option<f64>, f64)| {
        f.2.is_some_and(|v| v < 0.7) && f.0 == FixSource::Tracked
    };
    let fallback: Vec<&(FixSource, usize, Option<f64>, f64)> =
        with[armed..].iter().filter(|f| fell_back(f)).collect();
    eprintln!("armed at fix {armed}; fallback fixes {fallback:?}");
    assert!(
        !fallback.is_empty(),
        "no update fell back to the tracked registration"
    );
    assert!(
        fallback.iter().all(|f| f.2 < STRICT && f.3 < 0.10),
        "{fallback:?}"
    );
    // At most `max_failures` - 1 (2) of them in a row: the next unconfirmed update disarms tracking.
    let mut run = 0;
    for f in with[armed..].iter().filter(|f| f.2.is_some()) {
        run = if fell_back(f) { run + 1 } else { 0 };
        assert!(run <= 2, "{run} fallback updates in a row");
    }
    // Without scan tracking the same updates publish the coarse estimate.
    let mut off = localizer_with(&map, false, Method::Icp, STRICT);
    let without = fitness(&mut off);
    let coarse = without
        .iter()
        .filter(|f| f.2.is_some_and(|v| v < 0.7) && f.0 == FixSource::Coarse)
        .count();
    assert!(
        coarse >= fallback.len(),
        "{coarse} coarse fixes without tracking"
    );
    assert!(without.iter().all(|f| f.0 != FixSource::Tracked));
}

/// The tiny world's map without its nodes within `radius` of the query drive's scans `hole`: a stretch of the
/// drive that the map does not cover.
fn map_with_hole(name: &str, hole: std::ops::Range<usize>, radius: f64) -> Arc<Map> {
    let w = world();
    let session = mcl_dlf::dataset::open(&w.data.join(QUERY)).unwrap();
    let gone: Vec<[f64; 2]> = hole
        .map(|i| {
            let p = session.ground_truth_at(i).unwrap().translation;
            [p.x, p.y]
        })
        .collect();
    let full = Map::open(&w.map).unwrap().to_data();
    let dim = full.descriptor_dim;
    let mut out = MapData {
        meta: full.meta.clone(),
        nodes: Vec::new(),
        descriptor_dim: dim,
        descriptors: Vec::new(),
        cloud_offsets: vec![0],
        cloud_points: Vec::new(),
    };
    for (i, node) in full.nodes.iter().enumerate() {
        if gone
            .iter()
            .any(|p| (p[0] - node.x).hypot(p[1] - node.y) <= radius)
        {
            continue;
        }
        out.nodes.push(*node);
        out.descriptors
            .extend_from_slice(&full.descriptors[i * dim..(i + 1) * dim]);
        let (a, b) = (
            full.cloud_offsets[i] as usize,
            full.cloud_offsets[i + 1] as usize,
        );
        out.cloud_points
            .extend_from_slice(&full.cloud_points[3 * a..3 * b]);
        out.cloud_offsets.push(out.cloud_points.len() as u64 / 3);
    }
    eprintln!(
        "hole: {} of {} nodes left",
        out.nodes.len(),
        full.nodes.len()
    );
    assert!(
        out.nodes.len() + 20 < full.nodes.len(),
        "the hole took too few nodes"
    );
    let path = w.map.with_file_name(format!("tiny-{name}.map.safetensors"));
    write_map(&path, &out).unwrap();
    Arc::new(Map::open(&path).unwrap())
}

/// Off the map, scan tracking goes on against the robot's own recent scans (`off_map_odometry`): every scan
/// through a stretch that the map does not cover gets a fix, `unconfirmed` there, on the truth, its covariance
/// growing with the distance; after the stretch the track is anchored to the map again (`tracking`, tight
/// covariance). Without the own scans the stretch gets the updates' dead-reckoned fixes only.
#[test]
fn off_the_map_scan_tracking_goes_on_against_the_robots_own_scans() {
    const N: usize = 240;
    let map = map_with_hole("hole", 80..110, 25.0);
    let nodes = map.nodes_for_mcl().unwrap();
    let run = |odometry: bool, max_odometry_m: f64| {
        let tracking = ScanTrackingConfig {
            enabled: true,
            off_map_odometry: odometry,
            max_odometry_m,
            ..ScanTrackingConfig::default()
        };
        let mut l = localizer_tracking(&map, tracking, Method::Icp, None);
        replay_raw(&mut l, N)
    };
    let with = run(true, 250.0);
    let off: Vec<usize> = (0..N)
        .filter(|&i| {
            let p = with[i].1.translation;
            nodes.nearest_node([p.x, p.y]).1 > 5.0
        })
        .collect();
    let armed = with
        .iter()
        .position(|(f, _)| f.as_ref().is_ok_and(|f| f.source == FixSource::Tracked))
        .expect("scan tracking never armed");
    let (first, last) = (off[0], off[off.len() - 1]);
    // Per off-map scan: source, status, error, position sigma.
    let through: Vec<Option<(FixSource, Status, f64, f64)>> = with[first..=last]
        .iter()
        .map(|(f, gt)| {
            f.as_ref().ok().map(|f| {
                let sigma = f.covariance[0][0].max(f.covariance[1][1]).sqrt();
                (f.source, f.status, planar_error(&f.pose, gt), sigma)
            })
        })
        .collect();
    eprintln!(
        "armed at {armed}; off the map: scans {first}..={last} ({} of them)",
        off.len()
    );
    for (i, f) in through.iter().enumerate() {
        match &with[first + i].0 {
            Err(e) => eprintln!("  scan {}: {e:?}", first + i),
            Ok(_) => eprintln!("  scan {}: {f:?}", first + i),
        }
    }
    assert!(
        armed < first && off.len() >= 20,
        "armed {armed}, off {off:?}"
    );
    let fixes: Vec<&(FixSource, Status, f64, f64)> = through.iter().flatten().collect();
    assert!(
        fixes.len() as f64 >= 0.95 * through.len() as f64,
        "{} fixes for {} scans off the map",
        fixes.len(),
        through.len()
    );
    assert!(
        fixes.iter().all(|f| f.2 < 0.3),
        "an off-map fix more than 0.3 m off"
    );
    assert!(median(fixes.iter().map(|f| f.2).collect()) < 0.10);
    // Registered against the own scans: tracked, the covariance wider than the map's 2 cm floor and growing with
    // the travel since the map last anchored a fix (2 cm per metre by default).
    let own: Vec<f64> = fixes
        .iter()
        .filter(|f| f.0 == FixSource::Tracked && f.3 > 0.03)
        .map(|f| f.3)
        .collect();
    assert!(own.len() >= 10, "{} fixes against the own scans", own.len());
    let widest = own.iter().cloned().fold(0.0, f64::max);
    assert!(widest > 0.15, "widest position sigma {widest}");
    let unconfirmed = fixes.iter().filter(|f| f.1 == Status::Unconfirmed).count();
    assert!(unconfirmed >= 10, "{unconfirmed} unconfirmed");
    // Anchored to the map again: tracked fixes with `tracking`, a tight covariance, on the truth.
    let after: Vec<(FixSource, Status, f64, f64)> = with[last + 10..]
        .iter()
        .filter_map(|(f, gt)| {
            f.as_ref().ok().map(|f| {
                (
                    f.source,
                    f.status,
                    planar_error(&f.pose, gt),
                    f.covariance[0][0].sqrt(),
                )
            })
        })
        .collect();
    let anchored = after
        .iter()
        .filter(|f| f.0 == FixSource::Tracked && f.1 == Status::Tracking && f.3 < 0.05 && f.2 < 0.1)
        .count();
    assert!(
        anchored * 2 >= with.len() - last - 10,
        "{anchored} anchored tracked fixes after the stretch: {after:?}"
    );
    // Without the own scans, the scans that were registered against them get a fix at every other scan (the
    // updates, dead-reckoned) at most.
    let own_scans: Vec<usize> = (first..=last)
        .filter(|&i| {
            with[i]
                .0
                .as_ref()
                .is_ok_and(|f| f.source == FixSource::Tracked && f.covariance[0][0].sqrt() > 0.03)
        })
        .collect();
    let without = run(false, 250.0);
    let plain = own_scans.iter().filter(|&&i| without[i].0.is_ok()).count();
    eprintln!(
        "without the own scans: {plain} fixes for the {} scans registered against them",
        own_scans.len()
    );
    assert!(
        (plain as f64) < 0.6 * own_scans.len() as f64,
        "{plain} fixes for {} scans",
        own_scans.len()
    );
    // With `max_odometry_m` = 3 the own scans carry the track 3 m at most: no tracked fix wider than 2 cm +
    // 3 × 2 cm, and fewer of those scans get a tracked fix.
    let short = run(true, 3.0);
    let sigmas: Vec<f64> = own_scans
        .iter()
        .filter_map(|&i| short[i].0.as_ref().ok())
        .filter(|f| f.source == FixSource::Tracked)
        .map(|f| f.covariance[0][0].sqrt())
        .collect();
    let widest = sigmas.iter().cloned().fold(0.0, f64::max);
    eprintln!(
        "max_odometry_m 3: {} tracked fixes for those scans, widest sigma {widest:.3} m",
        sigmas.len()
    );
    assert!(widest < 0.09, "{sigmas:?}");
    assert!(sigmas.len() < own_scans.len(), "{sigmas:?}");
}

/// A scan of a blocked sensor: `n` points on a half sphere 0.4 m in front of it (a person standing at the robot).
fn blocked_scan(n: usize) -> PointCloud {
    let points = (0..n)
        .map(|k| {
            let a = std::f32::consts::PI * (k as f32 / n as f32 - 0.5);
            let b = 0.7 * ((k * 7919 % n) as f32 / n as f32 - 0.5);
            Point3::new(
                0.4 * a.cos() * b.cos(),
                0.4 * a.sin() * b.cos(),
                0.4 * b.sin(),
            )
        })
        .collect();
    PointCloud::from_points(points)
}

#[test]
fn a_track_lost_off_the_map_goes_on_from_the_held_pose() {
    // Off the map (the hole of the test above), the sensor is blocked for four scans: their registrations against
    // the own scans are rejected and tracking disarms. The next update is held on dead reckoning, and a new chain
    // of own scans starts there, so the scans after it get tracked fixes again, not only the updates' ones.
    const N: usize = 200;
    let map = map_with_hole("hole-blocked", 80..110, 25.0);
    let nodes = map.nodes_for_mcl().unwrap();
    let tracking = ScanTrackingConfig {
        enabled: true,
        ..ScanTrackingConfig::default()
    };
    let mut l = localizer_tracking(&map, tracking, Method::Icp, None);
    let w = world();
    let session = mcl_dlf::dataset::open(&w.data.join(QUERY)).unwrap();
    let odo = session.odometry.as_ref().unwrap();
    let mut out = Vec::new();
    let mut blocked = None;
    for (i, o) in odo.iter().enumerate().take(N.min(session.len())) {
        let stamp = i as i64 * SCAN_DT_NS;
        l.on_odometry(stamp, o);
        let gt = *session.ground_truth_at(i).unwrap();
        let off = nodes.nearest_node([gt.translation.x, gt.translation.y]).1 > 5.0;
        // Blocked from the 40th scan off the map on (where the map's far clouds no longer accept the updates'
        // registrations), for four scans.
        let off_so_far = out.iter().filter(|(_, _, off)| *off).count();
        let scan = if off && (40..44).contains(&off_so_far) {
            blocked.get_or_insert(i);
            blocked_scan(8000)
        } else {
            session.read_scan(i).unwrap()
        };
        out.push((l.on_scan(stamp, &scan), gt, off));
    }
    let from = blocked.expect("the drive never left the map") + 4;
    let last = out.iter().rposition(|(_, _, off)| *off).unwrap();
    for (i, (f, gt, off)) in out.iter().enumerate().take(last + 1).skip(from - 6) {
        match f {
            Ok(f) => eprintln!(
                "  scan {i} off {off}: {:?} {:?} {:.3} m",
                f.source,
                f.status,
                planar_error(&f.pose, gt)
            ),
            Err(e) => eprintln!("  scan {i} off {off}: {e:?}"),
        }
    }
    // Tracking was disarmed by the blocked scans: some scan after them had no fix.
    assert!(
        out[from - 4..from + 2].iter().any(|(f, _, _)| f.is_err()),
        "the blocked scans did not disarm tracking"
    );
    // From two updates after the block to the end of the hole: a fix for every scan, tracked ones among them,
    // all within 0.3 m of the truth.
    let after = &out[from + 4..=last];
    assert!(after.len() >= 10, "{} scans after the block", after.len());
    let fixes: Vec<&Fix> = after
        .iter()
        .filter_map(|(f, _, _)| f.as_ref().ok())
        .collect();
    assert!(
        fixes.len() as f64 >= 0.9 * after.len() as f64,
        "{} fixes for {} scans",
        fixes.len(),
        after.len()
    );
    let tracked = fixes
        .iter()
        .filter(|f| f.source == FixSource::Tracked)
        .count();
    assert!(tracked * 3 >= after.len(), "{tracked} tracked fixes");
    for (f, gt, _) in after {
        if let Ok(f) = f {
            assert!(planar_error(&f.pose, gt) < 0.3, "{f:?}");
        }
    }
}

#[test]
fn a_robot_carried_from_off_the_map_onto_it_is_found_there() {
    // Tracked on its own scans in the hole, the robot is carried to scan RESUME, on the map, 40 m away, while its
    // odometry runs on from where it was. Its scans stop registering against its own and tracking disarms. No
    // chain of own scans starts again from the held pose: the update that disarmed it had skipped the
    // relocalization candidate, and the next ones verify it, which is where the robot now is. So no fix after the
    // kidnapping claims a registration at the old place (an own-scan chain there did, 35-42 m off), and the robot
    // is found there once the tracker's hold off the map gives out.
    let map = map_with_hole("hole-carried", 80..110, 25.0);
    let nodes = map.nodes_for_mcl().unwrap();
    let session = mcl_dlf::dataset::open(&world().data.join(QUERY)).unwrap();
    let odo = session.odometry.as_ref().unwrap();
    let tracking = ScanTrackingConfig {
        enabled: true,
        ..ScanTrackingConfig::default()
    };
    let mut l = localizer_tracking(&map, tracking, Method::Icp, None);
    const KIDNAP_AT: usize = 96;
    const RESUME: usize = 190;
    let rebase = odo[KIDNAP_AT - 1] * odo[RESUME].inverse();
    let gt = |i: usize| *session.ground_truth_at(i).unwrap();
    let off = |p: &Pose| nodes.nearest_node([p.translation.x, p.translation.y]).1 > 5.0;
    assert!(off(&gt(KIDNAP_AT - 1)) && !off(&gt(RESUME)));
    let (mut travel, mut found_at, mut own_before) = (0.0, None, 0);
    let mut wrongly_tracked = Vec::new();
    let mut stamp = 0i64;
    for i in (0..KIDNAP_AT).chain(RESUME..session.len().min(RESUME + 80)) {
        let kidnapped = i >= RESUME;
        stamp += SCAN_DT_NS;
        if kidnapped && i > RESUME {
            travel += planar_error(&gt(i), &gt(i - 1));
        }
        l.on_odometry(stamp, &if kidnapped { rebase * odo[i] } else { odo[i] });
        let Ok(fix) = l.on_scan(stamp, &session.read_scan(i).unwrap()) else {
            continue;
        };
        let err = planar_error(&fix.pose, &gt(i));
        if !kidnapped {
            own_before += usize::from(
                fix.source == FixSource::Tracked && fix.covariance[0][0].sqrt() > 0.03 && err < 0.3,
            );
            continue;
        }
        eprintln!(
            "scan {i}: {:?} {:?} error {err:.2} m, travel after kidnapping {travel:.1} m",
            fix.status, fix.source
        );
        if fix.source == FixSource::Tracked && err > 1.0 {
            wrongly_tracked.push(i);
        }
        if found_at.is_none() && fix.status == Status::Tracking && err < 0.5 {
            found_at = Some(travel);
        }
    }
    assert!(
        own_before >= 5,
        "{own_before} fixes against the own scans before"
    );
    assert!(
        wrongly_tracked.is_empty(),
        "tracked fixes more than 1 m off after the kidnapping: scans {wrongly_tracked:?}"
    );
    let found = found_at.expect("never tracking at the new place");
    assert!(found <= 40.0, "tracking there only after {found:.1} m");
}
