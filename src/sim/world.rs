//! The procedural campus: ground, path network, buildings, halls, street furniture, trees, construction sites, and
//! the per-drive objects (parked cars, pedestrians, bicycles). A [`World`] is generated from a preset and a seed;
//! a [`Scene`] is the world under given [`Conditions`] (month, date, per-drive variant) with a parry3d BVH over its
//! solids, ready for ray casting.
//!
//! Frame: REP-103 world (x east, y north, z up), metres. This module draws no files and knows no sensor; it only
//! answers "where does this ray hit, and what material is there".

use super::rng::{Stream, hash_words, stream, unit_f32};
use parry3d::bounding_volume::Aabb;
use parry3d::math::Vector;
use parry3d::partitioning::{Bvh, BvhBuildStrategy};
use parry3d::query::{Ray, RayCast};
use parry3d::shape::{Ball, Cuboid};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Surface materials; each has a LiDAR intensity and a dropout rate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Material {
    /// Path surface.
    Asphalt,
    /// Lawn.
    Grass,
    /// Snow cover and snow piles.
    Snow,
    /// Concrete walls, slabs.
    Concrete,
    /// Brick facades.
    Brick,
    /// Windows: weak, often lost returns.
    Glass,
    /// Poles, fences, containers.
    Metal,
    /// Car bodies.
    CarPaint,
    /// Leaves (and bare branches in winter).
    Foliage,
    /// Tree trunks.
    Bark,
    /// Retro-reflective signs.
    Sign,
    /// Benches, wooden fences.
    Wood,
    /// Pedestrians' clothes.
    Fabric,
}

impl Material {
    /// Mean return intensity (NCLT-like 0–255 scale).
    pub fn intensity(self) -> f32 {
        match self {
            Material::Asphalt => 14.0,
            Material::Grass => 32.0,
            Material::Snow => 120.0,
            Material::Concrete => 60.0,
            Material::Brick => 45.0,
            Material::Glass => 8.0,
            Material::Metal => 85.0,
            Material::CarPaint => 70.0,
            Material::Foliage => 26.0,
            Material::Bark => 22.0,
            Material::Sign => 240.0,
            Material::Wood => 38.0,
            Material::Fabric => 30.0,
        }
    }

    /// Probability that a return from this material is lost.
    pub fn dropout(self) -> f32 {
        match self {
            Material::Glass => 0.5,
            Material::Asphalt => 0.04,
            _ => 0.015,
        }
    }
}

/// What an object is (for statistics, tests and the top-down picture).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub enum ObjectClass {
    /// A building block (static).
    Building,
    /// Walls and ceiling of a hall the robot drives through.
    Hall,
    /// Lamp posts.
    Pole,
    /// Sign plates.
    Sign,
    /// Fences along paths.
    Fence,
    /// Low walls.
    Wall,
    /// Benches.
    Bench,
    /// Tree trunks.
    Trunk,
    /// Deciduous tree crowns: leaf density follows the month.
    Crown,
    /// Evergreen crowns: dense all year.
    Evergreen,
    /// Parked cars (differ per drive).
    Car,
    /// Pedestrians (differ per drive).
    Pedestrian,
    /// Parked bicycles (differ per drive).
    Bicycle,
    /// Construction objects (present only in a date window).
    Construction,
    /// Snow piles along paths (winter only).
    SnowPile,
}

impl ObjectClass {
    /// True for classes that never change between drives.
    pub fn is_static(self) -> bool {
        matches!(
            self,
            ObjectClass::Building
                | ObjectClass::Hall
                | ObjectClass::Pole
                | ObjectClass::Sign
                | ObjectClass::Fence
                | ObjectClass::Wall
                | ObjectClass::Bench
                | ObjectClass::Trunk
                | ObjectClass::Evergreen
        )
    }
}

/// A solid's geometry (world frame, z up).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Solid {
    /// A box rotated by `yaw` about z.
    Box {
        /// Centre.
        center: [f32; 3],
        /// Half extents along the box's own x, y, z.
        half: [f32; 3],
        /// Rotation about z, radians.
        yaw: f32,
    },
    /// A vertical cylinder standing on `base`.
    Cylinder {
        /// Centre of the bottom disc.
        base: [f32; 3],
        /// Radius.
        radius: f32,
        /// Height.
        height: f32,
    },
    /// An axis-aligned ellipsoid.
    Ellipsoid {
        /// Centre.
        center: [f32; 3],
        /// Semi-axes along x, y, z.
        radii: [f32; 3],
    },
}

impl Solid {
    /// World-frame bounding box.
    pub fn aabb(&self) -> Aabb {
        match *self {
            Solid::Box { center, half, yaw } => {
                let (s, c) = yaw.sin_cos();
                let ex = c.abs() * half[0] + s.abs() * half[1];
                let ey = s.abs() * half[0] + c.abs() * half[1];
                let e = Vector::new(ex, ey, half[2]);
                let c = Vector::from(center);
                Aabb::new(c - e, c + e)
            }
            Solid::Cylinder {
                base,
                radius,
                height,
            } => Aabb::new(
                Vector::new(base[0] - radius, base[1] - radius, base[2]),
                Vector::new(base[0] + radius, base[1] + radius, base[2] + height),
            ),
            Solid::Ellipsoid { center, radii } => {
                let c = Vector::from(center);
                let r = Vector::from(radii);
                Aabb::new(c - r, c + r)
            }
        }
    }

    /// Footprint centre (x, y).
    pub fn center_xy(&self) -> [f32; 2] {
        match *self {
            Solid::Box { center, .. } | Solid::Ellipsoid { center, .. } => [center[0], center[1]],
            Solid::Cylinder { base, .. } => [base[0], base[1]],
        }
    }

    /// First ray parameter `t ≤ max_t` where `origin + t·dir` enters the solid.
    pub fn cast(&self, origin: Vector, dir: Vector, max_t: f32) -> Option<f32> {
        match *self {
            Solid::Box { center, half, yaw } => {
                let (s, c) = yaw.sin_cos();
                let p = origin - Vector::from(center);
                let lo = Vector::new(c * p.x + s * p.y, -s * p.x + c * p.y, p.z);
                let ld = Vector::new(c * dir.x + s * dir.y, -s * dir.x + c * dir.y, dir.z);
                Cuboid::new(Vector::from(half)).cast_local_ray(&Ray::new(lo, ld), max_t, true)
            }
            Solid::Cylinder {
                base,
                radius,
                height,
            } => cast_vertical_cylinder(origin, dir, base, radius, height, max_t),
            Solid::Ellipsoid { center, radii } => {
                let r = Vector::from(radii);
                let lo = (origin - Vector::from(center)) / r;
                let ld = dir / r;
                Ball::new(1.0).cast_local_ray(&Ray::new(lo, ld), max_t, true)
            }
        }
    }
}

