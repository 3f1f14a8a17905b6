//! A local map for scan-to-map ICP: target points with normals in one frame (the map's), gathered from several
//! sources (the map nodes around a robot), hashed into cubic cells for the nearest-neighbour search.
//!
//! - **Incremental.** A source's points are added once (`insert`) and removed once (`remove`); a point within
//!   one dedup voxel of a point already kept is skipped, so overlapping sources (nodes a metre apart see the same
//!   walls) do not multiply the search. Removing a source refills the cells it leaves from the sources that stay.
//! - **Search.** The nearest point of a query among the points of its own cell and its neighbours (1, 7 or 27
//!   cells: [`Neighbourhood`]). With the cell no smaller than the correspondence distance, 27 cells are exact
//!   within that distance; 7 (the face neighbours, small_gicp's and KISS-ICP's usual choice) miss only points
//!   beyond the nearest face, which converged ICP does not need.
//!
//! No I/O; which sources and where they lie is the caller's business.

use super::icp::NearestTarget;
use nalgebra::{Isometry3, Point3, Vector3};
use rustc_hash::{FxHashMap, FxHashSet};
use std::collections::BTreeMap;

/// Cells searched around a query's own cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Neighbourhood {
    /// The query's own cell.
    One,
    /// Its cell and the six that share a face.
    Seven,
    /// The 3 × 3 × 3 block around it.
    TwentySeven,
}

impl Neighbourhood {
    fn offsets(self) -> &'static [[i32; 3]] {
        const ONE: [[i32; 3]; 1] = [[0, 0, 0]];
        const SEVEN: [[i32; 3]; 7] = [
            [0, 0, 0],
            [1, 0, 0],
            [-1, 0, 0],
            [0, 1, 0],
            [0, -1, 0],
            [0, 0, 1],
            [0, 0, -1],
        ];
        const ALL: [[i32; 3]; 27] = {
            let mut a = [[0i32; 3]; 27];
            let mut i = 0;
            while i < 27 {
                a[i] = [
                    (i % 3) as i32 - 1,
                    ((i / 3) % 3) as i32 - 1,
                    (i / 9) as i32 - 1,
                ];
                i += 1;
            }
            a
        };
        match self {
            Self::One => &ONE,
            Self::Seven => &SEVEN,
            Self::TwentySeven => &ALL,
        }
    }
}

/// Why a local map refused its parameters or a source.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LocalMapError {
    /// A size that must be positive and finite is not.
    #[error("local map {name} {value} is not a positive, finite size")]
    BadSize {
        /// Which size.
        name: &'static str,
        /// Its value.
        value: f32,
    },
    /// The dedup voxel is larger than the cell (a cell could not hold one voxel's point).
    #[error("local map dedup voxel {dedup} m is larger than its cell {cell} m")]
    DedupOverCell {
        /// Dedup voxel, metres.
        dedup: f32,
        /// Cell, metres.
        cell: f32,
    },
    /// A source's points and normals differ in count.
    #[error("source {source_id}: {normals} normals for {points} points")]
    Mismatch {
        /// The source.
        source_id: usize,
        /// Points given.
        points: usize,
        /// Normals given.
        normals: usize,
    },
}

type Key = [i32; 3];

/// One source's points and normals in the map frame (kept so that its cells can be refilled).
struct Source {
    points: Vec<[f32; 3]>,
    normals: Vec<Vector3<f32>>,
}

/// See the module documentation.
pub struct LocalMap {
    cell: f32,
    dedup: f32,
    neighbourhood: Neighbourhood,
    /// Kept points, their normals and their source, in insertion order (indices into these are what `find`
    /// returns); compacted on removal.
    points: Vec<[f32; 3]>,
    normals: Vec<Vector3<f32>>,
    owner: Vec<usize>,
    cells: FxHashMap<Key, Vec<u32>>,
    /// Occupied dedup voxels.
    voxels: FxHashSet<Key>,
    sources: BTreeMap<usize, Source>,
}

impl std::fmt::Debug for LocalMap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LocalMap")
            .field("cell", &self.cell)
            .field("points", &self.points.len())
            .field("sources", &self.sources.keys().collect::<Vec<_>>())
            .finish()
    }
}

