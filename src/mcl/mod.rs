//! The topological Monte Carlo localization of MCL-DLF: particles on the map's nodes, an odometry motion model,
//! an observation model driven by the B map descriptors nearest to the query descriptor, N_eff-triggered
//! resampling and a cluster-aware pose estimate.
//!
//! The filter sees the map only as [`MapNodes`] (positions + descriptor matrix); it never reads files, runs the
//! network or registers scans. Equations and their reference-code quirks: docs/minkunext.md §4.5.

pub mod calibration;
pub mod estimate;
pub mod resample;
pub mod search;

use estimate::{Estimate, estimate_dominant_cluster};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use resample::Resampling;
use search::DescriptorMatrix;
use thiserror::Error;

/// A zero-mean normal distribution of standard deviation `.0`, sampled as `σ · N(0, 1)`: the same numbers as
/// `rand_distr::Normal::new(0, σ)`, without its `Result` (σ comes from validated settings and is never
/// negative here).
#[derive(Clone, Copy)]
struct Gauss(f64);

impl Gauss {
    fn sample(&self, rng: &mut impl Rng) -> f64 {
        self.0 * rng.sample::<f64, _>(rand_distr::StandardNormal)
    }
}

/// Errors of the particle filter.
#[derive(Debug, Error, PartialEq)]
pub enum MclError {
    /// The map has no nodes.
    #[error("the map has no nodes")]
    EmptyMap,
    /// Node positions and descriptors disagree in count.
    #[error("{positions} node positions but {descriptors} descriptors")]
    NodeCountMismatch {
        positions: usize,
        descriptors: usize,
    },
    /// A query descriptor of the wrong length.
    #[error("query descriptor has {got} values, the map's have {want}")]
    DescriptorDim { got: usize, want: usize },
    /// A query descriptor or odometry increment with NaN/Inf.
    #[error("non-finite input: {0}")]
    NonFinite(&'static str),
}

/// The map as the filter sees it: node positions in the map frame, their descriptors, and a k-d tree over the
/// positions.
pub struct MapNodes {
    xy: Vec<[f64; 2]>,
    descriptors: DescriptorMatrix,
    tree: ImmutableKdTree<f64, 2>,
    /// Node `i`'s neighbours (nearest first, `i` included) are `neighbours[offsets[i]..offsets[i + 1]]`.
    neighbour_offsets: Vec<u32>,
    neighbours: Vec<u32>,
    /// Every node within `reach[i]` metres of node `i` is in its neighbour list.
    reach: Vec<f64>,
    /// What a descriptor match means on this map (measured by the map's owner; `None` until attached).
    calibration: Option<calibration::DescriptorCalibration>,
}

/// Radius of the per-node neighbour lists the motion step snaps with, metres: a particle that moved less than
/// half of it from its previous node finds its nearest node in that node's list.
pub const NEIGHBOUR_RADIUS_M: f64 = 4.0;
/// Most neighbours kept per node (dense junctions of many drives); the node's reach shrinks accordingly.
pub const MAX_NEIGHBOURS: usize = 64;

impl std::fmt::Debug for MapNodes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MapNodes")
            .field("nodes", &self.xy.len())
            .field("dim", &self.descriptors.dim())
            .finish()
    }
}