/// Analytic ray / vertical-cylinder intersection (parry's cylinder goes through a generic support-map solver,
/// which is much slower for the millions of rays we cast).
fn cast_vertical_cylinder(
    o: Vector,
    d: Vector,
    base: [f32; 3],
    r: f32,
    h: f32,
    max_t: f32,
) -> Option<f32> {
    let (px, py) = (o.x - base[0], o.y - base[1]);
    let a = d.x * d.x + d.y * d.y;
    let z_at = |t: f32| o.z + t * d.z - base[2];
    let mut best: Option<f32> = None;
    if a > 1e-12 {
        let b = px * d.x + py * d.y;
        let c = px * px + py * py - r * r;
        let disc = b * b - a * c;
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / a;
            if t >= 0.0 && t <= max_t && (0.0..=h).contains(&z_at(t)) {
                best = Some(t);
            }
        }
    }
    if d.z.abs() > 1e-9 {
        for cap in [0.0, h] {
            let t = (base[2] + cap - o.z) / d.z;
            if t >= 0.0 && t <= max_t && best.is_none_or(|b| t < b) {
                let (x, y) = (px + t * d.x, py + t * d.y);
                if x * x + y * y <= r * r {
                    best = Some(t);
                }
            }
        }
    }
    best
}

/// When an object exists.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Presence {
    /// Always.
    Always,
    /// From day `from` (inclusive) until day `until` (exclusive), days since 1970-01-01.
    Dates {
        /// First day present.
        from: i32,
        /// First day absent again.
        until: i32,
    },
    /// Only while snow lies (snow depth > 0).
    Snow,
}

/// One solid object of the world.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Primitive {
    /// Geometry.
    pub solid: Solid,
    /// Surface material.
    pub material: Material,
    /// What it is.
    pub class: ObjectClass,
    /// When it exists.
    pub presence: Presence,
}

/// The conditions of one drive: month (foliage, snow), date (construction) and a variant seed (parked objects).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Conditions {
    /// Month 1–12.
    pub month: u8,
    /// Days since 1970-01-01.
    pub day: i32,
    /// Seed of the per-drive objects (cars, pedestrians, bicycles).
    pub variant: u64,
}

impl Conditions {
    /// Conditions for a month on a representative day of a fixed year (2025), variant 0.
    pub fn for_month(month: u8) -> Self {
        let m = month.clamp(1, 12);
        Self {
            month: m,
            day: days_from_civil(2025, m as u32, 15),
            variant: 0,
        }
    }

    /// Leaf density of deciduous crowns (probability that a ray crossing a crown returns from it).
    pub fn leaf_density(&self) -> f32 {
        const D: [f32; 12] = [
            0.06, 0.06, 0.08, 0.22, 0.55, 0.80, 0.85, 0.85, 0.70, 0.45, 0.15, 0.06,
        ];
        D[(self.month.clamp(1, 12) - 1) as usize]
    }

    /// Snow depth on unpaved ground, metres (0 outside winter).
    pub fn snow_depth(&self) -> f32 {
        match self.month {
            12 => 0.10,
            1 => 0.25,
            2 => 0.30,
            3 => 0.08,
            _ => 0.0,
        }
    }
}

/// Days since 1970-01-01 of a proleptic Gregorian date (H. Hinnant's algorithm).
pub fn days_from_civil(y: i32, m: u32, d: u32) -> i32 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = if y >= 0 { y } else { y - 399 } / 400;
    let yoe = y - era * 400;
    let mp = (m as i32 + 9) % 12;
    let doy = (153 * mp + 2) / 5 + d as i32 - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

/// The terrain: a smooth height field plus a raster marking paved cells (paths are cleared of snow).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Ground {
    /// Sine components `(amplitude m, kx rad/m, ky rad/m, phase rad)`.
    pub waves: Vec<[f32; 4]>,
    /// Upper bound of |∇h| (for safe ray marching).
    pub max_slope: f32,
    /// Raster origin (x, y) of cell (0, 0)'s corner.
    pub origin: [f32; 2],
    /// Raster cell size, metres.
    pub cell: f32,
    /// Raster width and height in cells.
    pub dims: [usize; 2],
    /// 1 where the ground is paved.
    #[serde(skip)]
    pub paved: Vec<u8>,
    /// Terrain heights sampled at the corners of `height_cell`-sized cells from `origin` (bilinear in between;
    /// ray casting would otherwise spend half its time in `sin`).
    #[serde(skip)]
    pub heights: Vec<f32>,
    /// Height raster cell, metres.
    pub height_cell: f32,
    /// Height raster corner counts (x, y).
    pub height_dims: [usize; 2],
}

impl Ground {
    /// Terrain height at (x, y): bilinear in the height raster, the analytic surface outside it.
    pub fn height(&self, x: f32, y: f32) -> f32 {
        let fx = (x - self.origin[0]) / self.height_cell;
        let fy = (y - self.origin[1]) / self.height_cell;
        let [nx, ny] = self.height_dims;
        if !(fx >= 0.0 && fy >= 0.0 && fx + 1.0 < nx as f32 && fy + 1.0 < ny as f32) {
            return self.analytic_height(x, y);
        }
        // non-negative, so truncation is floor
        let (i, j) = ((fx as usize) as f32, (fy as usize) as f32);
        let (u, v) = (fx - i, fy - j);
        let k = j as usize * nx + i as usize;
        let h = &self.heights;
        let (a, b, c, d) = (h[k], h[k + 1], h[k + nx], h[k + nx + 1]);
        (a + (b - a) * u) * (1.0 - v) + (c + (d - c) * u) * v
    }

    /// The smooth analytic terrain (sum of sines) the raster samples.
    pub fn analytic_height(&self, x: f32, y: f32) -> f32 {
        self.waves
            .iter()
            .map(|w| w[0] * (w[1] * x + w[2] * y + w[3]).sin())
            .sum()
    }

