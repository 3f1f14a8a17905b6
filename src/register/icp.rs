//! Point-to-plane ICP: Gauss–Newton on SE(3) (left perturbation, 6×6 normal equations solved by Cholesky), one
//! nearest target point per source point from a `kiddo` k-d tree within a maximum correspondence distance,
//! an optional robust kernel on the point-to-plane residual, and Open3D-style convergence (change of fitness
//! and RMSE between iterations) plus an optional minimum-update test.
//!
//! Works on clouds already downsampled by the caller; does not read files and does not choose initial guesses.

use super::nn_tree::NnTree;
use super::{FailureReason, RegistrationError, check_points};
use crate::cloud::PointCloud;
use crate::cloud::normals::{NormalParams, estimate_normals};
use kiddo::SquaredEuclidean;
use nalgebra::{Isometry3, Matrix6, Point3, Translation3, UnitQuaternion, Vector3, Vector6};
use rayon::prelude::*;
use serde::Serialize;

/// Robust kernel applied to the point-to-plane residual `r`, with scale `k` (metres). Each gives the IRLS weight.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum RobustKernel {
    /// Plain least squares (weight 1).
    None,
    /// Huber: 1 for |r| ≤ k, k/|r| beyond.
    Huber(f64),
    /// Tukey biweight: (1 − (r/k)²)² for |r| ≤ k, 0 beyond.
    Tukey(f64),
    /// Cauchy: 1 / (1 + (r/k)²).
    Cauchy(f64),
    /// Geman–McClure: (k² / (k² + r²))².
    GemanMcClure(f64),
}

impl RobustKernel {
    /// IRLS weight of residual `r`.
    pub fn weight(self, r: f64) -> f64 {
        match self {
            Self::None => 1.0,
            Self::Huber(k) => {
                let a = r.abs();
                if a <= k { 1.0 } else { k / a }
            }
            Self::Tukey(k) => {
                let u = r / k;
                if u.abs() <= 1.0 {
                    let v = 1.0 - u * u;
                    v * v
                } else {
                    0.0
                }
            }
            Self::Cauchy(k) => 1.0 / (1.0 + (r / k) * (r / k)),
            Self::GemanMcClure(k) => {
                let v = k * k / (k * k + r * r);
                v * v
            }
        }
    }

    fn scale(self) -> Option<f64> {
        match self {
            Self::None => None,
            Self::Huber(k) | Self::Tukey(k) | Self::Cauchy(k) | Self::GemanMcClure(k) => Some(k),
        }
    }
}

/// ICP settings. Every field has a default ([`IcpParams::default`], measured on the KITTI and small_gicp pairs);
/// [`IcpParams::reference`] reproduces the MCL-DLF reference (Open3D `registration_icp` point-to-plane).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpParams {
    /// Source–target pairs farther apart than this (metres) are not correspondences.
    pub max_correspondence_distance: f64,
    /// Iteration limit.
    pub max_iterations: usize,
    /// Stop when the fitness changes by less than this between iterations.
    pub relative_fitness: f64,
    /// Stop when the inlier RMSE changes by less than this (metres) between iterations.
    pub relative_rmse: f64,
    /// Stop when the update's rotation (rad) and translation (m) are both below this; 0 disables.
    pub min_update: f64,
    /// Robust kernel on the point-to-plane residual.
    pub kernel: RobustKernel,
    /// Target normals (kNN PCA) when the target is built from a plain cloud.
    pub normals: NormalParams,
    /// Fewest correspondences accepted (fewer: `NoOverlap`).
    pub min_correspondences: usize,
    /// How each iteration finds the nearest target point of every source point.
    pub correspondence: CorrespondenceSearch,
}

/// The nearest-neighbour search of the ICP passes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum CorrespondenceSearch {
    /// The k-d tree, every pass: exact.
    KdTree,
    /// From the previous pass's correspondence, downhill over the target's 8-nearest-neighbour graph (a local
    /// search: once the transform moves little, a point's nearest target is at or beside the last one); every
    /// `exact_every`-th pass and the final one use the k-d tree, so the reported fitness and RMSE are exact.
    GraphWalk { exact_every: usize },
}

