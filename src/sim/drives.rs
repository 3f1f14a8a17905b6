//! Drives: the preset's session plan (mapping drives in winter, query drives in other months, like the paper's
//! Table 4), routes on the path network, the 100 Hz ground-truth trajectory, odometry with realistic errors, and
//! the choice of scan instants.
//!
//! Poses here are REP-103 (world x east, y north, z up; body x forward, y left, z up). Conversion to NCLT axes
//! happens only in the writer. No I/O, no ray casting.

use super::rng::{Stream, stream};
use super::world::{Conditions, World, WorldPreset, days_from_civil};
use crate::geometry::{Pose, pose_from_xyz_rpy};
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

/// Role of a drive in the evaluation protocol.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Builds the map.
    Mapping,
    /// Localised against the map.
    Query,
}

/// One planned drive.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DriveSpec {
    /// Session name, `YYYY-MM-DD`.
    pub date: String,
    /// Mapping or query.
    pub role: Role,
    /// Month, day and per-drive variant.
    pub conditions: Conditions,
    /// Node indices visited, in order.
    pub route: Vec<usize>,
    /// Route length along the network, metres (before corner rounding).
    pub route_length_m: f64,
    /// Start time, µs since the Unix epoch.
    pub start_utime: i64,
    /// Mean speed, m/s.
    pub speed: f64,
}

/// Odometry error parameters of one drive.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OdometryErrors {
    /// Relative distance error (wheel radius).
    pub scale: f64,
    /// Constant yaw-rate bias, rad/s.
    pub yaw_bias: f64,
    /// Yaw random walk, rad per √s.
    pub yaw_walk: f64,
}

/// A sampled drive: 100 Hz ground truth and odometry, plus the indices of the ticks that carry a scan.
#[derive(Debug, Clone)]
pub struct DriveSamples {
    /// Tick times, µs since the epoch (10 ms apart).
    pub utimes: Vec<i64>,
    /// Ground-truth body poses in the world (REP-103).
    pub gt: Vec<Pose>,
    /// Odometry body poses in the odometry frame (REP-103), starting at identity.
    pub odom: Vec<Pose>,
    /// Distance travelled at each tick, metres.
    pub travelled: Vec<f64>,
    /// Ticks at which a scan is taken.
    pub scan_ticks: Vec<usize>,
    /// Odometry error parameters used.
    pub errors: OdometryErrors,
}

/// Body origin height above the ground (wheel axle), metres.
pub const AXLE_HEIGHT: f64 = 0.3;

struct PlanEntry {
    date: (i32, u32, u32),
    role: Role,
    length: f64,
}

fn plan_entries(preset: WorldPreset) -> Vec<PlanEntry> {
    use Role::*;
    type Dated = ((i32, u32, u32), Role);
    let (len, dates): (f64, &[Dated]) = match preset {
        WorldPreset::Tiny => (
            160.0,
            &[
                ((2025, 1, 15), Mapping),
                ((2025, 2, 4), Mapping),
                ((2025, 2, 19), Mapping),
                ((2025, 6, 15), Query),
                // Appended last so the first four drives are unchanged: a second query month for the quick demo.
                ((2025, 10, 28), Query),
            ],
        ),
        WorldPreset::Demo => (
            1100.0,
            &[
                ((2025, 1, 15), Mapping),
                ((2025, 2, 4), Mapping),
                ((2025, 2, 19), Mapping),
                ((2025, 4, 29), Query),
                ((2025, 6, 15), Query),
                ((2025, 10, 28), Query),
            ],
        ),
        WorldPreset::Campus => (
            5000.0,
            &[
                ((2025, 1, 8), Mapping),
                ((2025, 1, 15), Mapping),
                ((2025, 2, 4), Mapping),
                ((2025, 2, 19), Mapping),
                ((2025, 4, 29), Query),
                ((2025, 6, 15), Query),
                ((2025, 8, 20), Query),
                ((2025, 10, 28), Query),
            ],
        ),
    };
    dates
        .iter()
        .map(|&(date, role)| PlanEntry {
            date,
            role,
            length: len,
        })
        .collect()
}