    /// Terrain gradient at (x, y).
    pub fn gradient(&self, x: f32, y: f32) -> [f32; 2] {
        self.waves.iter().fold([0.0, 0.0], |g, w| {
            let c = w[0] * (w[1] * x + w[2] * y + w[3]).cos();
            [g[0] + c * w[1], g[1] + c * w[2]]
        })
    }

    /// True where (x, y) lies on a paved path.
    pub fn is_paved(&self, x: f32, y: f32) -> bool {
        let i = ((x - self.origin[0]) / self.cell).floor();
        let j = ((y - self.origin[1]) / self.cell).floor();
        if i < 0.0 || j < 0.0 || i >= self.dims[0] as f32 || j >= self.dims[1] as f32 {
            return false;
        }
        self.paved[j as usize * self.dims[0] + i as usize] != 0
    }

    /// Ray / surface `z = height + lift` intersection by conservative sphere tracing.
    fn march(&self, o: Vector, d: Vector, t0: f32, max_t: f32, lift: f32) -> Option<f32> {
        let dxy = (d.x * d.x + d.y * d.y).sqrt();
        let rate = self.max_slope * dxy - d.z; // fastest possible decrease of f per unit t
        if rate <= 0.0 {
            return None;
        }
        let f = |t: f32| o.z + t * d.z - self.height(o.x + t * d.x, o.y + t * d.y) - lift;
        if -d.z > 2.0 * self.max_slope * dxy {
            // f is strictly decreasing (f' ≤ d.z + slope·|dxy| < 0): one root, Newton from the local plane.
            let mut t = t0 + f(t0) / -d.z;
            for _ in 0..8 {
                let p = o + d * t;
                let v = f(t);
                if v.abs() < 1e-3 {
                    return (t <= max_t).then_some(t);
                }
                let g = self.gradient(p.x, p.y);
                let slope = d.z - (g[0] * d.x + g[1] * d.y);
                t = (t - v / slope).max(t0);
            }
        }
        let mut t = t0;
        for _ in 0..96 {
            let v = f(t);
            if v < 2e-3 {
                return (t <= max_t).then_some(t);
            }
            if v < 0.3 {
                // close to the surface: Newton on the local slope converges in a step or two
                let p = o + d * t;
                let g = self.gradient(p.x, p.y);
                let slope = d.z - (g[0] * d.x + g[1] * d.y);
                if slope < -0.01 {
                    let tn = t - v / slope;
                    if tn <= max_t && f(tn).abs() < 2e-3 {
                        return Some(tn);
                    }
                }
            }
            t += v / rate;
            if t > max_t {
                return None;
            }
        }
        None
    }

    /// First ground hit of a ray (with snow of `snow` metres on unpaved ground), and whether it is paved.
    pub fn cast(&self, o: Vector, d: Vector, max_t: f32, snow: f32) -> Option<(f32, bool)> {
        let t = self.march(o, d, 0.0, max_t, snow)?;
        let p = o + d * t;
        let paved = self.is_paved(p.x, p.y);
        if snow > 0.0 && paved {
            let t2 = self.march(o, d, t, max_t, 0.0)?;
            return Some((t2, true));
        }
        Some((t, paved))
    }
}

/// A node of the path network.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PathNode {
    /// Position (x, y), metres.
    pub xy: [f64; 2],
}

/// A hall the robot drives through (an indoor segment).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Hall {
    /// Edge of the network it covers.
    pub edge: usize,
    /// Centre (x, y).
    pub center: [f64; 2],
    /// Direction of the corridor, radians.
    pub yaw: f64,
    /// Half length along the corridor.
    pub half_length: f64,
    /// Half width of the free corridor.
    pub half_width: f64,
}

impl Hall {
    /// True when (x, y) lies under the hall's roof.
    pub fn contains(&self, x: f64, y: f64) -> bool {
        let (s, c) = self.yaw.sin_cos();
        let (dx, dy) = (x - self.center[0], y - self.center[1]);
        let u = c * dx + s * dy;
        let v = -s * dx + c * dy;
        u.abs() <= self.half_length && v.abs() <= self.half_width + 0.5
    }
}

/// A parking slot / pedestrian spot along a path, filled or not per drive.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Spot {
    /// Position (x, y).
    pub xy: [f32; 2],
    /// Heading, radians.
    pub yaw: f32,
    /// What may stand there.
    pub class: ObjectClass,
}

/// World presets: size of the campus and length of the drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WorldPreset {
    /// ~100 × 100 m, drives of a few hundred metres: for tests.
    Tiny,
    /// ~300 × 300 m, drives of ~1–1.5 km: the demo's default.
    Demo,
    /// ~800 × 800 m, drives of ~5 km: NCLT-like.
    Campus,
}

impl WorldPreset {
    /// All presets.
    pub const ALL: [WorldPreset; 3] = [WorldPreset::Tiny, WorldPreset::Demo, WorldPreset::Campus];

    /// The preset's name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            WorldPreset::Tiny => "tiny",
            WorldPreset::Demo => "demo",
            WorldPreset::Campus => "campus",
        }
    }

    /// Parses a preset name.
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.name() == name)
    }

    /// Path-network grid size (nodes per side) and spacing, metres.
    fn grid(self) -> (usize, f64) {
        match self {
            WorldPreset::Tiny => (3, 45.0),
            WorldPreset::Demo => (7, 48.0),
            WorldPreset::Campus => (16, 52.0),
        }
    }

    /// Number of halls driven through.
    fn halls(self) -> usize {
        match self {
            WorldPreset::Tiny => 1,
            WorldPreset::Demo => 3,
            WorldPreset::Campus => 8,
        }
    }

    /// Number of construction sites.
    fn construction_sites(self) -> usize {
        match self {
            WorldPreset::Tiny => 1,
            WorldPreset::Demo => 3,
            WorldPreset::Campus => 6,
        }
    }
}