impl IcpParams {
    /// The reference's settings: 1 m threshold, normals radius 0.5 m / 300 neighbours, 2000 iterations, relative
    /// fitness and RMSE 1e-6, no kernel, no update test.
    pub fn reference() -> Self {
        Self {
            max_correspondence_distance: 1.0,
            max_iterations: 2000,
            relative_fitness: 1e-6,
            relative_rmse: 1e-6,
            min_update: 0.0,
            kernel: RobustKernel::None,
            normals: NormalParams {
                k: 300,
                radius: Some(0.5),
                viewpoint: Point3::origin(),
            },
            min_correspondences: 6,
            correspondence: CorrespondenceSearch::KdTree,
        }
    }
}

impl Default for IcpParams {
    /// Measured defaults (fine stage after [`CoarseIcp`], on 0.3 m voxels): 1 m threshold with a Huber kernel of
    /// 0.1 m, normals from 20 neighbours within 1 m, at most 100 iterations, relative fitness / RMSE 1e-6, stop on
    /// updates below 1e-5, graph-walk correspondences with an exact pass every 5th (on the real pairs the same
    /// errors as the k-d tree every pass, 1.5–2.3× faster).
    fn default() -> Self {
        Self {
            max_correspondence_distance: 1.0,
            max_iterations: 100,
            relative_fitness: 1e-6,
            relative_rmse: 1e-6,
            min_update: 1e-5,
            kernel: RobustKernel::Huber(0.1),
            normals: NormalParams {
                k: 20,
                radius: Some(1.0),
                viewpoint: Point3::origin(),
            },
            min_correspondences: 6,
            correspondence: CorrespondenceSearch::GraphWalk { exact_every: 5 },
        }
    }
}

/// A coarse ICP stage run before the fine one on a coarser grid with a wider threshold, which widens the basin of
/// convergence: on the small_gicp pair a single 1 m stage stops in a local minimum 1° off from a +10° yaw guess,
/// while this stage first brings every ±1 m / ±10° guess within 0.02 m / 0.3°.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CoarseIcp {
    /// Voxel size of both clouds for this stage (metres).
    pub voxel: f32,
    /// Correspondence distance (metres).
    pub max_correspondence_distance: f64,
    /// Robust kernel.
    pub kernel: RobustKernel,
    /// Iteration limit.
    pub max_iterations: usize,
}

impl Default for CoarseIcp {
    /// 1 m voxels, 5 m threshold, Geman–McClure kernel of 1 m, 50 iterations (normals from 20 neighbours within
    /// 2.5 voxels).
    fn default() -> Self {
        Self {
            voxel: 1.0,
            max_correspondence_distance: 5.0,
            kernel: RobustKernel::GemanMcClure(1.0),
            max_iterations: 50,
        }
    }
}

impl CoarseIcp {
    /// The full ICP settings of this stage, taking the convergence criteria from `fine`.
    pub fn params(&self, fine: &IcpParams) -> IcpParams {
        IcpParams {
            max_correspondence_distance: self.max_correspondence_distance,
            max_iterations: self.max_iterations,
            kernel: self.kernel,
            normals: NormalParams {
                k: 20,
                radius: Some(2.5 * self.voxel),
                viewpoint: fine.normals.viewpoint,
            },
            ..*fine
        }
    }
}

/// A target prepared once for many ICP calls: points with a defined normal, their normals and a k-d tree. Points
/// and normals are indexed by the tree's slots (an unused slot has a zero normal and is never an answer).
pub struct IcpTarget {
    points: Vec<[f32; 3]>,
    /// Points that have a normal (the used slots).
    count: usize,
    normals: Vec<Vector3<f32>>,
    tree: NnTree,
    /// Each point's [`GRAPH_K`] nearest other points, built on the first graph-walk pass (then shared).
    graph: std::sync::OnceLock<Vec<u32>>,
}

