//! Scan Context (Kim & Kim, IROS 2018): the classical, training-free place descriptor used as the baseline next to
//! MinkUNeXt.
//!
//! A scan is binned into a polar grid of `rings` × `sectors` cells (ring = horizontal range bin out to
//! `max_radius`, sector = azimuth bin counter-clockwise from +x); each cell holds the maximum point height
//! (measured from the ground the scan shows, or from its origin as in the reference implementation, plus
//! `sensor_height`, clamped at 0; empty cells are 0). Two descriptors are compared under every column
//! (sector) shift, which makes the distance invariant to the sensor's yaw and yields a yaw estimate. The ring key
//! (mean of each ring) is rotation invariant and serves as a cheap prefilter for retrieval ([`RingKeyIndex`]).
//!
//! This module only turns clouds into matrices and compares them; it does no I/O, no preprocessing beyond the
//! binning, and knows nothing of maps.

use super::NetError;
use super::descriptor::{DescriptorKind, PlaceDescriptor};
use crate::cloud::PointCloud;
use std::f32::consts::TAU;

/// The loop-closure threshold of the reference implementation (`SC_DIST_THRES`): a column-shift distance below
/// it counts as the same place.
pub const REFERENCE_MATCH_THRESHOLD: f32 = 0.13;

/// How many ring-key candidates the reference implementation re-ranks with the full distance.
pub const REFERENCE_CANDIDATES: usize = 10;

/// Scan Context parameters. The defaults are the paper's: 20 rings, 60 sectors (6° each), 80 m radius.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct ScanContextConfig {
    /// Number of range bins (matrix rows).
    pub rings: usize,
    /// Number of azimuth bins (matrix columns).
    pub sectors: usize,
    /// Horizontal range covered, metres; points at or beyond it are ignored.
    pub max_radius: f32,
    /// Where heights are measured from.
    pub heights: HeightReference,
    /// Added to every height before binning (with [`HeightReference::Origin`]: the origin's height above the
    /// ground, so that cell heights are ≥ 0); heights still below 0 after the offset are clamped to 0.
    pub sensor_height: f32,
    /// Keep only the points on these beams (see [`BeamPattern`]); unset: every point.
    pub beams: Option<BeamPattern>,
}

/// Where a Scan Context cell's height is measured from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HeightReference {
    /// The ground under the sensor, estimated from the scan ([`ground_height`]): a ground cell holds about 0
    /// whatever the frame's origin (a sensor frame, a body frame), the mount height or a snow cover, so a cell is
    /// told apart by what stands on the ground, not by whether a ring reached it. That is what a map of one
    /// sensor and season needs to match the scans of another.
    Ground,
    /// The frame's origin, as in the reference implementation (z + 2 m on KITTI's sensor frame, 1.73 m above
    /// the road). In a frame whose origin is not that far above the ground, every ground cell holds a large
    /// height, and the descriptor mostly records which cells the rings reached.
    Origin,
}

/// The ground's height in a scan's frame: the 10 % quantile of the heights of the points 3 to 20 m away
/// horizontally (all points when fewer than 30 lie there). The lowest tenth of the near points is ground in
/// any outdoor scan (obstacles stand on it; range noise spreads it by centimetres).
pub fn ground_height(points: &[(f32, f32)]) -> f32 {
    const NEAR: std::ops::Range<f32> = 3.0..20.0;
    const QUANTILE: f32 = 0.1;
    let mut z: Vec<f32> = points
        .iter()
        .filter(|(range, _)| NEAR.contains(range))
        .map(|&(_, z)| z)
        .collect();
    if z.len() < 30 {
        z = points.iter().map(|&(_, z)| z).collect();
    }
    if z.is_empty() {
        return 0.0;
    }
    let k = ((z.len() as f32 * QUANTILE) as usize).min(z.len() - 1);
    *z.select_nth_unstable_by(k, f32::total_cmp).1
}

