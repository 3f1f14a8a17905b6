//! LiDAR models (Velodyne VLP-16, HDL-32E and HDL-64E, Ouster OS1-128) and scan rendering against a [`Scene`].
//!
//! A scan is one instantaneous revolution (no motion distortion, like NCLT's `velodyne_sync`) in the sensor frame
//! (REP-103: x forward, y left, z up). Noise, dropouts and leaf returns come from a counter-based hash of
//! (scan seed, ray index), so parallel and serial rendering give identical clouds. No file I/O here.

use super::rng::{approx_normal_f32, hash_words, mix64, unit_f32};
use super::world::{Hit, ObjectClass, Scene};
use crate::cloud::PointCloud;
use crate::geometry::Pose;
use nalgebra::Point3;
use parry3d::math::Vector;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// HDL-32E vertical angles by laser id 0..31, degrees (docs/formats.md §5.1).
pub const HDL32E_VERTICAL_DEG: [f32; 32] = [
    -30.67, -9.33, -29.33, -8.00, -28.00, -6.67, -26.67, -5.33, -25.33, -4.00, -24.00, -2.67,
    -22.67, -1.33, -21.33, 0.00, -20.00, 1.33, -18.67, 2.67, -17.33, 4.00, -16.00, 5.33, -14.67,
    6.67, -13.33, 8.00, -12.00, 9.33, -10.67, 10.67,
];

/// HDL-64E (S2/S3) vertical angles, degrees, top to bottom: the upper block's 32 lasers evenly from +2.0° to
/// −8.33° (≈ 1/3° apart), the lower block's 32 from −8.83° to −24.33° (0.5° apart), as the KITTI car carries it.
pub fn hdl64e_vertical_deg() -> [f32; 64] {
    let mut a = [0f32; 64];
    for (i, v) in a.iter_mut().enumerate() {
        *v = if i < 32 {
            2.0 - (2.0 + 8.33) * i as f32 / 31.0
        } else {
            -8.83 - 0.5 * (i - 32) as f32
        };
    }
    a
}

/// Which sensor to simulate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SensorKind {
    /// Velodyne VLP-16 (Puck): 16 beams 2° apart over ±15°, `azimuth_steps` firings per turn (1800 ≈ 10 Hz),
    /// 100 m, the noisiest of the four (σ 3 cm).
    Vlp16 {
        /// Firings per revolution.
        azimuth_steps: u32,
    },
    /// Velodyne HDL-32E: 32 beams, `azimuth_steps` firings per turn (2170 ≈ 10 Hz), 100 m.
    Hdl32e {
        /// Firings per revolution.
        azimuth_steps: u32,
    },
    /// Velodyne HDL-64E: 64 beams from +2° to −24.3° ([`hdl64e_vertical_deg`]), `azimuth_steps` firings per
    /// turn (2083 ≈ 10 Hz), 120 m, more dropouts than the HDL-32E (dark and wet surfaces).
    Hdl64e {
        /// Firings per revolution.
        azimuth_steps: u32,
    },
    /// Ouster OS1-128: 128 beams evenly over ±22.5°, 1024 or 2048 columns.
    Os1_128 {
        /// Columns per revolution.
        columns: u32,
    },
}

impl SensorKind {
    /// VLP-16 at 10 Hz (28.8k rays per turn).
    pub const VLP16: SensorKind = SensorKind::Vlp16 {
        azimuth_steps: 1800,
    };
    /// HDL-32E at 10 Hz (≈ 69.4k rays per turn).
    pub const HDL32E: SensorKind = SensorKind::Hdl32e {
        azimuth_steps: 2170,
    };
    /// HDL-64E at 10 Hz (≈ 133k rays per turn).
    pub const HDL64E: SensorKind = SensorKind::Hdl64e {
        azimuth_steps: 2083,
    };
    /// OS1-128 with 1024 columns.
    pub const OS1_128: SensorKind = SensorKind::Os1_128 { columns: 1024 };