/// Neighbours per target point in the graph-walk search.
const GRAPH_K: usize = 8;

impl std::fmt::Debug for IcpTarget {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IcpTarget")
            .field("points", &self.count)
            .finish()
    }
}

impl IcpTarget {
    /// Estimates normals of `cloud` with `normals` and keeps the points that got one.
    pub fn new(cloud: &PointCloud, normals: &NormalParams) -> Result<Self, RegistrationError> {
        check_points("ICP target", &cloud.points, 3)?;
        let est = estimate_normals(cloud, normals);
        Self::with_normals(&cloud.points, &est.normals)
    }

    /// Uses given normals; points whose normal is zero or non-finite are dropped.
    pub fn with_normals(
        points: &[Point3<f32>],
        normals: &[Vector3<f32>],
    ) -> Result<Self, RegistrationError> {
        if points.len() != normals.len() {
            return Err(RegistrationError::InvalidParameter {
                name: "normals",
                reason: format!("{} normals for {} points", normals.len(), points.len()),
            });
        }
        check_points("ICP target", points, 3)?;
        let (pts, nrm): (Vec<[f32; 3]>, Vec<Vector3<f32>>) = points
            .iter()
            .zip(normals)
            .filter(|(_, n)| n.norm_squared() > 0.5 && n.iter().all(|v| v.is_finite()))
            .map(|(p, n)| ([p.x, p.y, p.z], *n))
            .unzip();
        if pts.len() < 3 {
            return Err(RegistrationError::failed(FailureReason::DegenerateSample));
        }
        let (tree, slots) = NnTree::build(&pts);
        Ok(Self {
            points: slots
                .iter()
                .map(|s| s.map_or([f32::MAX; 3], |i| pts[i as usize]))
                .collect(),
            count: pts.len(),
            normals: slots
                .iter()
                .map(|s| s.map_or(Vector3::zeros(), |i| nrm[i as usize]))
                .collect(),
            tree,
            graph: std::sync::OnceLock::new(),
        })
    }

    /// Builds the graph the graph-walk search uses now rather than on its first pass (for a target that is
    /// prepared once and registered against many times).
    pub fn prepare_graph(&self) {
        self.graph();
    }

    /// The k-nearest-neighbour graph over the slots (row-major, [`GRAPH_K`] per slot; short rows and unused slots
    /// padded with the slot itself).
    fn graph(&self) -> &[u32] {
        self.graph.get_or_init(|| {
            let used: Vec<u32> = (0..self.points.len() as u32)
                .filter(|&s| self.normals[s as usize] != Vector3::zeros())
                .collect();
            let coords: Vec<[f32; 3]> = used.iter().map(|&s| self.points[s as usize]).collect();
            let tree = kiddo::ImmutableKdTree::<f32, 3>::new_from_slice(&coords).ok();
            self.points
                .par_iter()
                .enumerate()
                .flat_map_iter(|(i, p)| {
                    let near = match (&tree, self.normals[i] != Vector3::zeros()) {
                        (Some(tree), true) => tree
                            .query(p)
                            .nearest_n::<SquaredEuclidean<f32>>(
                                std::num::NonZeroUsize::MIN.saturating_add(GRAPH_K),
                            )
                            .execute(),
                        _ => Vec::new(),
                    };
                    let mut row: Vec<u32> = near
                        .into_iter()
                        .map(|n| used[n.item as usize])
                        .filter(|&j| j as usize != i)
                        .take(GRAPH_K)
                        .collect();
                    row.resize(GRAPH_K, i as u32);
                    row
                })
                .collect()
        })
    }