impl MapNodes {
    /// Builds the node set; positions and descriptor rows correspond one to one.
    pub fn new(xy: Vec<[f64; 2]>, descriptors: DescriptorMatrix) -> Result<Self, MclError> {
        if xy.is_empty() {
            return Err(MclError::EmptyMap);
        }
        if xy.len() != descriptors.rows() {
            return Err(MclError::NodeCountMismatch {
                positions: xy.len(),
                descriptors: descriptors.rows(),
            });
        }
        let tree = ImmutableKdTree::new_from_slice(&xy).map_err(|_| MclError::EmptyMap)?;
        let lists: Vec<(Vec<u32>, f64)> = xy
            .par_iter()
            .map(|p| {
                let mut near: Vec<(f64, u32)> = tree
                    .query(p)
                    .within::<SquaredEuclidean<f64>>(NEIGHBOUR_RADIUS_M * NEIGHBOUR_RADIUS_M)
                    .unsorted()
                    .execute()
                    .into_iter()
                    .map(|n| (n.distance, n.item))
                    .collect();
                near.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                let reach = if near.len() > MAX_NEIGHBOURS {
                    // Everything strictly nearer than the first dropped node is kept.
                    let r = near[MAX_NEIGHBOURS].0.sqrt();
                    near.truncate(MAX_NEIGHBOURS);
                    r
                } else {
                    NEIGHBOUR_RADIUS_M
                };
                (near.into_iter().map(|n| n.1).collect(), reach)
            })
            .collect();
        let mut neighbour_offsets = Vec::with_capacity(xy.len() + 1);
        let mut neighbours = Vec::new();
        let mut reach = Vec::with_capacity(xy.len());
        neighbour_offsets.push(0u32);
        for (list, r) in lists {
            neighbours.extend(list);
            neighbour_offsets.push(neighbours.len() as u32);
            reach.push(r);
        }
        Ok(Self {
            xy,
            descriptors,
            tree,
            neighbour_offsets,
            neighbours,
            reach,
            calibration: None,
        })
    }

    /// Attaches the map's descriptor calibration (see [`calibration`]).
    pub fn with_calibration(mut self, c: calibration::DescriptorCalibration) -> Self {
        self.calibration = Some(c);
        self
    }

    /// The map's descriptor calibration, when measured.
    pub fn calibration(&self) -> Option<&calibration::DescriptorCalibration> {
        self.calibration.as_ref()
    }

    /// Nearest node to `p` for a particle previously associated with node `hint`: searched in the hint's
    /// neighbour list when that provably contains the answer (the nearest node m satisfies
    /// |m − hint| ≤ |m − p| + |p − hint| ≤ 2 |p − hint|), else in the k-d tree. Same distance as
    /// [`MapNodes::nearest_node`].
    pub fn nearest_node_from(&self, p: [f64; 2], hint: usize) -> (usize, f64) {
        let [hx, hy] = self.xy[hint];
        // sqrt of the squares, not hypot: libm's overflow-safe hypot was a sixth of the motion step's time, and
        // map coordinates are far from overflowing.
        let d0 = ((p[0] - hx).powi(2) + (p[1] - hy).powi(2)).sqrt();
        if 2.0 * d0 > self.reach[hint] {
            return self.nearest_node(p);
        }
        let list = &self.neighbours
            [self.neighbour_offsets[hint] as usize..self.neighbour_offsets[hint + 1] as usize];
        let mut best = (hint, d0 * d0);
        for &j in list {
            let [x, y] = self.xy[j as usize];
            let d2 = (p[0] - x).powi(2) + (p[1] - y).powi(2);
            if d2 < best.1 {
                best = (j as usize, d2);
            }
        }
        (best.0, best.1.sqrt())
    }

    /// Number of nodes.
    pub fn len(&self) -> usize {
        self.xy.len()
    }

    /// Always false: construction refuses an empty map.
    pub fn is_empty(&self) -> bool {
        self.xy.is_empty()
    }

    /// Position of node `i`.
    pub fn position(&self, i: usize) -> [f64; 2] {
        self.xy[i]
    }

    /// The descriptor matrix.
    pub fn descriptors(&self) -> &DescriptorMatrix {
        &self.descriptors
    }

    /// Nearest node to a position and its distance.
    pub fn nearest_node(&self, p: [f64; 2]) -> (usize, f64) {
        let n = self
            .tree
            .query(&p)
            .nearest_one::<SquaredEuclidean<f64>>()
            .execute();
        (n.item as usize, n.distance.sqrt())
    }

    /// The `k` nearest nodes to a position, nearest first.
    pub fn nearest_nodes(&self, p: [f64; 2], k: usize) -> Vec<usize> {
        match std::num::NonZero::new(k.min(self.len())) {
            None => vec![],
            Some(k) => self
                .tree
                .query(&p)
                .nearest_n::<SquaredEuclidean<f64>>(k)
                .execute()
                .into_iter()
                .map(|n| n.item as usize)
                .collect(),
        }
    }
}