/// A sensor's beams, evenly spaced in elevation: the points of a denser sensor that lie on them are what the
/// sparser sensor would have returned. A cell is filled, or not, according to the rings that reach it, so a map
/// from a 64-ring sensor and scans of a 16-ring one fill different cells (a 16-ring sensor leaves the ground
/// between its rings empty); emulating the 16-ring pattern on both sides makes their descriptors comparable.
/// Set at `map build` (`--sc-beams`), stored in the map's descriptor id, and applied to every query.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BeamPattern {
    /// Elevation of the lowest beam, degrees above the sensor's horizontal plane.
    pub lower_deg: f32,
    /// Elevation of the highest beam, degrees.
    pub upper_deg: f32,
    /// Number of beams (≥ 2), evenly spaced from the lowest to the highest.
    pub count: u32,
    /// Height of the sensor's origin in the scan's frame, metres (the body frame: the simulator mounts the
    /// sensor 0.95 m above the body origin, NCLT's Velodyne sits 0.957 m above it).
    pub origin_z: f32,
}

/// The half-width of a beam, degrees: a point belongs to a beam within this of its elevation (at most a quarter
/// of the beam spacing).
pub const BEAM_HALF_WIDTH_DEG: f32 = 0.25;

impl BeamPattern {
    fn step_deg(&self) -> f32 {
        (self.upper_deg - self.lower_deg) / (self.count.max(2) - 1) as f32
    }

    /// The points of `cloud` (scan frame) that lie on the beams, with their intensities and rings.
    pub fn select(&self, cloud: &PointCloud) -> PointCloud {
        let kept: Vec<usize> = (0..cloud.points.len())
            .filter(|&i| {
                let p = cloud.points[i];
                self.keeps(p.x.hypot(p.y), p.z)
            })
            .collect();
        cloud.select(&kept)
    }

    /// Whether a point (scan frame) lies on one of the beams.
    pub fn keeps(&self, range: f32, z: f32) -> bool {
        let step = self.step_deg();
        let elevation = (z - self.origin_z).atan2(range).to_degrees();
        let k = ((elevation - self.lower_deg) / step).round();
        k >= 0.0
            && k < self.count as f32
            && (elevation - (self.lower_deg + k * step)).abs()
                <= BEAM_HALF_WIDTH_DEG.min(step / 4.0)
    }
}

impl Default for ScanContextConfig {
    /// The paper's bins, with heights measured from the ground ([`HeightReference::Ground`], no offset).
    fn default() -> Self {
        Self {
            rings: 20,
            sectors: 60,
            max_radius: 80.0,
            heights: HeightReference::Ground,
            sensor_height: 0.0,
            beams: None,
        }
    }
}

impl ScanContextConfig {
    /// The reference implementation's parameters: the paper's bins, heights from the origin + 2 m.
    pub fn reference() -> Self {
        Self {
            heights: HeightReference::Origin,
            sensor_height: 2.0,
            ..Self::default()
        }
    }
}

/// The best column alignment of two Scan Context descriptors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShiftMatch {
    /// The column-shift distance: the mean over column pairs where both columns are non-empty of
    /// (1 − cosine similarity), minimised over shifts. In `[0, 1]`; 1 when no shift has a non-empty pair.
    pub distance: f32,
    /// The minimising shift `k`: column `j` of the first descriptor is compared with column `(j + k) mod sectors`
    /// of the second.
    pub shift: usize,
    /// The yaw implied by `shift`, degrees in `(-180, 180]`: if the second cloud is the first rotated by +θ about z
    /// (`p_b = Rz(θ)·p_a`), this estimates θ. For two sensor poses at one place with yaws ψ_a and ψ_b this is
    /// ψ_a − ψ_b. Resolution: one sector (6° by default).
    pub yaw_deg: f32,
}

/// The Scan Context descriptor (see the module documentation).
#[derive(Debug, Clone, PartialEq)]
pub struct ScanContext {
    config: ScanContextConfig,
}