    /// Parses `vlp16`, `hdl32e`, `hdl64e` or `os1-128` (optionally `os1-128:2048`).
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "vlp16" => Some(Self::VLP16),
            "hdl32e" => Some(Self::HDL32E),
            "hdl64e" => Some(Self::HDL64E),
            "os1-128" | "os1-128:1024" => Some(Self::OS1_128),
            "os1-128:2048" => Some(Self::Os1_128 { columns: 2048 }),
            _ => None,
        }
    }

    /// Short name.
    pub fn name(&self) -> String {
        match self {
            SensorKind::Vlp16 { .. } => "vlp16".into(),
            SensorKind::Hdl32e { .. } => "hdl32e".into(),
            SensorKind::Hdl64e { .. } => "hdl64e".into(),
            SensorKind::Os1_128 { columns } => format!("os1-128:{columns}"),
        }
    }
}

/// A sensor model: beam table, range limits and noise.
#[derive(Debug, Clone, PartialEq)]
pub struct Lidar {
    /// The kind it was made from.
    pub kind: SensorKind,
    /// Elevation of each beam (index = ring / laser id), radians.
    pub elevations: Vec<f32>,
    /// Columns (azimuth steps) per revolution.
    pub columns: u32,
    /// Minimum range, metres.
    pub min_range: f32,
    /// Maximum range, metres.
    pub max_range: f32,
    /// Gaussian range noise σ, metres.
    pub range_sigma: f32,
    /// Extra random dropout probability on every return.
    pub dropout: f32,
}

impl Lidar {
    /// The model of `kind`.
    pub fn new(kind: SensorKind) -> Self {
        match kind {
            SensorKind::Vlp16 { azimuth_steps } => Lidar {
                kind,
                elevations: (0..16)
                    .map(|i| (-15.0 + 2.0 * i as f32).to_radians())
                    .collect(),
                columns: azimuth_steps,
                min_range: 0.5,
                max_range: 100.0,
                range_sigma: 0.03,
                dropout: 0.01,
            },
            SensorKind::Hdl32e { azimuth_steps } => Lidar {
                kind,
                elevations: HDL32E_VERTICAL_DEG.iter().map(|d| d.to_radians()).collect(),
                columns: azimuth_steps,
                min_range: 0.5,
                max_range: 100.0,
                range_sigma: 0.02,
                dropout: 0.01,
            },
            SensorKind::Hdl64e { azimuth_steps } => Lidar {
                kind,
                elevations: hdl64e_vertical_deg()
                    .iter()
                    .map(|d| d.to_radians())
                    .collect(),
                columns: azimuth_steps,
                min_range: 0.9,
                max_range: 120.0,
                range_sigma: 0.02,
                dropout: 0.03,
            },
            SensorKind::Os1_128 { columns } => Lidar {
                kind,
                elevations: (0..128)
                    .map(|i| (22.5 - 45.0 * i as f32 / 127.0).to_radians())
                    .collect(),
                columns,
                min_range: 0.8,
                max_range: 100.0,
                range_sigma: 0.015,
                dropout: 0.01,
            },
        }
    }

    /// Rays per revolution.
    pub fn rays_per_scan(&self) -> usize {
        self.columns as usize * self.elevations.len()
    }

