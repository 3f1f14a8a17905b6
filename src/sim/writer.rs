//! Writes simulated sessions in the NCLT layout (docs/formats.md §1): per drive `<date>/velodyne_sync/<utime>.bin`
//! (body frame, NCLT axes), `ground_truth/groundtruth_<date>.csv`, `<date>/odometry_mu_100hz.csv`,
//! `<date>/segments.csv`, plus `world.json` and `world.png`.
//!
//! Axis convention on write: internal REP-103 → NCLT (x forward, y right, z down) with F = diag(1, −1, −1):
//! points (x, y, z) → (x, −y, −z), poses T → F·T·F. Output goes to a temporary sibling folder that is renamed
//! into place at the end, so an existing output folder is never half-overwritten. Nothing here casts rays itself
//! beyond calling the lidar model.

use super::drives::{DriveSamples, Role, drift_per_km, plan_drives, sample_drive};
use super::lidar::Lidar;
use super::preview::draw_world;
use super::rng::hash_words;
use super::world::{World, WorldPreset};
use super::{SimError, SimOptions};
use crate::cloud::PointCloud;
use crate::cloud::nclt::{encode_coord, write_velodyne_sync};
use crate::geometry::{Pose, xyz_rpy_from_pose};
use nalgebra::{Matrix3, Point3, Rotation3, UnitQuaternion};
use rayon::prelude::*;
use serde::Serialize;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Per-drive figures of a run.
#[derive(Debug, Clone, Serialize)]
pub struct DriveSummary {
    /// Session name.
    pub date: String,
    /// Mapping or query.
    pub role: Role,
    /// Month.
    pub month: u8,
    /// Distance driven, metres.
    pub length_m: f64,
    /// Duration, seconds.
    pub duration_s: f64,
    /// Number of scans written.
    pub scans: usize,
    /// Scans flagged indoor.
    pub indoor_scans: usize,
    /// Mean points per scan.
    pub mean_points: f64,
    /// Odometry end-point drift, metres per km.
    pub drift_m_per_km: f64,
}

/// What a run produced.
#[derive(Debug, Clone, Serialize)]
pub struct SimSummary {
    /// Output folder.
    pub out: PathBuf,
    /// Preset.
    pub preset: WorldPreset,
    /// Seed.
    pub seed: u64,
    /// One entry per drive.
    pub drives: Vec<DriveSummary>,
}

/// Converts a REP-103 pose (world ENU-like / body FLU) to NCLT axes: F·T·F with F = diag(1, −1, −1).
pub fn nclt_from_rep103_pose(t: &Pose) -> Pose {
    let f = Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, -1.0, -1.0));
    let r = f * t.rotation.to_rotation_matrix().matrix() * f;
    let v = t.translation.vector;
    Pose::from_parts(
        nalgebra::Translation3::new(v.x, -v.y, -v.z),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
    )
}

fn pose_row(out: &mut String, utime: i64, pose: &Pose) {
    let [x, y, z, r, p, h] = xyz_rpy_from_pose(&nclt_from_rep103_pose(pose));
    let _ = writeln!(out, "{utime},{x:.6},{y:.6},{z:.6},{r:.9},{p:.9},{h:.9}");
}

/// Body-frame NCLT-axis cloud from a sensor-frame REP-103 scan; drops points the u16 format cannot hold.
fn to_nclt_body(cloud: &PointCloud, mount: &Pose) -> PointCloud {
    let body = cloud.transformed(mount);
    let flipped: Vec<Point3<f32>> = body
        .points
        .iter()
        .map(|p| Point3::new(p.x, -p.y, -p.z))
        .collect();
    let flipped = PointCloud {
        points: flipped,
        intensity: body.intensity,
        ring: body.ring,
    };
    flipped.filter(|_, p| p.iter().all(|&v| encode_coord(v as f64).is_some()))
}

fn write_text(path: &Path, text: &str) -> Result<(), SimError> {
    std::fs::write(path, text).map_err(|e| SimError::io(path, e))
}

fn mkdir(path: &Path) -> Result<(), SimError> {
    std::fs::create_dir_all(path).map_err(|e| SimError::io(path, e))
}