/// Generated world: everything static plus the rules for what varies between drives.
#[derive(Debug, Clone)]
pub struct World {
    /// Preset it came from.
    pub preset: WorldPreset,
    /// Seed it came from.
    pub seed: u64,
    /// Bounds `[xmin, ymin, xmax, ymax]` of the path network.
    pub bounds: [f64; 4],
    /// Terrain.
    pub ground: Arc<Ground>,
    /// Path network nodes.
    pub nodes: Vec<PathNode>,
    /// Path network edges (node indices, lower first), sorted.
    pub edges: Vec<(usize, usize)>,
    /// Halls (indoor segments).
    pub halls: Vec<Hall>,
    /// Every object that is not per-drive (buildings, furniture, trees, construction, snow piles).
    pub primitives: Vec<Primitive>,
    /// Spots where per-drive objects may stand.
    pub spots: Vec<Spot>,
    /// Indices of the look-alike district's building primitives.
    pub district: Vec<usize>,
}

/// Path half width, metres.
pub const PATH_HALF_WIDTH: f64 = 1.6;

fn bx(
    center: [f32; 3],
    half: [f32; 3],
    yaw: f32,
    material: Material,
    class: ObjectClass,
) -> Primitive {
    Primitive {
        solid: Solid::Box { center, half, yaw },
        material,
        class,
        presence: Presence::Always,
    }
}

impl World {
    /// Generates the world of `preset` from `seed`.
    pub fn generate(preset: WorldPreset, seed: u64) -> World {
        let mut rng = stream(seed, Stream::World, 0);
        let (n, sp) = preset.grid();
        let half = (n - 1) as f64 * sp / 2.0;
        // --- path network: jittered grid with a few edges removed (connectivity kept)
        let mut nodes = Vec::with_capacity(n * n);
        for j in 0..n {
            for i in 0..n {
                let jx = rng.random_range(-3.0..3.0);
                let jy = rng.random_range(-3.0..3.0);
                nodes.push(PathNode {
                    xy: [i as f64 * sp - half + jx, j as f64 * sp - half + jy],
                });
            }
        }
        let mut edges = Vec::new();
        for j in 0..n {
            for i in 0..n {
                let a = j * n + i;
                if i + 1 < n {
                    edges.push((a, a + 1));
                }
                if j + 1 < n {
                    edges.push((a, a + n));
                }
            }
        }
        let drop_count = edges.len() / 8;
        for _ in 0..drop_count {
            let k = rng.random_range(0..edges.len());
            let e = edges.remove(k);
            let deg = |v: usize, es: &[(usize, usize)]| {
                es.iter().filter(|&&(a, b)| a == v || b == v).count()
            };
            if deg(e.0, &edges) < 2 || deg(e.1, &edges) < 2 || !connected(nodes.len(), &edges) {
                edges.insert(k, e);
            }
        }
        edges.sort();
        let bounds = [-half - 3.0, -half - 3.0, half + 3.0, half + 3.0];

        // --- terrain
        let waves = vec![
            [
                1.0,
                0.0209,
                0.0071,
                rng.random_range(0.0..std::f32::consts::TAU),
            ],
            [
                0.5,
                -0.0112,
                0.0362,
                rng.random_range(0.0..std::f32::consts::TAU),
            ],
            [
                0.22,
                0.0581,
                0.0412,
                rng.random_range(0.0..std::f32::consts::TAU),
            ],
        ];
        let max_slope = waves
            .iter()
            .map(|w: &[f32; 4]| w[0] * (w[1] * w[1] + w[2] * w[2]).sqrt())
            .sum::<f32>()
            * 1.05;
        let margin = 110.0f32;
        let cell = 0.5f32;
        let origin = [bounds[0] as f32 - margin, bounds[1] as f32 - margin];
        let size = (bounds[2] - bounds[0]) as f32 + 2.0 * margin;
        let dim = (size / cell).ceil() as usize;
        let mut ground = Ground {
            waves,
            max_slope,
            origin,
            cell,
            dims: [dim, dim],
            paved: vec![0; dim * dim],
            heights: Vec::new(),
            height_cell: 1.0,
            height_dims: [0, 0],
        };
        let hn = (size / ground.height_cell).ceil() as usize + 1;
        let mut heights = Vec::with_capacity(hn * hn);
        for j in 0..hn {
            for i in 0..hn {
                heights.push(ground.analytic_height(
                    origin[0] + i as f32 * ground.height_cell,
                    origin[1] + j as f32 * ground.height_cell,
                ));
            }
        }
        ground.heights = heights;
        ground.height_dims = [hn, hn];
        for &(a, b) in &edges {
            rasterize_path(
                &mut ground,
                nodes[a].xy,
                nodes[b].xy,
                PATH_HALF_WIDTH as f32,
            );
        }
        let ground = Arc::new(ground);

        let mut w = World {
            preset,
            seed,
            bounds,
            ground,
            nodes,
            edges,
            halls: Vec::new(),
            primitives: Vec::new(),
            spots: Vec::new(),
            district: Vec::new(),
        };
        w.place_halls(&mut rng);
        w.place_buildings(&mut rng, n, sp, half);
        w.place_street_furniture(&mut rng);
        w.place_construction(&mut rng);
        w
    }

    /// Edge endpoints as (start, unit direction, length).
    pub fn edge_geometry(&self, e: usize) -> ([f64; 2], [f64; 2], f64) {
        let (a, b) = self.edges[e];
        let (pa, pb) = (self.nodes[a].xy, self.nodes[b].xy);
        let (dx, dy) = (pb[0] - pa[0], pb[1] - pa[1]);
        let len = (dx * dx + dy * dy).sqrt();
        (pa, [dx / len, dy / len], len)
    }

    fn ground_z(&self, x: f64, y: f64) -> f32 {
        self.ground.height(x as f32, y as f32)
    }

    fn hall_edge(&self, e: usize) -> bool {
        self.halls.iter().any(|h| h.edge == e)
    }

