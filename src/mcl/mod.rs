//! The topological Monte Carlo localization of MCL-DLF: particles on the map's nodes, an odometry motion model,
//! an observation model driven by the B map descriptors nearest to the query descriptor, N_eff-triggered
//! resampling and a cluster-aware pose estimate.
//!
//! The filter sees the map only as [`MapNodes`] (positions + descriptor matrix); it never reads files, runs the
//! network or registers scans. Equations and their reference-code quirks: docs/minkunext.md §4.5.

pub mod estimate;
pub mod resample;
pub mod search;

use estimate::{Estimate, estimate_dominant_cluster};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use resample::Resampling;
use search::DescriptorMatrix;
use thiserror::Error;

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
}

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
        Ok(Self {
            xy,
            descriptors,
            tree,
        })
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

/// The topological particle filter.
pub struct ParticleFilter {
    nodes: std::sync::Arc<MapNodes>,
    params: MclParams,
    particles: Vec<Particle>,
    rng: ChaCha8Rng,
}

impl ParticleFilter {
    /// A filter over `nodes`, initialised globally.
    pub fn new(nodes: std::sync::Arc<MapNodes>, params: MclParams) -> Self {
        let mut f = Self {
            nodes,
            params,
            particles: Vec::new(),
            rng: ChaCha8Rng::seed_from_u64(params.seed),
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
        let nxy = Normal::new(0.0, sigma_xy.max(1e-9)).expect("finite sigma");
        let nyaw = Normal::new(0.0, sigma_yaw.max(1e-9)).expect("finite sigma");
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
        let nt = Normal::new(0.0, sd_t.max(0.0)).expect("finite sigma");
        let nr = Normal::new(0.0, sd_r.max(0.0)).expect("finite sigma");
        // Noise is drawn sequentially (one seeded stream), the geometry and node lookups run in parallel.
        let noisy = sd_t > 0.0 || sd_r > 0.0;
        let increments: Vec<(f64, f64, f64)> = (0..self.particles.len())
            .map(|_| {
                if noisy {
                    let (a, b, c) = (
                        nt.sample(&mut self.rng),
                        nt.sample(&mut self.rng),
                        nr.sample(&mut self.rng),
                    );
                    (delta.dx + a, delta.dy + b, delta.dyaw + c)
                } else {
                    (delta.dx, delta.dy, delta.dyaw)
                }
            })
            .collect();
        let nodes = &self.nodes;
        let snap = self.params.snap;
        self.particles
            .par_iter_mut()
            .zip(increments.par_iter())
            .for_each(|(p, &(dx, dy, dyaw))| {
                let (c, s) = (p.theta.cos(), p.theta.sin());
                p.x += c * dx - s * dy;
                p.y += s * dx + c * dy;
                p.theta = crate::geometry::wrap_angle(p.theta + dyaw);
                match snap {
                    SnapMode::Associate => p.node = nodes.nearest_node([p.x, p.y]).0 as u32,
                    SnapMode::Nearest => {
                        let (n, _) = nodes.nearest_node([p.x, p.y]);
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
            });
        Ok(())
    }

    /// Likelihood of a node given the retrieved candidates.
    fn node_likelihood(
        &self,
        node: usize,
        cand: &[(usize, f32)],
        cand_desc_dist_to_node: Option<&[f32]>,
    ) -> f64 {
        let [nx, ny] = self.nodes.xy[node];
        let p = &self.params;
        let mut w = 0.0;
        match p.observation {
            ObservationModel::Relative => {
                let best = cand[0].1.max(1e-12) as f64;
                let two_sl2 = 2.0 * p.sigma_position * p.sigma_position;
                let two_sm2 = 2.0 * p.sigma_descriptor * p.sigma_descriptor;
                for &(j, dj) in cand {
                    let [jx, jy] = self.nodes.xy[j];
                    let v2 = (nx - jx).powi(2) + (ny - jy).powi(2);
                    let h = dj as f64 / best - 1.0;
                    w += (-v2 / two_sl2).exp() * (-h * h / two_sm2).exp();
                }
            }
            ObservationModel::Reference => {
                let d = cand_desc_dist_to_node
                    .expect("reference model needs node-to-candidate distances");
                let sum: f64 = d.iter().map(|&v| v as f64).sum::<f64>().max(1e-12);
                for (k, &(j, _)) in cand.iter().enumerate() {
                    let [jx, jy] = self.nodes.xy[j];
                    let v2 = (nx - jx).powi(2) + (ny - jy).powi(2);
                    let h = d[k] as f64 / sum;
                    w += (-v2 / p.sigma_position).exp() * (-h * h / p.sigma_descriptor).exp();
                }
            }
        }
        w
    }

    /// Observation step with the query's global descriptor, then resampling when N_eff is low.
    pub fn update(&mut self, query: &[f32]) -> Result<UpdateStats, MclError> {
        let dm = self.nodes.descriptors();
        if query.len() != dm.dim() {
            return Err(MclError::DescriptorDim {
                got: query.len(),
                want: dm.dim(),
            });
        }
        if !query.iter().all(|v| v.is_finite()) {
            return Err(MclError::NonFinite("query descriptor"));
        }
        let cand = dm.nearest(query, self.params.b_closest.max(1));
        // One likelihood per distinct node, not per particle.
        let mut distinct: Vec<u32> = self.particles.iter().map(|p| p.node).collect();
        distinct.sort_unstable();
        distinct.dedup();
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
        let mut lik = vec![0.0f64; self.nodes.len()];
        let values: Vec<f64> = distinct
            .par_iter()
            .enumerate()
            .map(|(k, &n)| {
                let d = node_to_cand.as_ref().map(|v| &v[k * b..(k + 1) * b]);
                self.node_likelihood(n as usize, &cand, d)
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
                if (p.x - nx).hypot(p.y - ny) > max_dist {
                    l *= self.params.off_map_weight;
                }
            }
            p.weight *= l;
            total += p.weight;
        }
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
            self.particles =
                resample::resample(&self.particles, self.params.resampling, &mut self.rng);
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