    /// Nearest target point to `q` found downhill from point `start` over the graph: (index, squared distance).
    fn walk(&self, graph: &[u32], q: &[f32; 3], start: usize) -> (usize, f32) {
        let d2 = |j: usize| {
            let t = self.points[j];
            (t[0] - q[0]).powi(2) + (t[1] - q[1]).powi(2) + (t[2] - q[2]).powi(2)
        };
        let (mut j, mut best) = (start, d2(start));
        loop {
            let mut next = j;
            for &n in &graph[j * GRAPH_K..(j + 1) * GRAPH_K] {
                let d = d2(n as usize);
                if d < best {
                    best = d;
                    next = n as usize;
                }
            }
            if next == j {
                return (j, best);
            }
            j = next;
        }
    }

    /// Points that have a normal.
    pub fn len(&self) -> usize {
        self.count
    }

    /// True when empty (never, after a successful constructor).
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// Nearest target point to `q` within `max_distance` (metres), the search seeded with slot `seed` (a point
    /// near the answer: an ICP pass's last correspondence): (slot, squared distance), `None` beyond the bound.
    pub fn nearest_within(
        &self,
        q: &[f32; 3],
        max_distance: f32,
        seed: usize,
    ) -> Option<(usize, f32)> {
        self.tree
            .nearest_within(q, max_distance * max_distance, Some(seed))
    }

    /// Nearest target point to `q`: (slot, squared distance).
    pub fn nearest(&self, q: &[f32; 3]) -> (usize, f32) {
        self.tree
            .nearest_within(q, f32::INFINITY, None)
            .unwrap_or((0, f32::INFINITY))
    }
}

/// A source point's correspondence slot before it has one.
pub(crate) const NO_MATCH: u32 = u32::MAX;

/// A target that ICP can search: the nearest target point of a query, and each point's position and normal.
pub(crate) trait NearestTarget: Sync {
    /// The nearest target point to `q` (index, squared distance): exact, or with `walk` a local search from
    /// `*last` where the target has one; `*last` becomes the answer, or [`NO_MATCH`]. `None`: nothing near enough
    /// to be found; an exact search may also answer `None` when nothing is nearer than `bound2` (squared). A
    /// `*last` of [`NO_MATCH`] (the first pass, or none last time) asks for an exact search.
    fn find(&self, q: &[f32; 3], last: &mut u32, walk: bool, bound2: f32) -> Option<(usize, f32)>;
    /// Position of point `i`.
    fn point(&self, i: usize) -> [f32; 3];
    /// Unit normal of point `i`.
    fn normal(&self, i: usize) -> Vector3<f32>;
}

impl NearestTarget for IcpTarget {
    fn find(&self, q: &[f32; 3], last: &mut u32, walk: bool, bound2: f32) -> Option<(usize, f32)> {
        let seed = (*last != NO_MATCH).then_some(*last as usize);
        let found = match seed {
            Some(start) if walk => Some(self.walk(self.graph(), q, start)),
            _ => self.tree.nearest_within(q, bound2, seed),
        };
        *last = found.map_or(NO_MATCH, |(j, _)| j as u32);
        found
    }
    fn point(&self, i: usize) -> [f32; 3] {
        self.points[i]
    }
    fn normal(&self, i: usize) -> Vector3<f32> {
        self.normals[i]
    }
}

/// Result of [`point_to_plane`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct IcpResult {
    /// `T_target_source`.
    pub transform: Isometry3<f64>,
    /// Source points with a correspondence within the distance / all source points, at `transform`.
    pub fitness: f64,
    /// RMS point-to-point distance of those correspondences (metres), at `transform`.
    pub rmse: f64,
    /// Number of those correspondences.
    pub inliers: usize,
    /// Gauss–Newton updates applied.
    pub iterations: usize,
    /// The normal-equation matrix Σ w·J·Jᵀ of the final correspondences, over the left perturbation
    /// (rotation ω, translation v) of `transform` in the target frame.
    pub hessian: Matrix6<f64>,
    /// Weighted mean of the squared point-to-plane residuals of those correspondences (m²).
    pub residual_variance: f64,
    /// The point, in the target frame, about which the rotation of the perturbation turns (the origin for
    /// [`point_to_plane`]; the warm start's position for a map-frame target, whose coordinates can be kilometres
    /// from the origin, so that rotation and translation stay apart in the normal equations).
    pub pivot: Vector3<f64>,
}