fn neighbours(world: &World, v: usize) -> Vec<usize> {
    world
        .edges
        .iter()
        .filter_map(|&(a, b)| {
            if a == v {
                Some(b)
            } else if b == v {
                Some(a)
            } else {
                None
            }
        })
        .collect()
}

fn dist(world: &World, a: usize, b: usize) -> f64 {
    let (p, q) = (world.nodes[a].xy, world.nodes[b].xy);
    (p[0] - q[0]).hypot(p[1] - q[1])
}

/// Extends `route` by a random walk (no U-turns, preferring unvisited edges) until it is `length` long.
fn walk(world: &World, route: &mut Vec<usize>, length: f64, rng: &mut impl Rng) {
    let mut visits: Vec<u32> = vec![0; world.edges.len()];
    let edge_id = |a: usize, b: usize| world.edges.binary_search(&(a.min(b), a.max(b))).ok();
    for w in route.windows(2) {
        if let Some(e) = edge_id(w[0], w[1]) {
            visits[e] += 1;
        }
    }
    let mut len: f64 = route.windows(2).map(|w| dist(world, w[0], w[1])).sum();
    while len < length {
        let cur = route[route.len() - 1];
        let prev = (route.len() >= 2).then(|| route[route.len() - 2]);
        let mut options: Vec<usize> = neighbours(world, cur)
            .into_iter()
            .filter(|&n| Some(n) != prev)
            .collect();
        if options.is_empty() {
            options = neighbours(world, cur);
        }
        let weights: Vec<f64> = options
            .iter()
            .map(|&n| 1.0 / (1.0 + 3.0 * edge_id(cur, n).map_or(0, |e| visits[e]) as f64))
            .collect();
        let total: f64 = weights.iter().sum();
        let mut u = rng.random_range(0.0..total);
        let mut pick = options[options.len() - 1];
        for (o, wt) in options.iter().zip(&weights) {
            if u < *wt {
                pick = *o;
                break;
            }
            u -= wt;
        }
        if let Some(e) = edge_id(cur, pick) {
            visits[e] += 1;
        }
        len += dist(world, cur, pick);
        route.push(pick);
    }
}

/// True when the route drives along an edge covered by a hall.
fn passes_hall(world: &World, route: &[usize]) -> bool {
    route.windows(2).any(|w| {
        let e = (w[0].min(w[1]), w[0].max(w[1]));
        world.halls.iter().any(|h| world.edges[h.edge] == e)
    })
}

/// The preset's drive plan for `world`: dates, roles, routes, speeds. Query drives begin by retracing part of a
/// mapping drive backwards (opposite direction, overlap), then wander. If no earlier mapping drive passed under
/// a hall, the last mapping drive starts through one, so every map has an indoor segment.
pub fn plan_drives(world: &World) -> Vec<DriveSpec> {
    let entries = plan_entries(world.preset);
    let mut out: Vec<DriveSpec> = Vec::new();
    for (k, e) in entries.iter().enumerate() {
        let mut rng = stream(world.seed, Stream::Route, k as u64);
        let mut route = Vec::new();
        let mappings: Vec<&DriveSpec> = out.iter().filter(|d| d.role == Role::Mapping).collect();
        let last_mapping = entries[k + 1..].iter().all(|n| n.role != Role::Mapping);
        let indoor_so_far = mappings.iter().any(|m| passes_hall(world, &m.route));
        if e.role == Role::Mapping && last_mapping && !indoor_so_far && !world.halls.is_empty() {
            // guarantee that the map covers an indoor segment: start the last mapping drive through a hall
            let (a, b) = world.edges[world.halls[0].edge];
            route.extend([a, b]);
        } else if e.role == Role::Query && !mappings.is_empty() {
            let m = mappings[rng.random_range(0..mappings.len())];
            let take = (m.route.len() * 2 / 5).max(2);
            route.extend(m.route[..take].iter().rev());
        } else {
            route.push(rng.random_range(0..world.nodes.len()));
        }
        walk(world, &mut route, e.length, &mut rng);
        let (y, mo, d) = e.date;
        let day = days_from_civil(y, mo, d);
        let hour = rng.random_range(9..16) as i64;
        let start_utime = (day as i64 * 86_400 + hour * 3600 + rng.random_range(0..3600))
            * 1_000_000
            + rng.random_range(0..1_000_000);
        let route_length_m = route.windows(2).map(|w| dist(world, w[0], w[1])).sum();
        out.push(DriveSpec {
            date: format!("{y:04}-{mo:02}-{d:02}"),
            role: e.role,
            conditions: Conditions {
                month: mo as u8,
                day,
                variant: k as u64 + 1,
            },
            route,
            route_length_m,
            start_utime,
            speed: rng.random_range(1.05..1.4),
        });
    }
    out
}