/// One particle: a planar pose and the map node it is associated with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Particle {
    /// Map-frame x, metres.
    pub x: f64,
    /// Map-frame y, metres.
    pub y: f64,
    /// Heading, radians.
    pub theta: f64,
    /// Associated node.
    pub node: u32,
    /// Normalised weight.
    pub weight: f64,
}

/// How particles relate to nodes after each motion step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SnapMode {
    /// Keep the continuous pose; associate the nearest node (sub-node motion is never lost).
    Associate,
    /// Move the particle onto its nearest node.
    Nearest,
    /// The reference code: onto the nearest node, or the second nearest if that is the current one.
    ReferenceNextNode,
}

/// The observation model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ObservationModel {
    /// w(n) = Σ_j exp(−‖P_n − P_j‖² / 2σ_l²) · exp(−(h_j − 1)² / 2σ_m²), h_j = ‖D_q − D_j‖ / ‖D_q − D_1‖:
    /// the B candidates j are weighted by how close their descriptor is to the query's, relative to the best
    /// one, so σ_m is independent of the descriptor's scale.
    Relative,
    /// The reference code: w(n) = Σ_j exp(−‖P_n − P_j‖² / σ_l) · exp(−h_j² / σ_m) with
    /// h_j = ‖D_n − D_j‖ / Σ_j' ‖D_n − D_j'‖ (the node's descriptor against the candidates; σ as plain divisors).
    Reference,
}

/// Motion noise: per step, Gaussian σ proportional to the increment plus an absolute part.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MotionNoise {
    /// σ of the translation as a fraction of its length.
    pub translation_frac: f64,
    /// σ of the heading change as a fraction of its magnitude.
    pub rotation_frac: f64,
    /// σ of the heading change per metre travelled, degrees.
    pub rotation_deg_per_m: f64,
}

impl MotionNoise {
    /// No noise (the reference code).
    pub const NONE: Self = Self {
        translation_frac: 0.0,
        rotation_frac: 0.0,
        rotation_deg_per_m: 0.0,
    };
}

impl Default for MotionNoise {
    fn default() -> Self {
        Self {
            translation_frac: 0.1,
            rotation_frac: 0.1,
            rotation_deg_per_m: 2.0,
        }
    }
}

/// Filter parameters; every field has a default.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct MclParams {
    /// Particles per node at global initialisation.
    pub particles_per_node: usize,
    /// Number B of nearest map descriptors that drive the observation.
    pub b_closest: usize,
    /// σ_l of the position term, metres (plain divisor for the reference model).
    pub sigma_position: f64,
    /// σ_m of the descriptor term.
    pub sigma_descriptor: f64,
    /// Observation model.
    pub observation: ObservationModel,
    /// Node association.
    pub snap: SnapMode,
    /// Motion noise.
    pub motion_noise: MotionNoise,
    /// Resampling scheme.
    pub resampling: Resampling,
    /// Resample when N_eff < this fraction of the particle count.
    pub resample_threshold: f64,
    /// Particles farther than this from every node are off the map and get `off_map_weight`.
    pub max_node_distance: f64,
    /// Likelihood factor of off-map particles.
    pub off_map_weight: f64,
    /// Radius of the dominant cluster used for the estimate, metres.
    pub cluster_radius: f64,
    /// The filter counts as converged when the cluster spread is below this (metres) …
    pub converged_spread: f64,
    /// … and the cluster holds at least this share of the weight.
    pub converged_weight: f64,
    /// Every node's likelihood is raised by this fraction of the update's largest one (a uniform mixture
    /// component): particles away from all B candidates fade instead of vanishing at the first ambiguous scan;
    /// 0 = the paper's pure model.
    pub likelihood_floor: f64,
    /// Seed of the filter's random stream.
    pub seed: u64,
}

impl Default for MclParams {
    fn default() -> Self {
        Self {
            // 4, not the reference's 1: with one random heading per node the cluster often locks onto the
            // reversed heading and drifts backwards along the path (docs/RESULTS.md, tiny world: median coarse
            // error 2.6 m → 1.1 m); the per-node likelihood cost does not grow with it.
            particles_per_node: 4,
            b_closest: 10,
            sigma_position: 2.0,
            sigma_descriptor: 0.1,
            observation: ObservationModel::Relative,
            snap: SnapMode::Associate,
            motion_noise: MotionNoise::default(),
            resampling: Resampling::Systematic,
            resample_threshold: 0.8,
            max_node_distance: 3.0,
            off_map_weight: 1e-3,
            cluster_radius: 5.0,
            converged_spread: 2.0,
            converged_weight: 0.5,
            likelihood_floor: 0.05,
            seed: 0,
        }
    }
}