fn key(p: &[f32; 3], inv: f32) -> Key {
    [
        floor_i32(p[0] * inv),
        floor_i32(p[1] * inv),
        floor_i32(p[2] * inv),
    ]
}

/// `x.floor() as i32` without the libm call (the baseline x86-64 target has no rounding instruction) for the
/// coordinates that reach it (finite, |x| < 1e6 / cell).
fn floor_i32(x: f32) -> i32 {
    let t = x as i32;
    t - i32::from((t as f32) > x)
}

fn usable(p: &[f32; 3], n: &Vector3<f32>) -> bool {
    p.iter().all(|v| v.is_finite() && v.abs() < 1e6)
        && n.iter().all(|v| v.is_finite())
        && n.norm_squared() > 0.5
}

impl LocalMap {
    /// An empty map with search cells of `cell` metres, one kept point per `dedup` voxel, searching
    /// `neighbourhood` cells.
    pub fn new(cell: f32, dedup: f32, neighbourhood: Neighbourhood) -> Result<Self, LocalMapError> {
        for (name, value) in [("cell", cell), ("dedup voxel", dedup)] {
            if !(value.is_finite() && value > 0.0) {
                return Err(LocalMapError::BadSize { name, value });
            }
        }
        if dedup > cell {
            return Err(LocalMapError::DedupOverCell { dedup, cell });
        }
        Ok(Self {
            cell,
            dedup,
            neighbourhood,
            points: Vec::new(),
            normals: Vec::new(),
            owner: Vec::new(),
            cells: FxHashMap::default(),
            voxels: FxHashSet::default(),
            sources: BTreeMap::new(),
        })
    }

    /// Points kept.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// True when no point is kept.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The kept points (map frame), in the order of the indices `nearest` returns.
    pub fn points(&self) -> &[[f32; 3]] {
        &self.points
    }

    /// Their normals.
    pub fn normals(&self) -> &[Vector3<f32>] {
        &self.normals
    }