    fn place_halls(&mut self, rng: &mut ChaCha8Rng) {
        let mut candidates: Vec<usize> = (0..self.edges.len())
            .filter(|&e| {
                let (p, d, len) = self.edge_geometry(e);
                let mid = [p[0] + d[0] * len / 2.0, p[1] + d[1] * len / 2.0];
                // interior edges only
                mid[0].abs() < self.bounds[2] - 20.0 && mid[1].abs() < self.bounds[3] - 20.0
            })
            .collect();
        for _ in 0..self.preset.halls() {
            if candidates.is_empty() {
                break;
            }
            let k = rng.random_range(0..candidates.len());
            let e = candidates.swap_remove(k);
            let (p, d, len) = self.edge_geometry(e);
            let hl = ((len - 18.0) / 2.0).clamp(6.0, 13.0);
            let center = [p[0] + d[0] * len / 2.0, p[1] + d[1] * len / 2.0];
            let yaw = d[1].atan2(d[0]);
            let hall = Hall {
                edge: e,
                center,
                yaw,
                half_length: hl,
                half_width: 2.6,
            };
            let z0 = self.ground_z(center[0], center[1]) - 1.5;
            let height = rng.random_range(7.0..11.0f32);
            let (s, c) = (yaw.sin() as f32, yaw.cos() as f32);
            let hw = hall.half_width as f32;
            for side in [-1.0f32, 1.0] {
                let off = side * (hw + 2.5);
                self.primitives.push(bx(
                    [
                        center[0] as f32 - s * off,
                        center[1] as f32 + c * off,
                        z0 + height / 2.0,
                    ],
                    [hl as f32, 2.5, height / 2.0],
                    yaw as f32,
                    Material::Concrete,
                    ObjectClass::Hall,
                ));
            }
            let ceil = self.ground_z(center[0], center[1]) + 3.4;
            let top = z0 + height;
            self.primitives.push(bx(
                [center[0] as f32, center[1] as f32, (ceil + top) / 2.0],
                [hl as f32, hw + 0.01, (top - ceil) / 2.0],
                yaw as f32,
                Material::Concrete,
                ObjectClass::Hall,
            ));
            // remove nearby candidates so halls are spread out
            candidates.retain(|&o| {
                let (q, dq, lq) = self.edge_geometry(o);
                let m = [q[0] + dq[0] * lq / 2.0, q[1] + dq[1] * lq / 2.0];
                (m[0] - center[0]).hypot(m[1] - center[1]) > 60.0
            });
            self.halls.push(hall);
        }
    }

    fn place_buildings(&mut self, rng: &mut ChaCha8Rng, n: usize, sp: f64, half: f64) {
        let cells = n - 1;
        // the look-alike district: a 2×2 block of cells (or 2 cells in the tiny world)
        let (di, dj) = (
            rng.random_range(0..cells.saturating_sub(1).max(1)),
            rng.random_range(0..cells.saturating_sub(1).max(1)),
        );
        let district_w = if cells >= 3 { 2 } else { 1 };
        let district_template = (
            rng.random_range(14.0..20.0f32),
            rng.random_range(9.0..13.0f32),
            rng.random_range(9.0..12.0f32),
        );
        let margin = 9.0f64;
        for j in 0..cells {
            for i in 0..cells {
                let x0 = i as f64 * sp - half + margin;
                let x1 = (i + 1) as f64 * sp - half - margin;
                let y0 = j as f64 * sp - half + margin;
                let y1 = (j + 1) as f64 * sp - half - margin;
                let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
                let (wx, wy) = ((x1 - x0) as f32, (y1 - y0) as f32);
                let in_district =
                    i >= di && i < di + district_w && j >= dj && j < dj + 2.min(cells);
                let gz = self.ground_z(cx, cy) - 1.0;
                if in_district {
                    let (bw, bd, bh) = district_template;
                    // two identical slabs per cell, identical in every district cell
                    for k in [-1.0f32, 1.0] {
                        let idx = self.primitives.len();
                        self.primitives.push(bx(
                            [cx as f32, cy as f32 + k * (wy / 4.0), gz + bh / 2.0],
                            [bw.min(wx / 2.0), bd.min(wy / 4.0 - 0.5) / 2.0, bh / 2.0],
                            0.0,
                            Material::Brick,
                            ObjectClass::Building,
                        ));
                        self.district.push(idx);
                    }
                    continue;
                }
                let kind = rng.random_range(0..10);
                let mat = if rng.random_bool(0.5) {
                    Material::Brick
                } else {
                    Material::Concrete
                };
                let yaw = rng.random_range(-0.06..0.06f32);
                let h = rng.random_range(5.0..22.0f32);
                match kind {
                    0..=3 => {
                        // one block of random footprint
                        let hx = rng.random_range(0.3..0.5) * wx;
                        let hy = rng.random_range(0.3..0.5) * wy;
                        let ox = rng.random_range(-1.0..1.0) * (wx / 2.0 - hx).max(0.0);
                        let oy = rng.random_range(-1.0..1.0) * (wy / 2.0 - hy).max(0.0);
                        self.primitives.push(bx(
                            [cx as f32 + ox, cy as f32 + oy, gz + h / 2.0],
                            [hx, hy, h / 2.0],
                            yaw,
                            mat,
                            ObjectClass::Building,
                        ));
                        // a glass band / annex
                        if rng.random_bool(0.5) {
                            self.primitives.push(bx(
                                [cx as f32 + ox, cy as f32 + oy - hy, gz + 2.5],
                                [hx * 0.8, 0.3, 2.0],
                                yaw,
                                Material::Glass,
                                ObjectClass::Building,
                            ));
                        }
                    }
                    4..=6 => {
                        // L shape
                        let h2 = h * rng.random_range(0.5..1.0);
                        self.primitives.push(bx(
                            [cx as f32 - wx * 0.25, cy as f32, gz + h / 2.0],
                            [wx * 0.2, wy * 0.45, h / 2.0],
                            yaw,
                            mat,
                            ObjectClass::Building,
                        ));
                        self.primitives.push(bx(
                            [cx as f32 + wx * 0.15, cy as f32 + wy * 0.3, gz + h2 / 2.0],
                            [wx * 0.3, wy * 0.15, h2 / 2.0],
                            yaw,
                            mat,
                            ObjectClass::Building,
                        ));
                    }
                    7 => {
                        // courtyard ring of four wings
                        let t = 3.5f32;
                        for (ox, oy, hx, hy) in [
                            (0.0, wy / 2.0 - t, wx / 2.0, t),
                            (0.0, -wy / 2.0 + t, wx / 2.0, t),
                            (wx / 2.0 - t, 0.0, t, wy / 2.0 - 2.0 * t),
                            (-wx / 2.0 + t, 0.0, t, wy / 2.0 - 2.0 * t),
                        ] {
                            self.primitives.push(bx(
                                [cx as f32 + ox, cy as f32 + oy, gz + h * 0.3],
                                [hx, hy, h * 0.3],
                                0.0,
                                mat,
                                ObjectClass::Building,
                            ));
                        }
                    }
                    _ => {
                        // a park: trees and benches
                        for _ in 0..rng.random_range(4..9) {
                            let x = cx + rng.random_range(-0.45..0.45) * wx as f64;
                            let y = cy + rng.random_range(-0.45..0.45) * wy as f64;
                            let evergreen = rng.random_bool(0.3);
                            self.push_tree(rng, x, y, evergreen);
                        }
                        self.primitives.push(bx(
                            [cx as f32, cy as f32, self.ground_z(cx, cy) + 0.25],
                            [0.9, 0.3, 0.25],
                            rng.random_range(0.0..3.1),
                            Material::Wood,
                            ObjectClass::Bench,
                        ));
                    }
                }
            }
        }
    }