    /// Renders one column (fixed azimuth) into `out`.
    fn column(
        &self,
        scene: &Scene,
        pose: &Pose,
        col: u32,
        scan_seed: u64,
        out: &mut Vec<(Point3<f32>, f32, u16)>,
    ) {
        let az = std::f32::consts::TAU * col as f32 / self.columns as f32;
        let (sa, ca) = az.sin_cos();
        let rot = pose.rotation.to_rotation_matrix();
        let m = rot.matrix();
        let o = pose.translation.vector;
        let origin = Vector::new(o.x as f32, o.y as f32, o.z as f32);
        for (ring, &el) in self.elevations.iter().enumerate() {
            let (se, ce) = el.sin_cos();
            let ls = [ca * ce, sa * ce, se];
            let w = |r: usize| {
                (m[(r, 0)] * ls[0] as f64 + m[(r, 1)] * ls[1] as f64 + m[(r, 2)] * ls[2] as f64)
                    as f32
            };
            let dir = Vector::new(w(0), w(1), w(2));
            let key = hash_words(&[scan_seed, col as u64, ring as u64]);
            let Some(hit) = scene.cast(origin, dir, self.max_range, key) else {
                continue;
            };
            if let Some(p) = self.finish(hit, key) {
                out.push((
                    Point3::new(ls[0] * p.0, ls[1] * p.0, ls[2] * p.0),
                    p.1,
                    ring as u16,
                ));
            }
        }
    }

    /// Noise, dropout and intensity for a hit: `(range, intensity)` or `None` when lost.
    fn finish(&self, hit: Hit, key: u64) -> Option<(f32, f32)> {
        let h = hash_words(&[key, 0xD20F]);
        let range_factor = (hit.t / self.max_range).powi(2);
        let drop = self.dropout + hit.material.dropout() + 0.25 * range_factor;
        if unit_f32(h) < drop {
            return None;
        }
        let r = hit.t + self.range_sigma * approx_normal_f32(mix64(h));
        if r < self.min_range || r > self.max_range {
            return None;
        }
        let base = hit.material.intensity();
        let inten = base
            * (1.0 - 0.35 * range_factor)
            * (1.0 + 0.15 * approx_normal_f32(mix64(h ^ 0x5EED)));
        Some((r, inten.clamp(0.0, 255.0).round()))
    }

    /// Renders a scan serially (used inside parallel loops over scans).
    pub fn scan_serial(&self, scene: &Scene, sensor_pose: &Pose, scan_seed: u64) -> PointCloud {
        let mut pts = Vec::with_capacity(self.rays_per_scan() / 2);
        for col in 0..self.columns {
            self.column(scene, sensor_pose, col, scan_seed, &mut pts);
        }
        to_cloud(pts)
    }

    /// Renders a scan with rayon over columns; identical to [`Lidar::scan_serial`].
    pub fn scan(&self, scene: &Scene, sensor_pose: &Pose, scan_seed: u64) -> PointCloud {
        let cols: Vec<Vec<(Point3<f32>, f32, u16)>> = (0..self.columns)
            .into_par_iter()
            .map(|col| {
                let mut v = Vec::with_capacity(self.elevations.len());
                self.column(scene, sensor_pose, col, scan_seed, &mut v);
                v
            })
            .collect();
        to_cloud(cols.into_iter().flatten().collect())
    }

    /// Classifies every ray of a scan (for statistics): `(hit class or None for ground, range)`.
    pub fn classify(
        &self,
        scene: &Scene,
        sensor_pose: &Pose,
        scan_seed: u64,
    ) -> Vec<(Option<ObjectClass>, f32)> {
        let o = sensor_pose.translation.vector;
        let origin = Vector::new(o.x as f32, o.y as f32, o.z as f32);
        let m = sensor_pose.rotation.to_rotation_matrix();
        (0..self.columns)
            .into_par_iter()
            .flat_map_iter(|col| {
                let az = std::f32::consts::TAU * col as f32 / self.columns as f32;
                self.elevations
                    .iter()
                    .enumerate()
                    .filter_map(move |(ring, &el)| {
                        let ls = nalgebra::Vector3::new(
                            (az.cos() * el.cos()) as f64,
                            (az.sin() * el.cos()) as f64,
                            el.sin() as f64,
                        );
                        let w = m * ls;
                        let dir = Vector::new(w.x as f32, w.y as f32, w.z as f32);
                        let key = hash_words(&[scan_seed, col as u64, ring as u64]);
                        let hit = scene.cast(origin, dir, self.max_range, key)?;
                        self.finish(hit, key).map(|(r, _)| (hit.class, r))
                    })
            })
            .collect()
    }
}