impl MclParams {
    /// The reference code's settings (σ = 10 as plain divisors, B = 10, no motion noise, next-node snapping,
    /// multinomial resampling).
    pub fn reference() -> Self {
        Self {
            particles_per_node: 1,
            likelihood_floor: 0.0,
            sigma_position: 10.0,
            sigma_descriptor: 10.0,
            observation: ObservationModel::Reference,
            snap: SnapMode::ReferenceNextNode,
            motion_noise: MotionNoise::NONE,
            resampling: Resampling::Multinomial,
            ..Self::default()
        }
    }
}

/// A planar odometry increment in the body frame of the previous pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OdometryDelta {
    /// Forward motion, metres.
    pub dx: f64,
    /// Leftward motion, metres.
    pub dy: f64,
    /// Heading change, radians.
    pub dyaw: f64,
}

impl OdometryDelta {
    /// The increment between two planar odometry poses `(x, y, yaw)`.
    pub fn between(a: (f64, f64, f64), b: (f64, f64, f64)) -> Self {
        let (c, s) = (a.2.cos(), a.2.sin());
        let (wx, wy) = (b.0 - a.0, b.1 - a.1);
        Self {
            dx: c * wx + s * wy,
            dy: -s * wx + c * wy,
            dyaw: crate::geometry::wrap_angle(b.2 - a.2),
        }
    }

    /// Planar length of the increment.
    pub fn distance(&self) -> f64 {
        self.dx.hypot(self.dy)
    }
}

/// Figures of one observation update.
#[derive(Debug, Clone, PartialEq)]
pub struct UpdateStats {
    /// The B retrieved nodes and their descriptor distances to the query, nearest first.
    pub candidates: Vec<(usize, f32)>,
    /// Distinct nodes for which a likelihood was computed.
    pub distinct_nodes: usize,
    /// N_eff after the update (before resampling).
    pub n_eff: f64,
    /// Whether resampling ran.
    pub resampled: bool,
}

/// Position factors of the observation model are skipped beyond this many σ_position (exp(−18) ≈ 1.5e−8).
const POSITION_CUTOFF: f64 = 6.0;

/// Particles per motion-noise stream (and per parallel task) in the motion step.
const MOTION_CHUNK: usize = 4096;

/// The topological particle filter.
pub struct ParticleFilter {
    nodes: std::sync::Arc<MapNodes>,
    params: MclParams,
    particles: Vec<Particle>,
    rng: ChaCha8Rng,
    /// Buffers kept between updates (the resampling target, per-node marks and likelihoods): at 144k particles
    /// and 36k nodes a fresh allocation of each at every update is 7 MB of page faults.
    scratch: Scratch,
}

#[derive(Default)]
struct Scratch {
    spare: Vec<Particle>,
    marked: Vec<bool>,
    likelihood: Vec<f64>,
}

impl ParticleFilter {
    /// A filter over `nodes`, initialised globally.
    pub fn new(nodes: std::sync::Arc<MapNodes>, params: MclParams) -> Self {
        let mut f = Self {
            nodes,
            params,
            particles: Vec::new(),
            rng: ChaCha8Rng::seed_from_u64(params.seed),
            scratch: Scratch::default(),
        };
        f.init_global();
        f
    }

    /// The parameters.
    pub fn params(&self) -> &MclParams {
        &self.params
    }

    /// The particles.
    pub fn particles(&self) -> &[Particle] {
        &self.particles
    }

    /// The node set.
    pub fn nodes(&self) -> &MapNodes {
        &self.nodes
    }