/// Relative damping that keeps the covariance's inverse defined when a direction has no constraint at all.
const COVARIANCE_EPS: f64 = 1e-12;

impl IcpResult {
    /// Covariance of `transform` over (x, y, z, roll, pitch, yaw) of the target frame: σ²·H⁻¹ over the left
    /// perturbation, with σ² the residual variance (at least `min_variance`, m²), mapped to the position
    /// (dp = v + ω × t) and the small rotation angles (ω). A direction the correspondences do not constrain (a
    /// corridor's axis, an open field's plane) has a near-zero eigenvalue in H and gets a huge variance.
    pub fn covariance(&self, min_variance: f64) -> Matrix6<f64> {
        let mut h = self.hessian;
        let eps = COVARIANCE_EPS * h.trace().max(1.0);
        for i in 0..6 {
            h[(i, i)] += eps;
        }
        let Some(inv) = h.try_inverse() else {
            return Matrix6::identity() * f64::MAX.sqrt();
        };
        let sigma2 = self.residual_variance.max(min_variance);
        let t = self.transform.translation.vector - self.pivot;
        let mut j = Matrix6::zeros();
        // Rows: position, then angles; columns: ω, then v.
        j.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(-t.cross_matrix()));
        j.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&nalgebra::Matrix3::identity());
        j.fixed_view_mut::<3, 3>(3, 0)
            .copy_from(&nalgebra::Matrix3::identity());
        let c = j * inv * j.transpose() * sigma2;
        (c + c.transpose()) * 0.5
    }
}

/// Normal equations and statistics of one correspondence pass.
#[derive(Clone, Copy)]
struct Pass {
    h: Matrix6<f64>,
    g: Vector6<f64>,
    count: usize,
    sse: f64,
    /// Σ w·r² and Σ w of the point-to-plane residuals.
    wrss: f64,
    wsum: f64,
}

impl Pass {
    fn zero() -> Self {
        Self {
            h: Matrix6::zeros(),
            g: Vector6::zeros(),
            count: 0,
            sse: 0.0,
            wrss: 0.0,
            wsum: 0.0,
        }
    }
    fn add(mut self, o: &Self) -> Self {
        self.h += o.h;
        self.g += o.g;
        self.count += o.count;
        self.sse += o.sse;
        self.wrss += o.wrss;
        self.wsum += o.wsum;
        self
    }
}

/// Fixed chunk size so that the floating-point sums do not depend on the thread count.
const CHUNK: usize = 1024;