/// A planar polyline with rounded corners, parameterised by arc length.
#[derive(Debug, Clone)]
pub struct Path2 {
    pts: Vec<[f64; 2]>,
    cum: Vec<f64>,
}

impl Path2 {
    /// Rounds the corners of the waypoint polyline with quadratic Bézier arcs (cut ≤ 5 m).
    pub fn rounded(way: &[[f64; 2]]) -> Path2 {
        let mut pts = vec![way[0]];
        for k in 1..way.len().saturating_sub(1) {
            let (a, p, b) = (way[k - 1], way[k], way[k + 1]);
            let (l1, l2) = (
                (p[0] - a[0]).hypot(p[1] - a[1]),
                (b[0] - p[0]).hypot(b[1] - p[1]),
            );
            let r = 5.0f64.min(0.45 * l1).min(0.45 * l2);
            let u1 = [(p[0] - a[0]) / l1, (p[1] - a[1]) / l1];
            let u2 = [(b[0] - p[0]) / l2, (b[1] - p[1]) / l2];
            let s = [p[0] - u1[0] * r, p[1] - u1[1] * r];
            let e = [p[0] + u2[0] * r, p[1] + u2[1] * r];
            for i in 0..=16 {
                let u = i as f64 / 16.0;
                let (c0, c1, c2) = ((1.0 - u) * (1.0 - u), 2.0 * u * (1.0 - u), u * u);
                pts.push([
                    c0 * s[0] + c1 * p[0] + c2 * e[0],
                    c0 * s[1] + c1 * p[1] + c2 * e[1],
                ]);
            }
        }
        pts.push(way[way.len() - 1]);
        pts.dedup_by(|a, b| (a[0] - b[0]).hypot(a[1] - b[1]) < 1e-6);
        let mut cum = vec![0.0];
        for w in pts.windows(2) {
            let l = cum[cum.len() - 1] + (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
            cum.push(l);
        }
        Path2 { pts, cum }
    }

    /// Total length, metres.
    pub fn length(&self) -> f64 {
        self.cum[self.cum.len() - 1]
    }

    /// Position at arc length `s` (clamped).
    pub fn at(&self, s: f64) -> [f64; 2] {
        let s = s.clamp(0.0, self.length());
        let i = match self.cum.binary_search_by(|c| c.total_cmp(&s)) {
            Ok(i) => i.min(self.pts.len() - 2),
            Err(i) => i.saturating_sub(1).min(self.pts.len() - 2),
        };
        let seg = (self.cum[i + 1] - self.cum[i]).max(1e-12);
        let f = ((s - self.cum[i]) / seg).clamp(0.0, 1.0);
        let (a, b) = (self.pts[i], self.pts[i + 1]);
        [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])]
    }

    /// Heading at `s` from a centred finite difference over ±0.4 m.
    pub fn heading(&self, s: f64) -> f64 {
        let (a, b) = (self.at(s - 0.4), self.at(s + 0.4));
        (b[1] - a[1]).atan2(b[0] - a[0])
    }
}