    /// Global (re-)initialisation: `particles_per_node` particles on every node, uniform random headings.
    pub fn init_global(&mut self) {
        let per = self.params.particles_per_node.max(1);
        let n = self.nodes.len() * per;
        let w = 1.0 / n as f64;
        self.particles.clear();
        self.particles.reserve(n);
        for i in 0..self.nodes.len() {
            let [x, y] = self.nodes.xy[i];
            for _ in 0..per {
                let theta = self
                    .rng
                    .random_range(-std::f64::consts::PI..std::f64::consts::PI);
                self.particles.push(Particle {
                    x,
                    y,
                    theta,
                    node: i as u32,
                    weight: w,
                });
            }
        }
    }

    /// Initialisation around a pose hint: `count` particles, Gaussian in position and heading.
    pub fn init_around(
        &mut self,
        x: f64,
        y: f64,
        yaw: f64,
        sigma_xy: f64,
        sigma_yaw: f64,
        count: usize,
    ) {
        let count = count.max(1);
        let nxy = Gauss(sigma_xy.max(1e-9));
        let nyaw = Gauss(sigma_yaw.max(1e-9));
        self.particles.clear();
        for _ in 0..count {
            let (px, py) = (x + nxy.sample(&mut self.rng), y + nxy.sample(&mut self.rng));
            let theta = crate::geometry::wrap_angle(yaw + nyaw.sample(&mut self.rng));
            let (node, _) = self.nodes.nearest_node([px, py]);
            self.particles.push(Particle {
                x: px,
                y: py,
                theta,
                node: node as u32,
                weight: 1.0 / count as f64,
            });
        }
    }