impl ScanContext {
    /// A descriptor with the given parameters; rejects zero bins and non-finite or non-positive radii.
    pub fn new(config: ScanContextConfig) -> Result<Self, NetError> {
        if config.rings == 0 || config.sectors == 0 {
            return Err(NetError::InvalidConfig(format!(
                "Scan Context needs at least one ring and one sector (got {} rings, {} sectors)",
                config.rings, config.sectors
            )));
        }
        if !(config.max_radius.is_finite() && config.max_radius > 0.0) {
            return Err(NetError::InvalidConfig(format!(
                "Scan Context max_radius must be a positive number of metres (got {})",
                config.max_radius
            )));
        }
        if !config.sensor_height.is_finite() {
            return Err(NetError::InvalidConfig(format!(
                "Scan Context sensor_height must be finite (got {})",
                config.sensor_height
            )));
        }
        if let Some(b) = config.beams
            && !(b.lower_deg.is_finite()
                && b.upper_deg.is_finite()
                && b.origin_z.is_finite()
                && -90.0 < b.lower_deg
                && b.lower_deg < b.upper_deg
                && b.upper_deg < 90.0
                && b.count >= 2)
        {
            return Err(NetError::InvalidConfig(format!(
                "Scan Context beams must be at least 2, from a lower to a higher elevation within (-90, 90) \
                 degrees, with a finite origin height (got {} beams from {} to {} degrees at z = {})",
                b.count, b.lower_deg, b.upper_deg, b.origin_z
            )));
        }
        Ok(Self { config })
    }

    /// The parameters in use.
    pub fn config(&self) -> &ScanContextConfig {
        &self.config
    }