    fn push_tree(&mut self, rng: &mut ChaCha8Rng, x: f64, y: f64, evergreen: bool) {
        let gz = self.ground_z(x, y) - 0.3;
        let trunk_h = rng.random_range(2.5..4.5f32);
        self.primitives.push(Primitive {
            solid: Solid::Cylinder {
                base: [x as f32, y as f32, gz],
                radius: rng.random_range(0.15..0.3),
                height: trunk_h + 1.5,
            },
            material: Material::Bark,
            class: ObjectClass::Trunk,
            presence: Presence::Always,
        });
        let r = rng.random_range(1.8..3.2f32);
        let rz = if evergreen { r * 1.6 } else { r * 0.9 };
        self.primitives.push(Primitive {
            solid: Solid::Ellipsoid {
                center: [x as f32, y as f32, gz + trunk_h + rz * 0.8],
                radii: [r, r, rz],
            },
            material: Material::Foliage,
            class: if evergreen {
                ObjectClass::Evergreen
            } else {
                ObjectClass::Crown
            },
            presence: Presence::Always,
        });
    }

    fn place_street_furniture(&mut self, rng: &mut ChaCha8Rng) {
        for e in 0..self.edges.len() {
            if self.hall_edge(e) {
                continue;
            }
            let (p, d, len) = self.edge_geometry(e);
            let nrm = [-d[1], d[0]];
            let yaw = d[1].atan2(d[0]) as f32;
            let at = |s: f64, off: f64| {
                [
                    p[0] + d[0] * s + nrm[0] * off,
                    p[1] + d[1] * s + nrm[1] * off,
                ]
            };
            // lamp posts, alternating sides
            let mut s = rng.random_range(4.0..10.0);
            let mut side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            while s < len - 4.0 {
                let q = at(s, side * 2.8);
                let gz = self.ground_z(q[0], q[1]) - 0.2;
                self.primitives.push(Primitive {
                    solid: Solid::Cylinder {
                        base: [q[0] as f32, q[1] as f32, gz],
                        radius: 0.09,
                        height: 5.5,
                    },
                    material: Material::Metal,
                    class: ObjectClass::Pole,
                    presence: Presence::Always,
                });
                if rng.random_bool(0.2) {
                    self.primitives.push(bx(
                        [q[0] as f32, q[1] as f32, gz + 2.6],
                        [0.03, 0.35, 0.35],
                        yaw,
                        Material::Sign,
                        ObjectClass::Sign,
                    ));
                }
                side = -side;
                s += rng.random_range(18.0..30.0);
            }
            let style = rng.random_range(0..10);
            let side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            match style {
                0..=1 => {
                    // a fence along most of the edge
                    let q = at(len / 2.0, side * 6.5);
                    self.primitives.push(bx(
                        [q[0] as f32, q[1] as f32, self.ground_z(q[0], q[1]) + 0.6],
                        [(len as f32 / 2.0 - 9.0).max(2.0), 0.04, 0.9],
                        yaw,
                        Material::Metal,
                        ObjectClass::Fence,
                    ));
                }
                2 => {
                    // a low wall
                    let q = at(len / 2.0, side * 6.8);
                    self.primitives.push(bx(
                        [q[0] as f32, q[1] as f32, self.ground_z(q[0], q[1]) + 0.3],
                        [(len as f32 / 3.0).max(2.0), 0.2, 0.7],
                        yaw,
                        Material::Concrete,
                        ObjectClass::Wall,
                    ));
                }
                3..=6 => {
                    // a tree row
                    let mut s = rng.random_range(6.0..10.0);
                    while s < len - 6.0 {
                        let q = at(s, side * 5.6);
                        let evergreen = rng.random_bool(0.15);
                        self.push_tree(rng, q[0], q[1], evergreen);
                        s += rng.random_range(9.0..14.0);
                    }
                }
                _ => {
                    // parking lane on one side
                    let mut s = 8.0;
                    while s < len - 8.0 {
                        let q = at(s, side * 4.3);
                        self.spots.push(Spot {
                            xy: [q[0] as f32, q[1] as f32],
                            yaw,
                            class: ObjectClass::Car,
                        });
                        s += 6.0;
                    }
                }
            }
            if rng.random_bool(0.3) {
                let q = at(len * rng.random_range(0.3..0.7), -side * 2.9);
                self.primitives.push(bx(
                    [q[0] as f32, q[1] as f32, self.ground_z(q[0], q[1]) + 0.25],
                    [0.9, 0.3, 0.3],
                    yaw,
                    Material::Wood,
                    ObjectClass::Bench,
                ));
            }
            // places where people walk or bicycles stand
            for _ in 0..2 {
                let off =
                    rng.random_range(2.1..3.4) * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                let q = at(rng.random_range(3.0..(len - 3.0).max(3.5)), off);
                let class = if rng.random_bool(0.7) {
                    ObjectClass::Pedestrian
                } else {
                    ObjectClass::Bicycle
                };
                self.spots.push(Spot {
                    xy: [q[0] as f32, q[1] as f32],
                    yaw,
                    class,
                });
            }
            // snow piles ploughed to the path side (present only while snow lies)
            let mut s = rng.random_range(2.0..6.0);
            while s < len - 3.0 {
                let side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                let q = at(s, side * 2.4);
                let r = rng.random_range(0.8..1.8f32);
                self.primitives.push(Primitive {
                    solid: Solid::Ellipsoid {
                        center: [q[0] as f32, q[1] as f32, self.ground_z(q[0], q[1])],
                        radii: [r, r, rng.random_range(0.4..0.8)],
                    },
                    material: Material::Snow,
                    class: ObjectClass::SnowPile,
                    presence: Presence::Snow,
                });
                s += rng.random_range(5.0..11.0);
            }
        }
    }