    /// Motion step: moves every particle by the odometry increment (with noise) and re-associates nodes.
    pub fn predict(&mut self, delta: &OdometryDelta) -> Result<(), MclError> {
        if ![delta.dx, delta.dy, delta.dyaw]
            .iter()
            .all(|v| v.is_finite())
        {
            return Err(MclError::NonFinite("odometry increment"));
        }
        let noise = self.params.motion_noise;
        let dist = delta.distance();
        let sd_t = noise.translation_frac * dist;
        let sd_r =
            noise.rotation_frac * delta.dyaw.abs() + noise.rotation_deg_per_m.to_radians() * dist;
        let nt = Gauss(sd_t.max(0.0));
        let nr = Gauss(sd_r.max(0.0));
        // Noise comes from one seeded stream per fixed-size chunk of particles, so the result does not depend on
        // the number of threads.
        let noisy = sd_t > 0.0 || sd_r > 0.0;
        let base_seed: u64 = self.rng.random();
        let nodes = &self.nodes;
        let snap = self.params.snap;
        self.particles
            .par_chunks_mut(MOTION_CHUNK)
            .enumerate()
            .for_each(|(chunk, ps)| {
                let mut rng = ChaCha8Rng::seed_from_u64(
                    base_seed ^ (chunk as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
                );
                for p in ps {
                    let (dx, dy, dyaw) = if noisy {
                        (
                            delta.dx + nt.sample(&mut rng),
                            delta.dy + nt.sample(&mut rng),
                            delta.dyaw + nr.sample(&mut rng),
                        )
                    } else {
                        (delta.dx, delta.dy, delta.dyaw)
                    };
                    let (s, c) = p.theta.sin_cos();
                    p.x += c * dx - s * dy;
                    p.y += s * dx + c * dy;
                    p.theta = crate::geometry::wrap_angle(p.theta + dyaw);
                    match snap {
                        SnapMode::Associate => {
                            p.node = nodes.nearest_node_from([p.x, p.y], p.node as usize).0 as u32
                        }
                        SnapMode::Nearest => {
                            let (n, _) = nodes.nearest_node_from([p.x, p.y], p.node as usize);
                            [p.x, p.y] = nodes.xy[n];
                            p.node = n as u32;
                        }
                        SnapMode::ReferenceNextNode => {
                            let near = nodes.nearest_nodes([p.x, p.y], 2);
                            let n = if near[0] as u32 == p.node && near.len() > 1 {
                                near[1]
                            } else {
                                near[0]
                            };
                            [p.x, p.y] = nodes.xy[n];
                            p.node = n as u32;
                        }
                    }
                }
            });
        Ok(())
    }

    /// The relative model's descriptor factor of each candidate, exp(−h_j²/2σ_m²) with h_j = d_j/d_1 − 1
    /// (empty for the reference model, whose factor depends on the node).
    fn descriptor_terms(&self, cand: &[(usize, f32)]) -> Vec<f64> {
        match self.params.observation {
            ObservationModel::Relative => {
                let best = cand.first().map_or(1.0, |c| c.1.max(1e-12) as f64);
                let two_sm2 = 2.0 * self.params.sigma_descriptor * self.params.sigma_descriptor;
                cand.iter()
                    .map(|&(_, dj)| {
                        let h = dj as f64 / best - 1.0;
                        (-h * h / two_sm2).exp()
                    })
                    .collect()
            }
            ObservationModel::Reference => vec![],
        }
    }

    /// Likelihood of a node given the retrieved candidates. `desc_terms[j]` is candidate j's descriptor factor in
    /// the relative model (it does not depend on the node); position factors below `exp(-POSITION_CUTOFF²/2)` are
    /// skipped (they cannot move a weight that also gets the likelihood floor).
    fn node_likelihood(
        &self,
        node: usize,
        cand: &[(usize, f32)],
        desc_terms: &[f64],
        cand_desc_dist_to_node: Option<&[f32]>,
    ) -> f64 {
        let [nx, ny] = self.nodes.xy[node];
        let p = &self.params;
        let mut w = 0.0;
        match p.observation {
            ObservationModel::Relative => {
                let two_sl2 = 2.0 * p.sigma_position * p.sigma_position;
                let cutoff2 =
                    POSITION_CUTOFF * POSITION_CUTOFF * p.sigma_position * p.sigma_position;
                for (&(j, _), &dt) in cand.iter().zip(desc_terms) {
                    let [jx, jy] = self.nodes.xy[j];
                    let v2 = (nx - jx).powi(2) + (ny - jy).powi(2);
                    if v2 <= cutoff2 {
                        w += (-v2 / two_sl2).exp() * dt;
                    }
                }
            }
            ObservationModel::Reference => {
                // The caller passes the node-to-candidate distances for this model; without them no term applies.
                let d = cand_desc_dist_to_node.unwrap_or_default();
                let sum: f64 = d.iter().map(|&v| v as f64).sum::<f64>().max(1e-12);
                // exp(-v²/σ) below exp(-POSITION_CUTOFF²/2) is skipped, as in the relative model.
                let cutoff2 = 0.5 * POSITION_CUTOFF * POSITION_CUTOFF * p.sigma_position;
                for (&(j, _), &dk) in cand.iter().zip(d) {
                    let [jx, jy] = self.nodes.xy[j];
                    let v2 = (nx - jx).powi(2) + (ny - jy).powi(2);
                    if v2 <= cutoff2 {
                        let h = dk as f64 / sum;
                        w += (-v2 / p.sigma_position).exp() * (-h * h / p.sigma_descriptor).exp();
                    }
                }
            }
        }
        w
    }

    /// The query's B best descriptor matches, nearest first, after checking its length and values.
    fn candidates(&self, query: &[f32]) -> Result<Vec<(usize, f32)>, MclError> {
        let dm = self.nodes.descriptors();
        // One vector, or several (an oriented descriptor's turned copies: the nearest counts).
        if query.is_empty() || !query.len().is_multiple_of(dm.dim()) {
            return Err(MclError::DescriptorDim {
                got: query.len(),
                want: dm.dim(),
            });
        }
        if !query.iter().all(|v| v.is_finite()) {
            return Err(MclError::NonFinite("query descriptor"));
        }
        Ok(dm.nearest(query, self.params.b_closest.max(1)))
    }

    /// The query's matches without an observation step: the weights stay as they are and nothing is resampled
    /// (the localizer holds the particles where the map cannot observe them, see `Localizer::held_prediction`).
    pub fn hold(&self, query: &[f32]) -> Result<UpdateStats, MclError> {
        let candidates = self.candidates(query)?;
        Ok(UpdateStats {
            candidates,
            distinct_nodes: 0,
            n_eff: self.n_eff(),
            resampled: false,
        })
    }

    /// Observation step with the query's global descriptor, then resampling when N_eff is low.
    pub fn update(&mut self, query: &[f32]) -> Result<UpdateStats, MclError> {
        let cand = self.candidates(query)?;
        let dm = self.nodes.descriptors();
        // One likelihood per distinct node, not per particle (marks, not a sort: O(particles + nodes)).
        let mut marked = std::mem::take(&mut self.scratch.marked);
        marked.clear();
        marked.resize(self.nodes.len(), false);
        for p in &self.particles {
            marked[p.node as usize] = true;
        }
        let distinct: Vec<u32> = (0..self.nodes.len() as u32)
            .filter(|&n| marked[n as usize])
            .collect();
        self.scratch.marked = marked;
        let desc_terms = self.descriptor_terms(&cand);
        let node_to_cand: Option<Vec<f32>> = match self.params.observation {
            ObservationModel::Relative => None,
            ObservationModel::Reference => {
                // ‖D_n − D_j‖ for every node n and candidate j in one GEMM against the map matrix itself
                // (B × M, no copy of the map's descriptors), then gathered per distinct node.
                let dim = dm.dim();
                let mut cands = Vec::with_capacity(cand.len() * dim);
                for &(j, _) in &cand {
                    cands.extend_from_slice(dm.row(j));
                }
                let m = dm.rows();
                let all = dm.squared_distances(&cands);
                let b = cand.len();
                let mut out = Vec::with_capacity(distinct.len() * b);
                for &n in &distinct {
                    out.extend((0..b).map(|j| all[j * m + n as usize].sqrt()));
                }
                Some(out)
            }
        };
        let b = cand.len();
        let mut lik = std::mem::take(&mut self.scratch.likelihood);
        lik.clear();
        lik.resize(self.nodes.len(), 0.0);
        let values: Vec<f64> = distinct
            .par_iter()
            .enumerate()
            .map(|(k, &n)| {
                let d = node_to_cand.as_ref().map(|v| &v[k * b..(k + 1) * b]);
                self.node_likelihood(n as usize, &cand, &desc_terms, d)
            })
            .collect();
        let floor =
            self.params.likelihood_floor.max(0.0) * values.iter().copied().fold(0.0, f64::max);
        for (&n, v) in distinct.iter().zip(values) {
            lik[n as usize] = v + floor;
        }
        let max_dist = self.params.max_node_distance;
        let mut total = 0.0;
        for p in &mut self.particles {
            let mut l = lik[p.node as usize];
            if self.params.snap == SnapMode::Associate {
                let [nx, ny] = self.nodes.xy[p.node as usize];
                if (p.x - nx).powi(2) + (p.y - ny).powi(2) > max_dist * max_dist {
                    l *= self.params.off_map_weight;
                }
            }
            p.weight *= l;
            total += p.weight;
        }
        self.scratch.likelihood = lik;
        if !(total > 0.0 && total.is_finite()) {
            // Every particle got zero likelihood: keep them, equally weighted, rather than divide by zero.
            let w = 1.0 / self.particles.len() as f64;
            self.particles.iter_mut().for_each(|p| p.weight = w);
        } else {
            self.particles.iter_mut().for_each(|p| p.weight /= total);
        }
        let n_eff = self.n_eff();
        let resampled = n_eff < self.params.resample_threshold * self.particles.len() as f64;
        if resampled {
            resample::resample_into(
                &self.particles,
                self.params.resampling,
                &mut self.rng,
                &mut self.scratch.spare,
            );
            std::mem::swap(&mut self.particles, &mut self.scratch.spare);
        }
        Ok(UpdateStats {
            candidates: cand,
            distinct_nodes: distinct.len(),
            n_eff,
            resampled,
        })
    }

    /// Effective sample size 1 / Σ w².
    pub fn n_eff(&self) -> f64 {
        1.0 / self
            .particles
            .iter()
            .map(|p| p.weight * p.weight)
            .sum::<f64>()
            .max(f64::MIN_POSITIVE)
    }

    /// The pose estimate from the dominant particle cluster.
    pub fn estimate(&self) -> Estimate {
        estimate_dominant_cluster(
            &self.particles,
            self.params.cluster_radius,
            self.params.converged_spread,
            self.params.converged_weight,
        )
    }
}

#[cfg(test)]
mod tests;