fn to_cloud(pts: Vec<(Point3<f32>, f32, u16)>) -> PointCloud {
    let mut cloud = PointCloud {
        points: Vec::with_capacity(pts.len()),
        intensity: Some(Vec::with_capacity(pts.len())),
        ring: Some(Vec::with_capacity(pts.len())),
    };
    for (p, i, r) in pts {
        cloud.points.push(p);
        if let Some(v) = cloud.intensity.as_mut() {
            v.push(i);
        }
        if let Some(v) = cloud.ring.as_mut() {
            v.push(r);
        }
    }
    cloud
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::world::{Conditions, World, WorldPreset};

    #[test]
    fn beam_tables() {
        let h = Lidar::new(SensorKind::HDL32E);
        assert_eq!(h.rays_per_scan(), 69_440);
        let o = Lidar::new(SensorKind::OS1_128);
        assert_eq!(o.elevations.len(), 128);
        assert!((o.elevations[0].to_degrees() - 22.5).abs() < 1e-4);
        assert!((o.elevations[127].to_degrees() + 22.5).abs() < 1e-4);
        assert_eq!(
            SensorKind::parse("os1-128:2048"),
            Some(SensorKind::Os1_128 { columns: 2048 })
        );
        assert_eq!(SensorKind::parse("vlp32"), None);
        let p = Lidar::new(SensorKind::parse("vlp16").unwrap());
        assert_eq!(p.rays_per_scan(), 16 * 1800);
        let deg: Vec<f32> = p.elevations.iter().map(|e| e.to_degrees()).collect();
        assert!((deg[0] + 15.0).abs() < 1e-4 && (deg[15] - 15.0).abs() < 1e-4);
        assert!(deg.windows(2).all(|w| (w[1] - w[0] - 2.0).abs() < 1e-4));
        assert_eq!(SensorKind::VLP16.name(), "vlp16");
        let v = Lidar::new(SensorKind::HDL64E);
        assert_eq!(v.elevations.len(), 64);
        assert_eq!(v.rays_per_scan(), 64 * 2083);
        let deg: Vec<f32> = v.elevations.iter().map(|e| e.to_degrees()).collect();
        assert!((deg[0] - 2.0).abs() < 1e-4 && (deg[31] + 8.33).abs() < 1e-4);
        assert!((deg[32] + 8.83).abs() < 1e-4 && (deg[63] + 24.33).abs() < 1e-4);
        assert!(deg.windows(2).all(|w| w[1] < w[0]), "top to bottom");
        assert_eq!(SensorKind::parse("hdl64e"), Some(SensorKind::HDL64E));
        assert_eq!(SensorKind::HDL64E.name(), "hdl64e");
    }

    #[test]
    fn parallel_equals_serial_and_ground_is_below() {
        let w = World::generate(WorldPreset::Tiny, 5);
        let scene = w.scene(&Conditions::for_month(7));
        let lidar = Lidar::new(SensorKind::Hdl32e { azimuth_steps: 360 });
        let [x, y] = w.nodes[4].xy;
        let z = w.ground.height(x as f32, y as f32) as f64 + 1.2;
        let pose = crate::geometry::pose_from_xyz_rpy(x, y, z, 0.0, 0.0, 0.3);
        let a = lidar.scan(&scene, &pose, 9);
        let b = lidar.scan_serial(&scene, &pose, 9);
        assert_eq!(a, b);
        assert!(a.len() > 5000, "{}", a.len());
        // most downward beams near the robot hit the ground ~1.2 m below
        let near: Vec<f32> = a
            .points
            .iter()
            .filter(|p| p.x.hypot(p.y) < 6.0 && p.z < 0.0)
            .map(|p| p.z)
            .collect();
        let mean = near.iter().sum::<f32>() / near.len() as f32;
        assert!((mean + 1.2).abs() < 0.25, "{mean}");
        assert!(a.ring.as_ref().unwrap().iter().all(|&r| r < 32));
    }
}