/// Ground-truth body pose at arc length `s` of `path` (on the terrain, pitched and rolled by its slope).
pub fn body_pose(world: &World, path: &Path2, s: f64) -> Pose {
    let [x, y] = path.at(s);
    let yaw = path.heading(s);
    let g = world.ground.gradient(x as f32, y as f32);
    let (sy, cy) = yaw.sin_cos();
    let slope_f = g[0] as f64 * cy + g[1] as f64 * sy;
    let slope_l = -(g[0] as f64) * sy + g[1] as f64 * cy;
    let z = world.ground.height(x as f32, y as f32) as f64 + AXLE_HEIGHT;
    pose_from_xyz_rpy(x, y, z, slope_l.atan(), -slope_f.atan(), yaw)
}

/// How scans are triggered.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum ScanTrigger {
    /// One scan every this many metres of travel.
    Spacing(f64),
    /// Scans at this rate, Hz (10 = full rate).
    Rate(f64),
}

/// Samples a drive at 100 Hz: ground truth, odometry and scan ticks.
pub fn sample_drive(
    world: &World,
    drive: &DriveSpec,
    index: usize,
    trigger: ScanTrigger,
) -> DriveSamples {
    let way: Vec<[f64; 2]> = drive.route.iter().map(|&n| world.nodes[n].xy).collect();
    let path = Path2::rounded(&way);
    let mut rng = stream(world.seed, Stream::Route, 1000 + index as u64);
    let (ph1, ph2) = (
        rng.random_range(0.0..std::f64::consts::TAU),
        rng.random_range(0.0..std::f64::consts::TAU),
    );
    let mut orng = stream(world.seed, Stream::Odometry, index as u64);
    let normal = |s: f64| Normal::new(0.0, s).map_err(|_| ()).ok();
    let draw = |r: &mut rand_chacha::ChaCha8Rng, s: f64| normal(s).map_or(0.0, |n| n.sample(r));
    let errors = OdometryErrors {
        scale: draw(&mut orng, 0.008),
        yaw_bias: draw(&mut orng, 3.0e-5),
        yaw_walk: 3.0e-4,
    };
    let dt = 0.01;
    let total = path.length();
    let mut samples = DriveSamples {
        utimes: Vec::new(),
        gt: Vec::new(),
        odom: Vec::new(),
        travelled: Vec::new(),
        scan_ticks: Vec::new(),
        errors,
    };
    let mut s = 0.0f64;
    let mut k = 0usize;
    let mut odom = Pose::identity();
    let mut next_scan = 0.0f64;
    let rate_every = match trigger {
        ScanTrigger::Rate(hz) => ((100.0 / hz).round() as usize).max(1),
        ScanTrigger::Spacing(_) => 0,
    };
    loop {
        let t = k as f64 * dt;
        let pose = body_pose(world, &path, s);
        if let Some(prev) = samples.gt.last() {
            let delta = prev.inverse() * pose;
            let tr = delta.translation.vector * (1.0 + errors.scale);
            let dyaw = errors.yaw_bias * dt + draw(&mut orng, errors.yaw_walk * dt.sqrt());
            let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), dyaw) * delta.rotation;
            odom *= Pose::from_parts(Translation3::from(tr), rot);
        }
        let is_scan = match trigger {
            ScanTrigger::Spacing(sp) => {
                if s + 1e-9 >= next_scan {
                    next_scan += sp;
                    true
                } else {
                    false
                }
            }
            ScanTrigger::Rate(_) => k.is_multiple_of(rate_every),
        };
        if is_scan {
            samples.scan_ticks.push(k);
        }
        samples.utimes.push(drive.start_utime + k as i64 * 10_000);
        samples.gt.push(pose);
        samples.odom.push(odom);
        samples.travelled.push(s);
        if s >= total {
            break;
        }
        let ramp = (t / 2.0).clamp(0.05, 1.0);
        let v = drive.speed
            + 0.12 * (std::f64::consts::TAU * t / 47.0 + ph1).sin()
            + 0.06 * (std::f64::consts::TAU * t / 13.0 + ph2).sin();
        s = (s + v * ramp * dt).min(total);
        k += 1;
    }
    samples
}