/// One correspondence pass: exact or, with `walk`, a local search from `prev`; either way `prev` ends up
/// holding every source point's correspondence.
fn pass<T: NearestTarget>(
    source: &[Point3<f64>],
    target: &T,
    t: &Isometry3<f64>,
    p: &IcpParams,
    prev: &mut [u32],
    walk: bool,
    pivot: &Vector3<f64>,
) -> Pass {
    let d2 = (p.max_correspondence_distance * p.max_correspondence_distance) as f32;
    // The rotation as a matrix once per pass (a quaternion per point costs twice the multiplications).
    let rot = t.rotation.to_rotation_matrix().into_inner();
    let tr = t.translation.vector;
    let parts: Vec<Pass> = source
        .par_chunks(CHUNK)
        .zip(prev.par_chunks_mut(CHUNK))
        .map(|(chunk, prev)| {
            let mut acc = Pass::zero();
            // The upper triangle of H, row by row, and g: the normal equations are symmetric.
            let mut h = [0.0f64; 21];
            let mut g = [0.0f64; 6];
            for (s, last) in chunk.iter().zip(prev.iter_mut()) {
                let q = rot * s.coords + tr;
                let qf = [q.x as f32, q.y as f32, q.z as f32];
                let Some((j, dist2)) = target.find(&qf, last, walk, d2 * (1.0 + 1e-6)) else {
                    continue;
                };
                if dist2 > d2 {
                    continue;
                }
                let tp = target.point(j);
                let n = target.normal(j).cast::<f64>();
                let diff = q - Vector3::new(tp[0] as f64, tp[1] as f64, tp[2] as f64);
                let r = n.dot(&diff);
                let w = p.kernel.weight(r);
                acc.count += 1;
                acc.sse += dist2 as f64;
                if w <= 0.0 {
                    continue;
                }
                acc.wrss += w * r * r;
                acc.wsum += w;
                let c = (q - pivot).cross(&n);
                let jac = [c.x, c.y, c.z, n.x, n.y, n.z];
                let mut k = 0;
                for a in 0..6 {
                    let wa = w * jac[a];
                    g[a] += wa * r;
                    for &jb in &jac[a..] {
                        h[k] += wa * jb;
                        k += 1;
                    }
                }
            }
            acc.g = Vector6::from(g);
            let mut k = 0;
            for a in 0..6 {
                for b in a..6 {
                    acc.h[(a, b)] = h[k];
                    acc.h[(b, a)] = h[k];
                    k += 1;
                }
            }
            acc
        })
        .collect();
    parts.iter().fold(Pass::zero(), |a, b| a.add(b))
}

/// Aligns `source` (already transformed by nothing: its own frame) to `target`, starting from `init`
/// (`T_target_source` guess).
pub fn point_to_plane(
    source: &[Point3<f32>],
    target: &IcpTarget,
    init: &Isometry3<f64>,
    params: &IcpParams,
) -> Result<IcpResult, RegistrationError> {
    solve(source, target, init, params, 0.0, Vector3::zeros())
}