    /// The sources inserted, in id order.
    pub fn sources(&self) -> impl Iterator<Item = usize> + '_ {
        self.sources.keys().copied()
    }

    /// Whether source `id` is in.
    pub fn contains(&self, id: usize) -> bool {
        self.sources.contains_key(&id)
    }

    /// Adds source `id`: `points` and `normals` in the source's own frame, placed by `t_map_source`. Points whose
    /// normal is undefined (zero, not finite) or whose position is not finite are left out; a source already in
    /// is left as it is. Returns the points kept.
    pub fn insert(
        &mut self,
        id: usize,
        t_map_source: &Isometry3<f64>,
        points: &[Point3<f32>],
        normals: &[Vector3<f32>],
    ) -> Result<usize, LocalMapError> {
        if points.len() != normals.len() {
            return Err(LocalMapError::Mismatch {
                source_id: id,
                points: points.len(),
                normals: normals.len(),
            });
        }
        if self.sources.contains_key(&id) {
            return Ok(0);
        }
        let t = t_map_source.cast::<f32>();
        let (pts, nrm): (Vec<[f32; 3]>, Vec<Vector3<f32>>) = points
            .iter()
            .zip(normals)
            .map(|(p, n)| {
                let q = t * p;
                ([q.x, q.y, q.z], t.rotation * n)
            })
            .filter(|(p, n)| usable(p, n))
            .unzip();
        let before = self.points.len();
        for (p, n) in pts.iter().zip(&nrm) {
            self.keep(id, p, n);
        }
        self.sources.insert(
            id,
            Source {
                points: pts,
                normals: nrm,
            },
        );
        Ok(self.points.len() - before)
    }

    /// Keeps one point unless its dedup voxel is taken.
    fn keep(&mut self, id: usize, p: &[f32; 3], n: &Vector3<f32>) -> bool {
        if !self.voxels.insert(key(p, 1.0 / self.dedup)) {
            return false;
        }
        let i = self.points.len() as u32;
        self.points.push(*p);
        self.normals.push(*n);
        self.owner.push(id);
        self.cells
            .entry(key(p, 1.0 / self.cell))
            .or_default()
            .push(i);
        true
    }

    /// Removes every source.
    pub fn clear(&mut self) {
        self.points.clear();
        self.normals.clear();
        self.owner.clear();
        self.cells.clear();
        self.voxels.clear();
        self.sources.clear();
    }

    /// Removes source `id` (nothing when it is not in), then refills the dedup voxels it held from the sources
    /// that stay, in id order. Returns whether it was in.
    pub fn remove(&mut self, id: usize) -> bool {
        if self.sources.remove(&id).is_none() {
            return false;
        }
        let inv_dedup = 1.0 / self.dedup;
        let freed: FxHashSet<Key> = self
            .points
            .iter()
            .zip(&self.owner)
            .filter(|(_, o)| **o == id)
            .map(|(p, _)| key(p, inv_dedup))
            .collect();
        let kept: Vec<usize> = (0..self.points.len())
            .filter(|&i| self.owner[i] != id)
            .collect();
        self.points = kept.iter().map(|&i| self.points[i]).collect();
        self.normals = kept.iter().map(|&i| self.normals[i]).collect();
        self.owner = kept.iter().map(|&i| self.owner[i]).collect();
        self.reindex();
        let refill: Vec<(usize, [f32; 3], Vector3<f32>)> = self
            .sources
            .iter()
            .flat_map(|(&sid, s)| {
                s.points
                    .iter()
                    .zip(&s.normals)
                    .filter(|(p, _)| freed.contains(&key(p, inv_dedup)))
                    .map(move |(p, n)| (sid, *p, *n))
            })
            .collect();
        for (sid, p, n) in refill {
            self.keep(sid, &p, &n);
        }
        true
    }

    /// Rebuilds the cells and the dedup voxels from the kept points.
    fn reindex(&mut self) {
        let (inv_cell, inv_dedup) = (1.0 / self.cell, 1.0 / self.dedup);
        self.cells.clear();
        self.voxels.clear();
        for (i, p) in self.points.iter().enumerate() {
            self.cells
                .entry(key(p, inv_cell))
                .or_default()
                .push(i as u32);
            self.voxels.insert(key(p, inv_dedup));
        }
    }

    /// The nearest kept point to `q` within the searched cells: (index, squared distance).
    pub fn nearest(&self, q: &[f32; 3]) -> Option<(usize, f32)> {
        if !q.iter().all(|v| v.is_finite() && v.abs() < 1e6) {
            return None;
        }
        let c = key(q, 1.0 / self.cell);
        let mut best: Option<(usize, f32)> = None;
        for o in self.neighbourhood.offsets() {
            let k = [c[0] + o[0], c[1] + o[1], c[2] + o[2]];
            let Some(idx) = self.cells.get(&k) else {
                continue;
            };
            for &i in idx {
                let t = self.points[i as usize];
                let d = (t[0] - q[0]).powi(2) + (t[1] - q[1]).powi(2) + (t[2] - q[2]).powi(2);
                if best.is_none_or(|(_, b)| d < b) {
                    best = Some((i as usize, d));
                }
            }
        }
        best
    }
}

/// Damping of the tracking ICP's normal equations (relative to their trace): see [`super::icp`]'s `solve`.
const TRACK_DAMPING: f64 = 1e-6;

impl LocalMap {
    /// Point-to-plane ICP of `source` (its own frame) against the kept points from `init` (`T_map_source`), with
    /// `params`' distance, kernel and stopping rules (its normal and correspondence-search settings do not apply:
    /// the normals are the sources' and the search is the cells'). The normal equations are damped, so a
    /// degenerate scene (a corridor) converges and shows in [`super::icp::IcpResult::covariance`].
    pub fn align(
        &self,
        source: &[Point3<f32>],
        init: &Isometry3<f64>,
        params: &super::icp::IcpParams,
    ) -> Result<super::icp::IcpResult, super::RegistrationError> {
        super::icp::solve(
            source,
            self,
            init,
            params,
            TRACK_DAMPING,
            init.translation.vector,
        )
    }
}