    /// The ring × sector matrix of `cloud`, flattened row-major (`index = ring · sectors + sector`).
    ///
    /// Errors: an empty cloud, non-finite coordinates, or no point within `max_radius`.
    pub fn matrix(&self, cloud: &PointCloud) -> Result<Vec<f32>, NetError> {
        if cloud.points.is_empty() {
            return Err(NetError::EmptyCloud);
        }
        let non_finite = cloud
            .points
            .iter()
            .filter(|p| !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()))
            .count();
        if non_finite > 0 {
            return Err(NetError::NonFinite { count: non_finite });
        }
        let ScanContextConfig {
            rings,
            sectors,
            max_radius,
            heights,
            sensor_height,
            beams,
        } = self.config;
        // (range, index) of the points binned: within the radius and on the beams.
        let kept: Vec<(f32, usize)> = cloud
            .points
            .iter()
            .enumerate()
            .map(|(i, p)| (p.x.hypot(p.y), i))
            .filter(|&(range, i)| {
                range < max_radius && beams.is_none_or(|b| b.keeps(range, cloud.points[i].z))
            })
            .collect();
        if kept.is_empty() {
            return Err(NetError::NoPointsInRange {
                total: cloud.len(),
                max_radius,
            });
        }
        let offset = sensor_height
            - match heights {
                HeightReference::Origin => 0.0,
                HeightReference::Ground => ground_height(
                    &kept
                        .iter()
                        .map(|&(range, i)| (range, cloud.points[i].z))
                        .collect::<Vec<_>>(),
                ),
            };
        let mut cells = vec![0.0f32; rings * sectors];
        for &(range, i) in &kept {
            let p = cloud.points[i];
            let ring = ((range / max_radius * rings as f32) as usize).min(rings - 1);
            let mut azimuth = p.y.atan2(p.x);
            if azimuth < 0.0 {
                azimuth += TAU;
            }
            let sector = ((azimuth / TAU * sectors as f32) as usize).min(sectors - 1);
            let cell = &mut cells[ring * sectors + sector];
            *cell = cell.max(p.z + offset);
        }
        Ok(cells)
    }

    /// The ring key of a descriptor: the mean of each ring (row) over its sectors, length `rings`. It does not
    /// change when the scan rotates about z.
    pub fn ring_key(&self, descriptor: &[f32]) -> Result<Vec<f32>, NetError> {
        self.check_len(descriptor)?;
        let s = self.config.sectors;
        Ok(descriptor
            .chunks_exact(s)
            .map(|row| row.iter().sum::<f32>() / s as f32)
            .collect())
    }

    /// The best column shift between two descriptors and the distance and yaw it gives (see [`ShiftMatch`]).
    pub fn align(&self, a: &[f32], b: &[f32]) -> Result<ShiftMatch, NetError> {
        self.check_len(a)?;
        self.check_len(b)?;
        let (rings, sectors) = (self.config.rings, self.config.sectors);
        // Column-major copies so that each column is one contiguous slice.
        let columns = |m: &[f32]| -> Vec<f32> {
            (0..sectors)
                .flat_map(|j| (0..rings).map(move |r| (r, j)))
                .map(|(r, j)| m[r * sectors + j])
                .collect()
        };
        let (ca, cb) = (columns(a), columns(b));
        let norms = |c: &[f32]| -> Vec<f32> {
            c.chunks_exact(rings)
                .map(|col| col.iter().map(|v| v * v).sum::<f32>().sqrt())
                .collect()
        };
        let (na, nb) = (norms(&ca), norms(&cb));
        let mut best = ShiftMatch {
            distance: f32::INFINITY,
            shift: 0,
            yaw_deg: 0.0,
        };
        for shift in 0..sectors {
            let mut sum = 0.0f32;
            let mut pairs = 0usize;
            for j in 0..sectors {
                let jb = (j + shift) % sectors;
                if na[j] == 0.0 || nb[jb] == 0.0 {
                    continue;
                }
                let (col_a, col_b) = (&ca[j * rings..][..rings], &cb[jb * rings..][..rings]);
                let dot: f32 = col_a.iter().zip(col_b).map(|(x, y)| x * y).sum();
                // Clamp: rounding can push the cosine of identical columns a hair above 1.
                sum += 1.0 - (dot / (na[j] * nb[jb])).min(1.0);
                pairs += 1;
            }
            let distance = if pairs == 0 { 1.0 } else { sum / pairs as f32 };
            if distance < best.distance {
                best = ShiftMatch {
                    distance,
                    shift,
                    yaw_deg: self.shift_to_yaw_deg(shift),
                };
            }
        }
        Ok(best)
    }

    /// The yaw, degrees in `(-180, 180]`, of a column shift (`shift · 360 / sectors`, wrapped).
    pub fn shift_to_yaw_deg(&self, shift: usize) -> f32 {
        let sectors = self.config.sectors;
        let k = shift % sectors;
        let deg = k as f32 * 360.0 / sectors as f32;
        if deg > 180.0 { deg - 360.0 } else { deg }
    }

    /// Retrieval: among the `candidates` map entries whose ring keys are nearest to the query's (via `index`),
    /// the one with the smallest column-shift distance, as `(map index, match)`. `None` when the index is empty.
    /// `map[i]` must be the descriptor whose ring key is entry `i` of `index`. The match is `align(query, map[i])`,
    /// so its `yaw_deg` is the query sensor's yaw minus the map scan's (ψ_query = ψ_map + yaw).
    pub fn search(
        &self,
        query: &[f32],
        map: &[Vec<f32>],
        index: &RingKeyIndex,
        candidates: usize,
    ) -> Result<Option<(usize, ShiftMatch)>, NetError> {
        if index.len() != map.len() {
            return Err(NetError::DimMismatch {
                expected: index.len(),
                got: map.len(),
            });
        }
        let key = self.ring_key(query)?;
        let mut best: Option<(usize, ShiftMatch)> = None;
        for (i, _) in index.nearest(&key, candidates)? {
            let m = self.align(query, &map[i])?;
            if best.is_none_or(|(_, b)| m.distance < b.distance) {
                best = Some((i, m));
            }
        }
        Ok(best)
    }

    fn check_len(&self, descriptor: &[f32]) -> Result<(), NetError> {
        let expected = self.dim();
        if descriptor.len() == expected {
            Ok(())
        } else {
            Err(NetError::DimMismatch {
                expected,
                got: descriptor.len(),
            })
        }
    }
}

impl PlaceDescriptor for ScanContext {
    fn kind(&self) -> DescriptorKind {
        DescriptorKind::Scancontext
    }

    fn dim(&self) -> usize {
        self.config.rings * self.config.sectors
    }

    fn describe(&self, cloud: &PointCloud) -> Result<Vec<f32>, NetError> {
        self.matrix(cloud)
    }

    /// The column-shift distance ([`ScanContext::align`]); `f32::INFINITY` when a vector has the wrong length,
    /// so a malformed entry never wins a retrieval.
    fn distance(&self, a: &[f32], b: &[f32]) -> f32 {
        self.align(a, b).map_or(f32::INFINITY, |m| m.distance)
    }
}

/// A flat store of ring keys with a brute-force k-nearest search (Euclidean): the prefilter of Scan Context
/// retrieval. A linear scan over `rings`-dimensional keys is a few microseconds per thousand entries.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RingKeyIndex {
    rings: usize,
    keys: Vec<f32>,
}