/// The Gauss–Newton loop over any [`NearestTarget`]. `damping` > 0 adds `damping · trace(H) / 6` to the
/// diagonal of the normal equations (Levenberg–Marquardt): a direction the geometry does not constrain (a
/// corridor's axis) then moves by almost nothing instead of making the system singular, and the returned
/// `hessian` shows it as a near-zero eigenvalue. 0: plain Gauss–Newton, singular systems are errors. The
/// perturbation's rotation turns about `pivot` (target frame): `T ← Tr(pivot) · exp(δ) · Tr(−pivot) · T`.
pub(crate) fn solve<T: NearestTarget>(
    source: &[Point3<f32>],
    target: &T,
    init: &Isometry3<f64>,
    params: &IcpParams,
    damping: f64,
    pivot: Vector3<f64>,
) -> Result<IcpResult, RegistrationError> {
    check_points("ICP source", source, 3)?;
    if super::not_positive(params.max_correspondence_distance) {
        return Err(RegistrationError::InvalidParameter {
            name: "max_correspondence_distance",
            reason: format!("{} is not positive", params.max_correspondence_distance),
        });
    }
    if let Some(k) = params.kernel.scale()
        && super::not_positive(k)
    {
        return Err(RegistrationError::InvalidParameter {
            name: "kernel",
            reason: format!("scale {k} is not positive"),
        });
    }
    let src: Vec<Point3<f64>> = source.iter().map(|p| p.cast::<f64>()).collect();
    let n = src.len() as f64;
    let mut t = *init;
    let mut iterations = 0;
    let mut prev = vec![NO_MATCH; src.len()];
    let exact_every = match params.correspondence {
        CorrespondenceSearch::KdTree => 1,
        CorrespondenceSearch::GraphWalk { exact_every } => exact_every.max(1),
    };
    let mut cur = pass(&src, target, &t, params, &mut prev, false, &pivot);
    let mut cur_exact = true;
    let need = params.min_correspondences.max(6);
    let stats = |p: &Pass| {
        let fit = p.count as f64 / n;
        let rmse = if p.count > 0 {
            (p.sse / p.count as f64).sqrt()
        } else {
            0.0
        };
        (fit, rmse)
    };
    while iterations < params.max_iterations {
        if cur.count < need {
            return Err(RegistrationError::failed(FailureReason::NoOverlap {
                correspondences: cur.count,
                source_points: src.len(),
            }));
        }
        let mut h = cur.h;
        if damping > 0.0 {
            let lambda = damping * h.trace() / 6.0;
            for i in 0..6 {
                h[(i, i)] += lambda;
            }
        }
        let Some(chol) = h.cholesky() else {
            return Err(RegistrationError::failed(FailureReason::SingularSystem));
        };
        let delta = -chol.solve(&cur.g);
        if !delta.iter().all(|v| v.is_finite()) {
            return Err(RegistrationError::failed(FailureReason::SingularSystem));
        }
        let w = Vector3::new(delta[0], delta[1], delta[2]);
        let v = Vector3::new(delta[3], delta[4], delta[5]);
        let update =
            Isometry3::from_parts(Translation3::from(v), UnitQuaternion::from_scaled_axis(w));
        t = Translation3::from(pivot) * update * Translation3::from(-pivot) * t;
        iterations += 1;
        let before = stats(&cur);
        let walk = !iterations.is_multiple_of(exact_every);
        cur = pass(&src, target, &t, params, &mut prev, walk, &pivot);
        cur_exact = !walk;
        let now = stats(&cur);
        if (before.0 - now.0).abs() < params.relative_fitness
            && (before.1 - now.1).abs() < params.relative_rmse
        {
            break;
        }
        if params.min_update > 0.0 && w.norm() < params.min_update && v.norm() < params.min_update {
            break;
        }
    }
    if !cur_exact {
        cur = pass(&src, target, &t, params, &mut prev, false, &pivot);
    }
    if cur.count < need {
        return Err(RegistrationError::failed(FailureReason::NoOverlap {
            correspondences: cur.count,
            source_points: src.len(),
        }));
    }
    let (fitness, rmse) = stats(&cur);
    Ok(IcpResult {
        transform: t,
        fitness,
        rmse,
        inliers: cur.count,
        iterations,
        hessian: cur.h,
        residual_variance: if cur.wsum > 0.0 {
            cur.wrss / cur.wsum
        } else {
            0.0
        },
        pivot,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Three perpendicular planar patches (a room corner) with known normals.
    fn corner() -> (Vec<Point3<f32>>, Vec<Vector3<f32>>) {
        let mut p = Vec::new();
        let mut n = Vec::new();
        for i in 0..30 {
            for j in 0..30 {
                let (a, b) = (i as f32 * 0.1, j as f32 * 0.1);
                p.push(Point3::new(a, b, 0.0));
                n.push(Vector3::z());
                p.push(Point3::new(a, 0.0, b + 0.05));
                n.push(Vector3::y());
                p.push(Point3::new(0.0, a + 0.05, b + 0.05));
                n.push(Vector3::x());
            }
        }
        (p, n)
    }

    #[test]
    fn converges_on_a_corner_with_every_kernel() {
        let (p, n) = corner();
        let target = IcpTarget::with_normals(&p, &n).expect("target");
        let truth = Isometry3::new(
            Vector3::new(0.1, -0.05, 0.08),
            Vector3::new(0.02, -0.03, 0.05),
        );
        let source: Vec<Point3<f32>> = p
            .iter()
            .map(|q| (truth.inverse() * q.cast::<f64>()).cast::<f32>())
            .collect();
        for kernel in [
            RobustKernel::None,
            RobustKernel::Huber(0.1),
            RobustKernel::Tukey(0.5),
            RobustKernel::Cauchy(0.1),
            RobustKernel::GemanMcClure(0.1),
        ] {
            for correspondence in [
                CorrespondenceSearch::KdTree,
                CorrespondenceSearch::GraphWalk { exact_every: 5 },
            ] {
                let params = IcpParams {
                    kernel,
                    correspondence,
                    ..IcpParams::default()
                };
                let r =
                    point_to_plane(&source, &target, &Isometry3::identity(), &params).expect("icp");
                let err = r.transform.inverse() * truth;
                let case = format!("{kernel:?} {correspondence:?}");
                assert!(err.translation.vector.norm() < 1e-3, "{case}: {err:?}");
                assert!(err.rotation.angle() < 1e-3, "{case}");
                assert!(r.fitness > 0.95, "{case}: fitness {}", r.fitness);
            }
        }
    }

    /// The walk ends at a local minimum of the distance over the graph; started at a point's own nearest
    /// neighbour it stays there, and its reported distance is that point's.
    #[test]
    fn graph_walk_descends_to_the_nearest_point() {
        let (p, n) = corner();
        let target = IcpTarget::with_normals(&p, &n).expect("target");
        let g = target.graph().to_vec();
        assert_eq!(g.len(), target.points.len() * GRAPH_K);
        for (i, q) in target.points.iter().enumerate().step_by(7) {
            if target.normals[i] == Vector3::zeros() {
                continue;
            }
            let off = [q[0] + 0.01, q[1] - 0.01, q[2] + 0.005];
            let (exact, d_exact) = target.nearest(&off);
            let (j, d) = target.walk(&g, &off, exact);
            assert_eq!((j, d), (exact, d_exact), "point {i}");
            // From a graph neighbour the walk still gets down to a point no farther than where it began.
            let start = g[i * GRAPH_K] as usize;
            let (_, d_from) = target.walk(&g, &off, start);
            let t = target.points[start];
            let d_start =
                (t[0] - off[0]).powi(2) + (t[1] - off[1]).powi(2) + (t[2] - off[2]).powi(2);
            assert!(d_from <= d_start && d_from >= d_exact);
        }
    }

    #[test]
    fn identical_clouds_give_identity_and_single_plane_is_singular() {
        let (p, n) = corner();
        let target = IcpTarget::with_normals(&p, &n).expect("target");
        let r = point_to_plane(&p, &target, &Isometry3::identity(), &IcpParams::default())
            .expect("icp");
        assert!(r.transform.translation.vector.norm() < 1e-9);
        assert!(r.rmse < 1e-6);
        let plane: Vec<_> = (0..100)
            .map(|i| Point3::new((i % 10) as f32, (i / 10) as f32, 0.0))
            .collect();
        let normals = vec![Vector3::z(); plane.len()];
        let t = IcpTarget::with_normals(&plane, &normals).expect("target");
        assert!(matches!(
            point_to_plane(&plane, &t, &Isometry3::identity(), &IcpParams::default()),
            Err(RegistrationError::Failed {
                reason: FailureReason::SingularSystem
            })
        ));
    }

    #[test]
    fn bad_inputs_are_specific_errors() {
        let (p, n) = corner();
        let target = IcpTarget::with_normals(&p, &n).expect("target");
        assert!(matches!(
            point_to_plane(
                &p[..2],
                &target,
                &Isometry3::identity(),
                &IcpParams::default()
            ),
            Err(RegistrationError::TooFewPoints { .. })
        ));
        let far: Vec<_> = p
            .iter()
            .map(|q| q + Vector3::new(100.0, 0.0, 0.0))
            .collect();
        assert!(matches!(
            point_to_plane(&far, &target, &Isometry3::identity(), &IcpParams::default()),
            Err(RegistrationError::Failed {
                reason: FailureReason::NoOverlap { .. }
            })
        ));
        let mut nan = p.clone();
        nan[5].y = f32::NAN;
        assert!(matches!(
            point_to_plane(&nan, &target, &Isometry3::identity(), &IcpParams::default()),
            Err(RegistrationError::NonFinitePoint { .. })
        ));
    }
}
