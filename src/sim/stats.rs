//! Realism figures and a scans-per-second benchmark over scans rendered at the poses of a drive: points per scan,
//! fraction within 50 m, ground fraction, foliage points per month. Used by `mcl-dlf simulate --stats/--bench`
//! and docs/SIMULATOR.md. Measures only; writes nothing.

use super::SimOptions;
use super::drives::{ScanTrigger, plan_drives, sample_drive};
use super::lidar::Lidar;
use super::rng::hash_words;
use super::world::{Conditions, ObjectClass, World};
use crate::geometry::Pose;
use serde::Serialize;
use std::time::Instant;

/// Figures for one month at a fixed set of poses.
#[derive(Debug, Clone, Serialize)]
pub struct MonthFigures {
    /// Month 1–12.
    pub month: u8,
    /// Mean returns per scan.
    pub points_per_scan: f64,
    /// Fraction of returns within 50 m.
    pub within_50m: f64,
    /// Fraction of returns from the ground (terrain and snow cover).
    pub ground_fraction: f64,
    /// Mean returns per scan from tree crowns (deciduous and evergreen).
    pub foliage_points_per_scan: f64,
    /// Mean returns per scan from per-drive objects (cars, pedestrians, bicycles).
    pub parked_points_per_scan: f64,
    /// Mean returns per scan from buildings and halls.
    pub building_points_per_scan: f64,
}

/// Sensor poses (world, REP-103) of `count` scans evenly spread along the world's first planned drive.
pub fn sample_poses(world: &World, opts: &SimOptions, count: usize) -> Vec<Pose> {
    let plan = plan_drives(world);
    let s = sample_drive(world, &plan[0], 0, ScanTrigger::Spacing(1.0));
    let n = s.scan_ticks.len().max(1);
    (0..count.max(1))
        .map(|i| s.gt[s.scan_ticks[(i * n / count.max(1)).min(n - 1)]] * opts.mount)
        .collect()
}

/// Renders the poses under each month (variant = month) and counts returns by class.
pub fn month_figures(
    world: &World,
    lidar: &Lidar,
    poses: &[Pose],
    months: &[u8],
) -> Vec<MonthFigures> {
    months
        .iter()
        .map(|&m| {
            let mut cond = Conditions::for_month(m);
            cond.variant = m as u64;
            let scene = world.scene(&cond);
            let (mut n, mut near, mut ground, mut foliage, mut parked, mut building) =
                (0usize, 0, 0, 0, 0, 0);
            for (i, p) in poses.iter().enumerate() {
                for (class, r) in lidar.classify(&scene, p, hash_words(&[m as u64, i as u64])) {
                    n += 1;
                    near += (r <= 50.0) as usize;
                    match class {
                        None => ground += 1,
                        Some(ObjectClass::Crown | ObjectClass::Evergreen) => foliage += 1,
                        Some(ObjectClass::Car | ObjectClass::Pedestrian | ObjectClass::Bicycle) => {
                            parked += 1
                        }
                        Some(ObjectClass::Building | ObjectClass::Hall) => building += 1,
                        _ => {}
                    }
                }
            }
            let k = poses.len().max(1) as f64;
            MonthFigures {
                month: m,
                points_per_scan: n as f64 / k,
                within_50m: near as f64 / n.max(1) as f64,
                ground_fraction: ground as f64 / n.max(1) as f64,
                foliage_points_per_scan: foliage as f64 / k,
                parked_points_per_scan: parked as f64 / k,
                building_points_per_scan: building as f64 / k,
            }
        })
        .collect()
}

/// Benchmark result.
#[derive(Debug, Clone, Serialize)]
pub struct Bench {
    /// Scans rendered.
    pub scans: usize,
    /// Rayon threads used.
    pub threads: usize,
    /// Wall time, seconds.
    pub seconds: f64,
    /// Scans per second.
    pub scans_per_s: f64,
    /// Rays per second.
    pub rays_per_s: f64,
    /// Mean points per scan.
    pub points_per_scan: f64,
}

/// Renders the poses in parallel (one scan per task, as `generate` does) and times it.
pub fn bench(world: &World, lidar: &Lidar, poses: &[Pose], month: u8) -> Bench {
    use rayon::prelude::*;
    let scene = world.scene(&Conditions::for_month(month));
    let t0 = Instant::now();
    let pts: usize = poses
        .par_iter()
        .enumerate()
        .map(|(i, p)| lidar.scan_serial(&scene, p, i as u64).len())
        .sum();
    let secs = t0.elapsed().as_secs_f64();
    Bench {
        scans: poses.len(),
        threads: rayon::current_num_threads(),
        seconds: secs,
        scans_per_s: poses.len() as f64 / secs,
        rays_per_s: (poses.len() * lidar.rays_per_scan()) as f64 / secs,
        points_per_scan: pts as f64 / poses.len().max(1) as f64,
    }
}