impl NearestTarget for LocalMap {
    fn find(
        &self,
        q: &[f32; 3],
        last: &mut u32,
        _walk: bool,
        _bound2: f32,
    ) -> Option<(usize, f32)> {
        let found = self.nearest(q)?;
        *last = found.0 as u32;
        Some(found)
    }
    fn point(&self, i: usize) -> [f32; 3] {
        self.points[i]
    }
    fn normal(&self, i: usize) -> Vector3<f32> {
        self.normals[i]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(n: usize, step: f32) -> (Vec<Point3<f32>>, Vec<Vector3<f32>>) {
        let pts: Vec<_> = (0..n * n)
            .map(|i| Point3::new((i % n) as f32 * step, (i / n) as f32 * step, 0.0))
            .collect();
        let nrm = vec![Vector3::z(); pts.len()];
        (pts, nrm)
    }

    /// Brute force over every kept point.
    fn brute(m: &LocalMap, q: &[f32; 3]) -> (usize, f32) {
        (0..m.len())
            .map(|i| {
                let t = m.points[i];
                (
                    i,
                    (t[0] - q[0]).powi(2) + (t[1] - q[1]).powi(2) + (t[2] - q[2]).powi(2),
                )
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .expect("points")
    }

    #[test]
    fn the_27_cell_search_is_exact_within_one_cell() {
        let (p, n) = grid(40, 0.13);
        let mut m = LocalMap::new(0.5, 0.05, Neighbourhood::TwentySeven).expect("map");
        m.insert(0, &Isometry3::identity(), &p, &n).expect("insert");
        let mut checked = 0;
        for i in 0..500 {
            let q = [
                (i * 37 % 500) as f32 / 100.0,
                (i * 53 % 500) as f32 / 100.0,
                ((i % 7) as f32 - 3.0) * 0.07,
            ];
            let (bi, bd) = brute(&m, &q);
            if bd > 0.25 {
                continue;
            }
            let (fi, fd) = m.nearest(&q).expect("found");
            assert_eq!((fi, fd), (bi, bd), "query {q:?}");
            checked += 1;
        }
        assert!(checked > 300, "{checked}");
    }

    #[test]
    fn overlapping_sources_are_deduplicated_and_removal_refills() {
        let (p, n) = grid(20, 0.1);
        let mut m = LocalMap::new(1.0, 0.1, Neighbourhood::Seven).expect("map");
        let kept_a = m.insert(7, &Isometry3::identity(), &p, &n).expect("a");
        assert_eq!(kept_a, 400);
        // The same grid shifted by a hundredth of a voxel: every point falls into a taken voxel.
        let shift = Isometry3::translation(0.001, 0.001, 0.0);
        assert_eq!(m.insert(9, &shift, &p, &n).expect("b"), 0);
        assert_eq!(m.len(), 400);
        assert_eq!(m.insert(9, &shift, &p, &n).expect("again"), 0);
        // Removing the first refills every voxel from the second.
        assert!(m.remove(7));
        assert_eq!(m.len(), 400);
        assert!(m.owner.iter().all(|&o| o == 9));
        assert!(m.sources().eq([9]));
        let q = [0.501, 0.501, 0.0];
        let (i, d) = m.nearest(&q).expect("found");
        assert!(d < 1e-9, "{d}");
        assert!((m.point(i)[0] - 0.501).abs() < 1e-5);
        assert!(!m.remove(7));
        assert!(m.remove(9));
        assert!(m.is_empty() && m.nearest(&q).is_none());
    }

    /// A room corner: floor and two walls, 4 m × 4 m, 0.1 m spacing, with their normals.
    fn corner() -> (Vec<Point3<f32>>, Vec<Vector3<f32>>) {
        let (mut p, mut n) = (Vec::new(), Vec::new());
        for i in 0..40 {
            for j in 0..40 {
                let (a, b) = (i as f32 * 0.1, j as f32 * 0.1);
                p.extend([
                    Point3::new(a, b, 0.0),
                    Point3::new(a, 0.0, b + 0.05),
                    Point3::new(0.0, a + 0.05, b + 0.05),
                ]);
                n.extend([Vector3::z(), Vector3::y(), Vector3::x()]);
            }
        }
        (p, n)
    }

    #[test]
    fn align_recovers_a_small_offset_against_two_overlapping_sources() {
        let (p, n) = corner();
        let mut m = LocalMap::new(0.5, 0.05, Neighbourhood::Seven).expect("map");
        let half = p.len() / 2;
        // Two sources that each hold part of the scene, placed 100 m from the origin (as map nodes are).
        let at = Isometry3::translation(100.0, -50.0, 2.0);
        m.insert(1, &at, &p[..half + 600], &n[..half + 600])
            .expect("a");
        m.insert(2, &at, &p[half..], &n[half..]).expect("b");
        assert_eq!(m.len(), p.len());
        let truth = at
            * Isometry3::new(
                Vector3::new(0.12, -0.08, 0.03),
                Vector3::new(0.01, -0.01, 0.04),
            );
        let source: Vec<_> = p
            .iter()
            .map(|q| (truth.inverse() * at * q.cast::<f64>()).cast::<f32>())
            .collect();
        let params = super::super::icp::IcpParams {
            max_correspondence_distance: 0.5,
            ..Default::default()
        };
        let r = m.align(&source, &at, &params).expect("align");
        let err = r.transform.inverse() * truth;
        assert!(err.translation.vector.norm() < 1e-3, "{err:?}");
        assert!(err.rotation.angle() < 1e-3);
        assert!(r.fitness > 0.99, "{}", r.fitness);
        // Well constrained: every standard deviation is small for a 1 cm residual.
        let c = r.covariance(1e-4);
        assert!((0..6).all(|i| c[(i, i)].sqrt() < 0.01), "{c}");
    }

    #[test]
    fn a_corridor_inflates_the_covariance_along_its_axis() {
        // Floor and two walls along x, 30 m long: nothing fixes x.
        let (mut p, mut n) = (Vec::new(), Vec::new());
        for i in 0..150 {
            let x = i as f32 * 0.2;
            for j in 0..15 {
                let s = j as f32 * 0.2;
                p.extend([
                    Point3::new(x, s - 1.4, 0.0),
                    Point3::new(x, -1.5, s + 0.1),
                    Point3::new(x, 1.5, s + 0.1),
                ]);
                n.extend([Vector3::z(), Vector3::y(), -Vector3::y()]);
            }
        }
        let mut m = LocalMap::new(0.5, 0.1, Neighbourhood::Seven).expect("map");
        m.insert(0, &Isometry3::identity(), &p, &n).expect("insert");
        let params = super::super::icp::IcpParams {
            max_correspondence_distance: 0.5,
            ..Default::default()
        };
        let init = Isometry3::translation(0.0, 0.05, 0.0);
        let r = m
            .align(&p, &init, &params)
            .expect("align converges, damped");
        // y and z are found; x stays where the guess put it.
        assert!(r.transform.translation.y.abs() < 1e-3, "{:?}", r.transform);
        let c = r.covariance(1e-4);
        let (sx, sy, sz) = (c[(0, 0)].sqrt(), c[(1, 1)].sqrt(), c[(2, 2)].sqrt());
        assert!(sy < 0.01 && sz < 0.01, "σy {sy} σz {sz}");
        assert!(sx > 1.0 && sx > 1000.0 * sy, "σx {sx} against σy {sy}");
    }

    #[test]
    fn bad_sizes_and_inputs_are_specific_errors() {
        assert!(matches!(
            LocalMap::new(0.0, 0.1, Neighbourhood::One),
            Err(LocalMapError::BadSize { name: "cell", .. })
        ));
        assert!(matches!(
            LocalMap::new(0.5, f32::NAN, Neighbourhood::One),
            Err(LocalMapError::BadSize { .. })
        ));
        assert!(matches!(
            LocalMap::new(0.5, 1.0, Neighbourhood::One),
            Err(LocalMapError::DedupOverCell { .. })
        ));
        let mut m = LocalMap::new(0.5, 0.1, Neighbourhood::One).expect("map");
        let (p, mut n) = grid(3, 1.0);
        assert!(matches!(
            m.insert(1, &Isometry3::identity(), &p, &n[..2]),
            Err(LocalMapError::Mismatch { .. })
        ));
        n[0] = Vector3::zeros();
        n[1].x = f32::NAN;
        assert_eq!(m.insert(1, &Isometry3::identity(), &p, &n).expect("ok"), 7);
        assert!(m.nearest(&[f32::NAN, 0.0, 0.0]).is_none());
    }
}