impl RingKeyIndex {
    /// An empty index for keys of length `rings`.
    pub fn new(rings: usize) -> Self {
        Self {
            rings,
            keys: Vec::new(),
        }
    }

    /// Appends a key; its position is its index in [`RingKeyIndex::nearest`] results.
    pub fn push(&mut self, key: &[f32]) -> Result<(), NetError> {
        if key.len() != self.rings {
            return Err(NetError::DimMismatch {
                expected: self.rings,
                got: key.len(),
            });
        }
        self.keys.extend_from_slice(key);
        Ok(())
    }

    /// Number of keys stored.
    pub fn len(&self) -> usize {
        self.keys.len().checked_div(self.rings).unwrap_or(0)
    }

    /// True when no key is stored.
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// The `k` stored keys nearest to `query`, as `(index, Euclidean distance)` sorted by distance (ties by index).
    pub fn nearest(&self, query: &[f32], k: usize) -> Result<Vec<(usize, f32)>, NetError> {
        if query.len() != self.rings {
            return Err(NetError::DimMismatch {
                expected: self.rings,
                got: query.len(),
            });
        }
        if self.rings == 0 || k == 0 {
            return Ok(Vec::new());
        }
        let mut all: Vec<(usize, f32)> = self
            .keys
            .chunks_exact(self.rings)
            .enumerate()
            .map(|(i, key)| {
                let d2: f32 = key.iter().zip(query).map(|(a, b)| (a - b) * (a - b)).sum();
                (i, d2)
            })
            .collect();
        let by_distance =
            |a: &(usize, f32), b: &(usize, f32)| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0));
        if all.len() > k {
            all.select_nth_unstable_by(k - 1, by_distance);
            all.truncate(k);
        }
        all.sort_by(by_distance);
        Ok(all.into_iter().map(|(i, d2)| (i, d2.sqrt())).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    /// `n` random cells with random heights (seeded): rich enough that only the true shift aligns them.
    fn random_cells(n: usize, seed: u64) -> Vec<(usize, usize, f32)> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                (
                    rng.random_range(0..20),
                    rng.random_range(0..60),
                    rng.random_range(0.1f32..4.0),
                )
            })
            .collect()
    }

    /// Heights from the origin + 2 m (the reference's), so that a point's cell value is known exactly.
    fn sc() -> ScanContext {
        ScanContext::new(ScanContextConfig::reference()).unwrap()
    }

    /// Points at cell centres of (ring, sector) with the given heights above the sensor offset.
    fn cloud_at_cells(cells: &[(usize, usize, f32)]) -> PointCloud {
        let cfg = ScanContextConfig::reference();
        let points = cells
            .iter()
            .map(|&(r, s, h)| {
                let range = (r as f32 + 0.5) * cfg.max_radius / cfg.rings as f32;
                let az = (s as f32 + 0.5) * TAU / cfg.sectors as f32;
                Point3::new(range * az.cos(), range * az.sin(), h - cfg.sensor_height)
            })
            .collect();
        PointCloud::from_points(points)
    }

    #[test]
    fn bins_max_height_per_cell_and_leaves_empty_cells_zero() {
        let c = cloud_at_cells(&[(0, 0, 1.0), (0, 0, 3.0), (5, 59, 2.5), (19, 30, 0.5)]);
        let m = sc().matrix(&c).unwrap();
        assert_eq!(m.len(), 1200);
        assert!((m[0] - 3.0).abs() < 1e-5);
        assert!((m[5 * 60 + 59] - 2.5).abs() < 1e-5);
        assert!((m[19 * 60 + 30] - 0.5).abs() < 1e-5);
        assert_eq!(m.iter().filter(|v| **v != 0.0).count(), 3);
    }

    #[test]
    fn azimuth_is_counter_clockwise_from_x_forward() {
        // +y (left) is 90°, i.e. sector 15 of 60; -y (right) is 270°, sector 45.
        let c = PointCloud::from_points(vec![
            Point3::new(0.0, 10.0, 0.0),
            Point3::new(0.0, -10.0, 1.0),
        ]);
        let m = sc().matrix(&c).unwrap();
        let ring = (10.0f32 / 80.0 * 20.0) as usize;
        assert!(m[ring * 60 + 15] > 0.0);
        assert!(m[ring * 60 + 45] > 0.0);
    }

    #[test]
    fn points_below_the_offset_clamp_to_zero_and_out_of_range_points_are_ignored() {
        let c = PointCloud::from_points(vec![
            Point3::new(5.0, 0.0, -10.0),
            Point3::new(90.0, 0.0, 1.0),
        ]);
        let m = sc().matrix(&c).unwrap();
        assert!(m.iter().all(|v| *v == 0.0));
        let far = PointCloud::from_points(vec![Point3::new(80.0, 0.0, 0.0)]);
        assert!(matches!(
            sc().matrix(&far),
            Err(NetError::NoPointsInRange { total: 1, .. })
        ));
    }

    #[test]
    fn a_beam_pattern_keeps_only_the_points_on_its_beams() {
        // Beams at -15°, -13°, …, +15° from a sensor 1 m above the frame origin; points 10 m away.
        let on = |deg: f32| 1.0 + 10.0 * deg.to_radians().tan();
        let c = PointCloud::from_points(vec![
            Point3::new(10.0, 0.0, on(1.1)),   // on the +1° beam
            Point3::new(10.0, 0.0, on(2.0)),   // between beams
            Point3::new(0.0, 10.0, on(-3.2)),  // on the -3° beam
            Point3::new(0.0, 10.0, on(-15.4)), // just below the lowest beam, outside its width
            Point3::new(0.0, -10.0, on(16.9)), // above the highest
        ]);
        let vlp16 = ScanContext::new(with_beams(-15.0, 15.0, 16, 1.0)).unwrap();
        let m = vlp16.matrix(&c).unwrap();
        let ring = (10.0f32 / 80.0 * 20.0) as usize;
        let height = |deg: f32| on(deg) + 2.0;
        assert!(
            (m[ring * 60] - height(1.1)).abs() < 1e-5,
            "+1.1° kept, +2° dropped"
        );
        assert!(
            (m[ring * 60 + 15] - height(-3.2)).abs() < 1e-5,
            "-3.2° kept"
        );
        assert_eq!(m[ring * 60 + 45], 0.0, "+16.9° dropped");
        assert!(
            (sc().matrix(&c).unwrap()[ring * 60] - height(2.0)).abs() < 1e-5,
            "all points without a pattern"
        );
        // The same points selected as a cloud (what the fine stage registers), intensities alongside.
        let mut tagged = c.clone();
        tagged.intensity = Some(vec![1.0, 2.0, 3.0, 4.0, 5.0]);
        let kept = with_beams(-15.0, 15.0, 16, 1.0)
            .beams
            .unwrap()
            .select(&tagged);
        assert_eq!(kept.points, vec![c.points[0], c.points[2]]);
        assert_eq!(kept.intensity, Some(vec![1.0, 3.0]));
        // No point on a beam is the same error as nothing within reach.
        let between = PointCloud::from_points(vec![Point3::new(10.0, 0.0, on(2.0))]);
        assert!(matches!(
            vlp16.matrix(&between),
            Err(NetError::NoPointsInRange { total: 1, .. })
        ));
    }

    /// The reference configuration over evenly spaced beams.
    fn with_beams(lower_deg: f32, upper_deg: f32, count: u32, origin_z: f32) -> ScanContextConfig {
        ScanContextConfig {
            beams: Some(BeamPattern {
                lower_deg,
                upper_deg,
                count,
                origin_z,
            }),
            ..ScanContextConfig::reference()
        }
    }

    /// A flat ground at `ground` under a 40 m disc, a 3 m wall 10 m ahead and a 1 m box 6 m to the left.
    fn scene(ground: f32) -> PointCloud {
        let mut pts = Vec::new();
        for r in 1..=40 {
            for a in 0..90 {
                let az = a as f32 * TAU / 90.0;
                pts.push(Point3::new(
                    r as f32 * az.cos(),
                    r as f32 * az.sin(),
                    ground,
                ));
            }
        }
        for k in 0..30 {
            let y = -3.0 + k as f32 * 0.2;
            pts.push(Point3::new(10.0, y, ground + 3.0));
            pts.push(Point3::new(0.3 + k as f32 * 0.02, 6.0, ground + 1.0));
        }
        PointCloud::from_points(pts)
    }

    #[test]
    fn heights_from_the_ground_do_not_depend_on_the_frames_origin() {
        let ground = ScanContext::new(ScanContextConfig::default()).unwrap();
        // The same scene in a body frame (ground 0.3 m below the origin) and a sensor frame (1.73 m below).
        let (body, sensor) = (scene(-0.3), scene(-1.73));
        let (mb, ms) = (
            ground.matrix(&body).unwrap(),
            ground.matrix(&sensor).unwrap(),
        );
        let diff = mb
            .iter()
            .zip(&ms)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(diff < 1e-5, "ground-relative cells differ by {diff} m");
        // Ground cells hold 0, the wall its 3 m, the box its 1 m.
        let cell = |range: f32, deg: f32| {
            let ring = (range / 80.0 * 20.0) as usize;
            ring * 60 + (deg.rem_euclid(360.0) / 6.0) as usize
        };
        assert!(mb[cell(30.0, 120.0)].abs() < 1e-5);
        assert!((mb[cell(10.1, 0.0)] - 3.0).abs() < 1e-5);
        assert!((mb[cell(6.0, 87.0)] - 1.0).abs() < 1e-4);
        // From the origin (the reference), the two frames give cells 1.43 m apart, the ground included.
        let origin = sc();
        let (ob, os) = (
            origin.matrix(&body).unwrap(),
            origin.matrix(&sensor).unwrap(),
        );
        assert!((ob[cell(30.0, 120.0)] - 1.7).abs() < 1e-5);
        assert!((ob[cell(10.1, 0.0)] - os[cell(10.1, 0.0)] - 1.43).abs() < 1e-4);
    }

    #[test]
    fn the_ground_is_the_low_tenth_of_the_near_points() {
        // 90 ground points at -0.3 m and 60 on a wall up to 6 m, all 3-20 m away; far points below are ignored.
        let mut pts: Vec<(f32, f32)> = (0..90).map(|i| (3.0 + i as f32 * 0.1, -0.3)).collect();
        pts.extend((0..60).map(|i| (12.0, i as f32 * 0.1)));
        pts.extend((0..40).map(|_| (40.0, -5.0)));
        assert_eq!(ground_height(&pts), -0.3);
        // Fewer than 30 near points: the quantile of all of them.
        let sparse: Vec<(f32, f32)> = (0..20).map(|i| (1.0, i as f32)).collect();
        assert_eq!(ground_height(&sparse), 2.0);
        assert_eq!(ground_height(&[]), 0.0);
    }

    #[test]
    fn bad_input_gives_specific_errors() {
        assert!(matches!(
            sc().describe(&PointCloud::default()),
            Err(NetError::EmptyCloud)
        ));
        let nan = PointCloud::from_points(vec![
            Point3::new(f32::NAN, 0.0, 0.0),
            Point3::new(1.0, f32::INFINITY, 0.0),
            Point3::new(1.0, 1.0, 1.0),
        ]);
        assert!(matches!(
            sc().describe(&nan),
            Err(NetError::NonFinite { count: 2 })
        ));
        for cfg in [
            ScanContextConfig {
                rings: 0,
                ..Default::default()
            },
            ScanContextConfig {
                sectors: 0,
                ..Default::default()
            },
            ScanContextConfig {
                max_radius: 0.0,
                ..Default::default()
            },
            ScanContextConfig {
                max_radius: f32::NAN,
                ..Default::default()
            },
            ScanContextConfig {
                sensor_height: f32::INFINITY,
                ..Default::default()
            },
            with_beams(2.0, -15.0, 16, 0.95),
            with_beams(-90.0, 2.0, 16, 0.95),
            with_beams(-15.0, 15.0, 1, 0.95),
            with_beams(-15.0, 15.0, 16, f32::NAN),
        ] {
            assert!(
                matches!(ScanContext::new(cfg), Err(NetError::InvalidConfig(_))),
                "{cfg:?}"
            );
        }
        let s = sc();
        assert!(matches!(
            s.align(&[0.0; 3], &[0.0; 1200]),
            Err(NetError::DimMismatch {
                expected: 1200,
                got: 3
            })
        ));
        assert!(matches!(
            s.ring_key(&[0.0; 1199]),
            Err(NetError::DimMismatch { .. })
        ));
        assert_eq!(s.distance(&[0.0; 3], &[0.0; 1200]), f32::INFINITY);
    }

    #[test]
    fn column_shift_recovers_the_rotation_exactly_on_cell_centres() {
        let base = random_cells(400, 1);
        let s = sc();
        let a = s.matrix(&cloud_at_cells(&base)).unwrap();
        for k in [0usize, 1, 7, 30, 45, 59] {
            let rotated: Vec<_> = base.iter().map(|&(r, c, h)| (r, (c + k) % 60, h)).collect();
            let b = s.matrix(&cloud_at_cells(&rotated)).unwrap();
            let m = s.align(&a, &b).unwrap();
            assert!(m.distance < 1e-5, "k={k}: {m:?}");
            assert_eq!(m.shift, k);
            let want = if k * 6 > 180 {
                k as f32 * 6.0 - 360.0
            } else {
                k as f32 * 6.0
            };
            assert!((m.yaw_deg - want).abs() < 1e-4, "k={k}: {m:?}");
            let (ka, kb) = (s.ring_key(&a).unwrap(), s.ring_key(&b).unwrap());
            assert!(ka.iter().zip(&kb).all(|(x, y)| (x - y).abs() < 1e-5));
        }
    }

    #[test]
    fn distance_is_one_without_common_columns_and_zero_for_scaled_copies() {
        let s = sc();
        let a = s
            .matrix(&cloud_at_cells(&[(3, 10, 1.0), (4, 10, 2.0)]))
            .unwrap();
        let doubled = s
            .matrix(&cloud_at_cells(&[(3, 10, 2.0), (4, 10, 4.0)]))
            .unwrap();
        assert!(s.align(&a, &doubled).unwrap().distance < 1e-6);
        let zeros = vec![0.0; 1200];
        assert_eq!(s.align(&a, &zeros).unwrap().distance, 1.0);
    }

    #[test]
    fn ring_key_index_returns_nearest_first() {
        let mut idx = RingKeyIndex::new(2);
        assert!(idx.is_empty());
        for key in [[0.0, 0.0], [5.0, 5.0], [1.0, 0.0], [0.0, 2.0]] {
            idx.push(&key).unwrap();
        }
        assert_eq!(idx.len(), 4);
        let got = idx.nearest(&[0.1, 0.0], 3).unwrap();
        let order: Vec<usize> = got.iter().map(|g| g.0).collect();
        assert_eq!(order, vec![0, 2, 3]);
        assert!((got[0].1 - 0.1).abs() < 1e-6);
        assert_eq!(idx.nearest(&[0.0, 0.0], 10).unwrap().len(), 4);
        assert!(idx.push(&[1.0]).is_err());
        assert!(idx.nearest(&[1.0, 2.0, 3.0], 1).is_err());
    }

    #[test]
    fn search_picks_the_matching_place_among_candidates() {
        let s = sc();
        let places: Vec<Vec<(usize, usize, f32)>> =
            (0..5).map(|p| random_cells(300, 10 + p)).collect();
        let map: Vec<Vec<f32>> = places
            .iter()
            .map(|c| s.matrix(&cloud_at_cells(c)).unwrap())
            .collect();
        let mut idx = RingKeyIndex::new(20);
        for d in &map {
            idx.push(&s.ring_key(d).unwrap()).unwrap();
        }
        let query_cells: Vec<_> = places[3]
            .iter()
            .map(|&(r, c, h)| (r, (c + 10) % 60, h))
            .collect();
        let q = s.matrix(&cloud_at_cells(&query_cells)).unwrap();
        let (i, m) = s.search(&q, &map, &idx, 3).unwrap().unwrap();
        assert_eq!(i, 3);
        // The query is the place rotated by +10 sectors, so the map is the query rotated by −10 (= 50) sectors:
        // the query's yaw is 60° less than the map node's.
        assert_eq!(m.shift, 50);
        assert!((m.yaw_deg + 60.0).abs() < 1e-4);
        assert!(s.search(&q, &map[..2], &idx, 3).is_err());
    }
}