    fn place_construction(&mut self, rng: &mut ChaCha8Rng) {
        let d_mar = days_from_civil(2025, 3, 20);
        let d_jul = days_from_civil(2025, 7, 1);
        let candidates: Vec<usize> = (0..self.edges.len())
            .filter(|&e| !self.hall_edge(e))
            .collect();
        for k in 0..self.preset.construction_sites() {
            let e = candidates[rng.random_range(0..candidates.len())];
            let (p, d, len) = self.edge_geometry(e);
            let side = if k % 2 == 0 { 1.0 } else { -1.0 };
            let q = [
                p[0] + d[0] * len * 0.5 - d[1] * side * 5.5,
                p[1] + d[1] * len * 0.5 + d[0] * side * 5.5,
            ];
            let yaw = d[1].atan2(d[0]) as f32;
            let gz = self.ground_z(q[0], q[1]);
            // a site container and fence panels from late March; a kiosk that is gone from July
            let site = Presence::Dates {
                from: d_mar,
                until: i32::MAX,
            };
            self.primitives.push(Primitive {
                solid: Solid::Box {
                    center: [q[0] as f32, q[1] as f32, gz + 1.3],
                    half: [3.0, 1.2, 1.3],
                    yaw,
                },
                material: Material::Metal,
                class: ObjectClass::Construction,
                presence: site,
            });
            self.primitives.push(Primitive {
                solid: Solid::Box {
                    center: [
                        q[0] as f32 + 7.0 * d[0] as f32,
                        q[1] as f32 + 7.0 * d[1] as f32,
                        gz + 1.0,
                    ],
                    half: [3.5, 0.05, 1.0],
                    yaw,
                },
                material: Material::Metal,
                class: ObjectClass::Construction,
                presence: site,
            });
            let r = [
                q[0] as f32 - 9.0 * d[0] as f32,
                q[1] as f32 - 9.0 * d[1] as f32,
            ];
            self.primitives.push(Primitive {
                solid: Solid::Box {
                    center: [r[0], r[1], gz + 1.4],
                    half: [1.5, 1.5, 1.4],
                    yaw: yaw + rng.random_range(-0.3..0.3),
                },
                material: Material::Wood,
                class: ObjectClass::Construction,
                presence: Presence::Dates {
                    from: i32::MIN,
                    until: d_jul,
                },
            });
        }
    }

    /// The per-drive objects for `variant`: each spot filled with a fixed probability, poses jittered.
    pub fn variant_objects(&self, variant: u64) -> Vec<Primitive> {
        let mut out = Vec::new();
        for (k, spot) in self.spots.iter().enumerate() {
            let mut rng = stream(self.seed, Stream::Variant, hash_words(&[variant, k as u64]));
            let p = match spot.class {
                ObjectClass::Car => 0.55,
                _ => 0.35,
            };
            if !rng.random_bool(p) {
                continue;
            }
            let (x, y) = (
                spot.xy[0] + rng.random_range(-0.6..0.6f32),
                spot.xy[1] + rng.random_range(-0.6..0.6f32),
            );
            let gz = self.ground.height(x, y);
            match spot.class {
                ObjectClass::Car => {
                    let yaw = spot.yaw + rng.random_range(-0.08..0.08f32);
                    let len = rng.random_range(2.0..2.4f32);
                    out.push(bx(
                        [x, y, gz + 0.75],
                        [len, 0.9, 0.4],
                        yaw,
                        Material::CarPaint,
                        ObjectClass::Car,
                    ));
                    out.push(bx(
                        [x, y, gz + 1.4],
                        [len * 0.55, 0.8, 0.3],
                        yaw,
                        Material::Glass,
                        ObjectClass::Car,
                    ));
                }
                ObjectClass::Pedestrian => out.push(Primitive {
                    solid: Solid::Cylinder {
                        base: [x, y, gz],
                        radius: 0.24,
                        height: rng.random_range(1.55..1.9),
                    },
                    material: Material::Fabric,
                    class: ObjectClass::Pedestrian,
                    presence: Presence::Always,
                }),
                _ => out.push(bx(
                    [x, y, gz + 0.5],
                    [0.85, 0.05, 0.5],
                    spot.yaw + rng.random_range(-0.4..0.4f32),
                    Material::Metal,
                    ObjectClass::Bicycle,
                )),
            }
        }
        out
    }

    /// The world under `conditions`, with a BVH over its solids.
    pub fn scene(&self, conditions: &Conditions) -> Scene {
        let snow = conditions.snow_depth();
        let mut prims: Vec<Primitive> = self
            .primitives
            .iter()
            .filter(|p| match p.presence {
                Presence::Always => true,
                Presence::Dates { from, until } => conditions.day >= from && conditions.day < until,
                Presence::Snow => snow > 0.0,
            })
            .copied()
            .collect();
        prims.extend(self.variant_objects(conditions.variant));
        let aabbs: Vec<Aabb> = prims.iter().map(|p| p.solid.aabb()).collect();
        let bvh = Bvh::from_leaves(BvhBuildStrategy::Binned, &aabbs);
        Scene {
            conditions: *conditions,
            ground: Arc::clone(&self.ground),
            prims,
            bvh,
            snow,
            leaf_density: conditions.leaf_density(),
        }
    }
}

fn connected(n: usize, edges: &[(usize, usize)]) -> bool {
    let mut seen = vec![false; n];
    let mut stack = vec![0usize];
    seen[0] = true;
    while let Some(v) = stack.pop() {
        for &(a, b) in edges {
            let o = if a == v {
                b
            } else if b == v {
                a
            } else {
                continue;
            };
            if !seen[o] {
                seen[o] = true;
                stack.push(o);
            }
        }
    }
    seen.iter().all(|&s| s)
}