/// Odometry drift of a sampled drive, metres per km: the mean planar error of the odometry's relative motion over
/// 200 m windows (started every 50 m; motion expressed in the window's start frame), divided by 0.2 km — the
/// KITTI-style relative drift, which loops cannot hide the way an end-point error can.
pub fn drift_per_km(samples: &DriveSamples) -> f64 {
    const WINDOW: f64 = 200.0;
    let n = samples.travelled.len();
    let (mut sum, mut count) = (0.0, 0usize);
    let mut start = 0usize;
    let mut next_start_s = 0.0;
    while start < n {
        if samples.travelled[start] >= next_start_s {
            next_start_s += 50.0;
            let target = samples.travelled[start] + WINDOW;
            let Some(end) = (start..n).find(|&k| samples.travelled[k] >= target) else {
                break;
            };
            let gt = samples.gt[start].inverse() * samples.gt[end];
            let od = samples.odom[start].inverse() * samples.odom[end];
            let d = gt.translation.vector - od.translation.vector;
            sum += d.x.hypot(d.y);
            count += 1;
        }
        start += 1;
    }
    if count == 0 {
        // drive shorter than a window: end-point error over the whole drive
        let (g0, g1, o1) = (&samples.gt[0], &samples.gt[n - 1], &samples.odom[n - 1]);
        let d = (g0.inverse() * g1).translation.vector - o1.translation.vector;
        let km = samples.travelled[n - 1] / 1000.0;
        return if km > 0.0 { d.x.hypot(d.y) / km } else { 0.0 };
    }
    sum / count as f64 / (WINDOW / 1000.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plan_has_winter_mapping_and_overlapping_queries() {
        let w = World::generate(WorldPreset::Demo, 2);
        let plan = plan_drives(&w);
        assert_eq!(plan.len(), 6);
        for d in &plan {
            assert!(
                d.route_length_m >= 1100.0 && d.route_length_m < 1300.0,
                "{}",
                d.route_length_m
            );
            if d.role == Role::Mapping {
                assert!(matches!(d.conditions.month, 12 | 1 | 2 | 3));
            }
            for w2 in d.route.windows(2) {
                assert!(
                    w.edges
                        .binary_search(&(w2[0].min(w2[1]), w2[0].max(w2[1])))
                        .is_ok()
                );
            }
        }
        // every preset's map passes under a hall (an indoor segment)
        for preset in [WorldPreset::Tiny, WorldPreset::Demo] {
            let wp = World::generate(preset, 1);
            let p = plan_drives(&wp);
            assert!(
                p.iter()
                    .any(|d| d.role == Role::Mapping && passes_hall(&wp, &d.route)),
                "{preset:?}"
            );
        }
        // a query retraces a mapping route backwards
        let q = plan.iter().find(|d| d.role == Role::Query).unwrap();
        let rev = plan.iter().filter(|d| d.role == Role::Mapping).any(|m| {
            m.route
                .windows(2)
                .any(|e| q.route.windows(2).any(|f| f[0] == e[1] && f[1] == e[0]))
        });
        assert!(rev);
    }

    #[test]
    fn trajectory_speed_spacing_and_drift() {
        let w = World::generate(WorldPreset::Tiny, 4);
        let plan = plan_drives(&w);
        let s = sample_drive(&w, &plan[0], 0, ScanTrigger::Spacing(0.5));
        let secs = (s.utimes[s.utimes.len() - 1] - s.utimes[0]) as f64 / 1e6;
        let dist = s.travelled[s.travelled.len() - 1];
        let v = dist / secs;
        assert!((1.0..=1.5).contains(&v), "mean speed {v}");
        let n = s.scan_ticks.len() as f64;
        assert!((n - dist / 0.5).abs() < 3.0, "{n} scans over {dist} m");
        // consecutive GT rows are ≤ 2 cm apart, and the body stays on its path
        for w2 in s.gt.windows(2) {
            assert!((w2[1].translation.vector - w2[0].translation.vector).norm() < 0.02);
        }
        assert!(s.odom[0] == Pose::identity());
        let drift = drift_per_km(&s);
        assert!(drift > 0.05 && drift < 40.0, "drift {drift} m/km");
        let r = sample_drive(&w, &plan[0], 0, ScanTrigger::Rate(10.0));
        assert!(r.scan_ticks.windows(2).all(|p| p[1] - p[0] == 10));
    }
}