#[derive(Serialize)]
struct WorldJson<'a> {
    generator: &'static str,
    preset: WorldPreset,
    seed: u64,
    sensor: String,
    scan_spacing_m: Option<f64>,
    scan_rate_hz: Option<f64>,
    mount_xyz_rpy_rep103: [f64; 6],
    frames: &'static str,
    bounds: [f64; 4],
    nodes: Vec<[f64; 2]>,
    edges: &'a [(usize, usize)],
    halls: &'a [super::world::Hall],
    district_primitives: &'a [usize],
    primitive_counts: Vec<(String, usize)>,
    drives: Vec<DriveJson<'a>>,
}

#[derive(Serialize)]
struct DriveJson<'a> {
    #[serde(flatten)]
    spec: &'a super::drives::DriveSpec,
    odometry_errors: super::drives::OdometryErrors,
    scans: usize,
    length_m: f64,
}

/// Generates every drive of `preset` from `seed` into `out` (see the module header for the layout).
pub fn generate(
    preset: WorldPreset,
    seed: u64,
    opts: &SimOptions,
    out: &Path,
) -> Result<SimSummary, SimError> {
    let trigger = opts.validate()?;
    let non_empty = out.exists()
        && (!out.is_dir()
            || std::fs::read_dir(out)
                .map_err(|e| SimError::io(out, e))?
                .next()
                .is_some());
    if non_empty && !opts.replace {
        return Err(SimError::OutputExists(out.to_path_buf()));
    }
    let name = out.file_name().ok_or_else(|| SimError::InvalidOption {
        name: "out",
        reason: format!("{} has no folder name", out.display()),
    })?;
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    // A missing parent is created (as `mkdir -p` would); one that cannot be (a file in the way, no permission)
    // is the error.
    if !parent.is_dir() {
        std::fs::create_dir_all(&parent).map_err(|e| SimError::io(&parent, e))?;
    }
    let tmp = parent.join(format!(
        ".{}.partial-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| SimError::io(&tmp, e))?;
    }
    std::fs::create_dir(&tmp).map_err(|e| SimError::io(&tmp, e))?;
    let result = write_all(preset, seed, opts, trigger, &tmp);
    let mut summary = match result {
        Ok(s) => s,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
    };
    // swap into place
    if out.exists() {
        let old = parent.join(format!(
            ".{}.old-{}",
            name.to_string_lossy(),
            std::process::id()
        ));
        std::fs::rename(out, &old).map_err(|e| SimError::io(out, e))?;
        std::fs::rename(&tmp, out).map_err(|e| SimError::io(out, e))?;
        let _ = std::fs::remove_dir_all(&old);
    } else {
        std::fs::rename(&tmp, out).map_err(|e| SimError::io(out, e))?;
    }
    summary.out = out.to_path_buf();
    Ok(summary)
}

fn write_all(
    preset: WorldPreset,
    seed: u64,
    opts: &SimOptions,
    trigger: super::ScanTrigger,
    dir: &Path,
) -> Result<SimSummary, SimError> {
    let world = World::generate(preset, seed);
    let mut plan = plan_drives(&world);
    if let Some(n) = opts.max_drives {
        plan.truncate(n.max(1));
    }
    let lidar = Lidar::new(opts.sensor);
    let gt_dir = dir.join("ground_truth");
    mkdir(&gt_dir)?;
    let mut summaries = Vec::new();
    let mut drives_json = Vec::new();
    let mut all_samples: Vec<DriveSamples> = Vec::new();
    for (k, drive) in plan.iter().enumerate() {
        let samples = sample_drive(&world, drive, k, trigger);
        let sdir = dir.join(&drive.date);
        let vdir = sdir.join("velodyne_sync");
        mkdir(&vdir)?;
        let mut gt = String::with_capacity(samples.gt.len() * 90);
        let mut od = String::with_capacity(samples.gt.len() * 90);
        for ((u, g), o) in samples.utimes.iter().zip(&samples.gt).zip(&samples.odom) {
            pose_row(&mut gt, *u, g);
            pose_row(&mut od, *u, o);
        }
        write_text(&gt_dir.join(format!("groundtruth_{}.csv", drive.date)), &gt)?;
        write_text(&sdir.join("odometry_mu_100hz.csv"), &od)?;
        let mut seg = String::new();
        let mut indoor_scans = 0;
        for &tick in &samples.scan_ticks {
            let p = samples.gt[tick].translation.vector;
            let indoor = world.halls.iter().any(|h| h.contains(p.x, p.y));
            indoor_scans += indoor as usize;
            let _ = writeln!(seg, "{},{}", samples.utimes[tick], indoor as u8);
        }
        write_text(&sdir.join("segments.csv"), &seg)?;
        let scene = world.scene(&drive.conditions);
        let counts: Vec<Result<usize, SimError>> = samples
            .scan_ticks
            .par_iter()
            .enumerate()
            .map(|(i, &tick)| {
                let sensor = samples.gt[tick] * opts.mount;
                let key = hash_words(&[seed, k as u64, i as u64]);
                let cloud = lidar.scan_serial(&scene, &sensor, key);
                let body = to_nclt_body(&cloud, &opts.mount);
                let path = vdir.join(format!("{}.bin", samples.utimes[tick]));
                write_velodyne_sync(&path, &body)?;
                Ok(body.len())
            })
            .collect();
        let mut total_pts = 0usize;
        for c in counts {
            total_pts += c?;
        }
        let n = samples.scan_ticks.len();
        let length_m = samples.travelled.last().copied().unwrap_or(0.0);
        summaries.push(DriveSummary {
            date: drive.date.clone(),
            role: drive.role,
            month: drive.conditions.month,
            length_m,
            duration_s: (samples.utimes.len().saturating_sub(1)) as f64 * 0.01,
            scans: n,
            indoor_scans,
            mean_points: total_pts as f64 / n.max(1) as f64,
            drift_m_per_km: drift_per_km(&samples),
        });
        all_samples.push(samples);
        tracing::info!(date = %drive.date, scans = n, "drive written");
    }
    for (k, drive) in plan.iter().enumerate() {
        drives_json.push(DriveJson {
            spec: drive,
            odometry_errors: all_samples[k].errors,
            scans: summaries[k].scans,
            length_m: summaries[k].length_m,
        });
    }
    let mut counts: std::collections::BTreeMap<String, usize> = std::collections::BTreeMap::new();
    for p in &world.primitives {
        *counts.entry(format!("{:?}", p.class)).or_default() += 1;
    }
    *counts.entry("SpotsForPerDriveObjects".into()).or_default() += world.spots.len();
    let json = WorldJson {
        generator: "mcl-dlf sim 1",
        preset,
        seed,
        sensor: opts.sensor.name(),
        scan_spacing_m: opts.scan_rate.is_none().then_some(opts.scan_spacing),
        scan_rate_hz: opts.scan_rate,
        mount_xyz_rpy_rep103: xyz_rpy_from_pose(&opts.mount),
        frames: "files use NCLT axes (world x north-ish, y east-ish, z down; body x forward, y right, z down); \
                 the simulator works in REP-103 and converts with F = diag(1,-1,-1)",
        bounds: world.bounds,
        nodes: world.nodes.iter().map(|n| n.xy).collect(),
        edges: &world.edges,
        halls: &world.halls,
        district_primitives: &world.district,
        primitive_counts: counts.into_iter().collect(),
        drives: drives_json,
    };
    let jpath = dir.join("world.json");
    let text = serde_json::to_string_pretty(&json).map_err(|e| SimError::Encode {
        path: jpath.clone(),
        reason: e.to_string(),
    })?;
    write_text(&jpath, &text)?;
    let tracks: Vec<super::preview::Track> = all_samples
        .iter()
        .zip(plan.iter())
        .map(|(s, d)| {
            (
                format!("{} ({:?})", d.date, d.role).to_lowercase(),
                s.gt.iter()
                    .step_by(50)
                    .map(|p| [p.translation.vector.x, p.translation.vector.y])
                    .collect(),
            )
        })
        .collect();
    draw_world(&world, &tracks, &dir.join("world.png"))?;
    Ok(SimSummary {
        out: dir.to_path_buf(),
        preset,
        seed,
        drives: summaries,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose_from_xyz_rpy;

    #[test]
    fn flip_is_an_involution_and_maps_points() {
        let t = pose_from_xyz_rpy(1.0, 2.0, 3.0, 0.1, -0.2, 0.7);
        let f = nclt_from_rep103_pose(&t);
        let back = nclt_from_rep103_pose(&f);
        assert!((back.to_homogeneous() - t.to_homogeneous()).norm() < 1e-12);
        let p = Point3::new(0.5, -1.5, 2.0);
        let q = t * p;
        let fp = Point3::new(p.x, -p.y, -p.z);
        let fq = f * fp;
        assert!((fq - Point3::new(q.x, -q.y, -q.z)).norm() < 1e-12);
        // heading flips sign
        let [_, _, _, _, _, h] = xyz_rpy_from_pose(&f);
        assert!((h + 0.7).abs() < 1e-9);
    }
}