fn rasterize_path(g: &mut Ground, a: [f64; 2], b: [f64; 2], hw: f32) {
    let (ax, ay, bx, by) = (a[0] as f32, a[1] as f32, b[0] as f32, b[1] as f32);
    let (dx, dy) = (bx - ax, by - ay);
    let len2 = dx * dx + dy * dy;
    let (lo_x, hi_x) = (ax.min(bx) - hw - 1.0, ax.max(bx) + hw + 1.0);
    let (lo_y, hi_y) = (ay.min(by) - hw - 1.0, ay.max(by) + hw + 1.0);
    let i0 = ((lo_x - g.origin[0]) / g.cell).floor().max(0.0) as usize;
    let i1 = (((hi_x - g.origin[0]) / g.cell).ceil() as usize).min(g.dims[0]);
    let j0 = ((lo_y - g.origin[1]) / g.cell).floor().max(0.0) as usize;
    let j1 = (((hi_y - g.origin[1]) / g.cell).ceil() as usize).min(g.dims[1]);
    for j in j0..j1 {
        for i in i0..i1 {
            let x = g.origin[0] + (i as f32 + 0.5) * g.cell;
            let y = g.origin[1] + (j as f32 + 0.5) * g.cell;
            let t = (((x - ax) * dx + (y - ay) * dy) / len2).clamp(0.0, 1.0);
            let (px, py) = (ax + t * dx - x, ay + t * dy - y);
            if px * px + py * py <= hw * hw {
                g.paved[j * g.dims[0] + i] = 1;
            }
        }
    }
}

/// What a ray hit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Distance along the (unit) ray.
    pub t: f32,
    /// Surface material.
    pub material: Material,
    /// Object class, `None` for the ground.
    pub class: Option<ObjectClass>,
}

/// The world under fixed conditions, ready for ray casting (immutable, shareable across threads).
pub struct Scene {
    /// The conditions it was built for.
    pub conditions: Conditions,
    ground: Arc<Ground>,
    prims: Vec<Primitive>,
    bvh: Bvh,
    snow: f32,
    leaf_density: f32,
}

impl Scene {
    /// The solids present (static, seasonal and per-drive).
    pub fn primitives(&self) -> &[Primitive] {
        &self.prims
    }

    /// Terrain.
    pub fn ground(&self) -> &Ground {
        &self.ground
    }

    /// Casts one unit-direction ray; `ray_key` seeds the per-ray stochastic choices (leaf returns).
    pub fn cast(&self, origin: Vector, dir: Vector, max_t: f32, ray_key: u64) -> Option<Hit> {
        let ground = self.ground.cast(origin, dir, max_t, self.snow);
        let limit = ground.map_or(max_t, |g| g.0);
        let ray = Ray::new(origin, dir);
        let object = self.bvh.cast_ray(&ray, limit, |leaf, best| {
            let p = &self.prims[leaf as usize];
            let t = p.solid.cast(origin, dir, best)?;
            let density = match p.class {
                ObjectClass::Crown => self.leaf_density,
                ObjectClass::Evergreen => 0.75,
                _ => return Some(t),
            };
            let h = hash_words(&[ray_key, leaf as u64]);
            if unit_f32(h) < density {
                // return from somewhere in the outer part of the crown
                let depth = unit_f32(h.rotate_left(21)) * 0.9;
                Some((t + depth).min(best))
            } else {
                None
            }
        });
        match object {
            Some((leaf, t)) => {
                let p = &self.prims[leaf as usize];
                Some(Hit {
                    t,
                    material: p.material,
                    class: Some(p.class),
                })
            }
            None => ground.map(|(t, paved)| Hit {
                t,
                material: if paved {
                    Material::Asphalt
                } else if self.snow > 0.0 {
                    Material::Snow
                } else {
                    Material::Grass
                },
                class: None,
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn civil_days() {
        assert_eq!(days_from_civil(1970, 1, 1), 0);
        assert_eq!(days_from_civil(2000, 3, 1), 11017);
        assert_eq!(days_from_civil(2025, 1, 15), 20103);
    }

    #[test]
    fn solids_cast_analytically() {
        let o = Vector::new(0.0, 0.0, 1.0);
        let d = Vector::new(1.0, 0.0, 0.0);
        let b = Solid::Box {
            center: [10.0, 0.0, 1.0],
            half: [1.0, 1.0, 1.0],
            yaw: std::f32::consts::FRAC_PI_4,
        };
        let t = b.cast(o, d, 100.0).unwrap();
        assert!((t - (10.0 - 2f32.sqrt())).abs() < 1e-4, "{t}");
        let c = Solid::Cylinder {
            base: [5.0, 0.0, 0.0],
            radius: 0.5,
            height: 2.0,
        };
        assert!((c.cast(o, d, 100.0).unwrap() - 4.5).abs() < 1e-5);
        assert!(c.cast(o + Vector::new(0.0, 0.0, 5.0), d, 100.0).is_none());
        let e = Solid::Ellipsoid {
            center: [8.0, 0.0, 1.0],
            radii: [2.0, 1.0, 1.0],
        };
        assert!((e.cast(o, d, 100.0).unwrap() - 6.0).abs() < 1e-4);
        assert!(e.cast(o, d, 5.0).is_none());
    }

    #[test]
    fn ground_hit_is_on_the_surface() {
        let w = World::generate(WorldPreset::Tiny, 3);
        let o = Vector::new(1.0, 2.0, w.ground.height(1.0, 2.0) + 1.2);
        for k in 0..50 {
            let a = k as f32 * 0.13;
            let d = Vector::new(a.cos() * 0.9, a.sin() * 0.9, -0.1 - 0.01 * k as f32).normalize();
            let (t, _) = w.ground.cast(o, d, 100.0, 0.0).unwrap();
            let p = o + d * t;
            assert!((p.z - w.ground.height(p.x, p.y)).abs() < 3e-3);
        }
        // straight up never hits
        assert!(w.ground.cast(o, Vector::Z, 100.0, 0.0).is_none());
    }

    #[test]
    fn world_is_connected_and_deterministic() {
        let a = World::generate(WorldPreset::Demo, 11);
        let b = World::generate(WorldPreset::Demo, 11);
        assert_eq!(a.primitives, b.primitives);
        assert_eq!(a.edges, b.edges);
        assert!(connected(a.nodes.len(), &a.edges));
        assert_eq!(a.halls.len(), 3);
        assert!(a.district.len() >= 8);
        let c = World::generate(WorldPreset::Demo, 12);
        assert_ne!(a.primitives, c.primitives);
    }
}
