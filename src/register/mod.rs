//! Fine registration: aligns a source scan to a target scan and returns `T_target_source`.
//!
//! The building blocks, each in its own file and usable alone:
//! - [`icp`]: point-to-plane ICP (Gauss–Newton on SE(3), k-d tree correspondences, robust kernels);
//! - [`fpfh`]: FPFH descriptors (Rusu 2009), the classical no-network local feature;
//! - [`matching`]: mutual-nearest-neighbour feature matching with blocked GEMM distances, any dimension;
//! - [`ransac`]: correspondence RANSAC on 3-point samples with adaptive stopping, seeded and thread-count independent;
//! - [`kabsch`]: closed-form rigid alignment of paired points;
//! - [`local_map`]: a voxel-hashed, incrementally updated target for scan-to-map ICP (tracking);
//! - [`pipeline`]: the variants ([`Method`]) composed from the above: `icp`, `fpfh`, `fpfh+icp`, and
//!   "features supplied by the caller → matching → RANSAC → optional ICP" for the deep-local-feature variants.
//!
//! No file I/O and no dataset conventions here: callers hand in clouds in metres.

pub mod fpfh;
pub mod icp;
pub mod kabsch;
pub mod local_map;
pub mod matching;
mod nn_tree;
pub mod pipeline;
pub mod ransac;

pub use pipeline::{
    IcpSource, IcpTargets, Method, PipelineConfig, Polish, register_clouds, register_features,
    register_icp,
};

use nalgebra::{Isometry3, Point3};
use serde::Serialize;
use std::fmt;

/// Why a registration that got valid input still produced no transform.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub enum FailureReason {
    /// Fewer feature correspondences than a sample needs.
    TooFewCorrespondences {
        /// Correspondences found.
        got: usize,
        /// Correspondences needed.
        need: usize,
    },
    /// The best hypothesis explains too few correspondences / source points.
    TooFewInliers {
        /// Inliers of the best hypothesis.
        got: usize,
        /// Inliers required.
        need: usize,
    },
    /// The points of a sample (or of all points) are collinear or coincident: the rotation is undetermined.
    DegenerateSample,
    /// Every RANSAC sample was degenerate or rejected by the pre-checks.
    NoValidHypothesis {
        /// Hypotheses tried.
        tried: usize,
    },
    /// ICP found no target point within the correspondence distance for enough source points.
    NoOverlap {
        /// Correspondences within the distance.
        correspondences: usize,
        /// Source points.
        source_points: usize,
    },
    /// The ICP normal equations are singular (e.g. all target points on one line or plane-degenerate geometry).
    SingularSystem,
}

impl fmt::Display for FailureReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::TooFewCorrespondences { got, need } => {
                write!(f, "{got} feature correspondences, at least {need} needed")
            }
            Self::TooFewInliers { got, need } => write!(f, "{got} inliers, at least {need} needed"),
            Self::DegenerateSample => {
                write!(f, "degenerate sample: points are collinear or coincident")
            }
            Self::NoValidHypothesis { tried } => {
                write!(f, "all {tried} RANSAC samples were degenerate or rejected")
            }
            Self::NoOverlap {
                correspondences,
                source_points,
            } => write!(
                f,
                "only {correspondences} of {source_points} source points have a target point within the \
                 correspondence distance"
            ),
            Self::SingularSystem => {
                write!(f, "singular ICP normal equations (degenerate geometry)")
            }
        }
    }
}

/// Errors of the registration stage.
#[derive(Debug, thiserror::Error)]
pub enum RegistrationError {
    /// Valid input, but no transform could be estimated.
    #[error("registration failed: {reason}")]
    Failed {
        /// What went wrong.
        reason: FailureReason,
    },
    /// A cloud or point set is too small.
    #[error("{what} has {got} points; at least {need} are needed")]
    TooFewPoints {
        /// Which input.
        what: &'static str,
        /// Points given.
        got: usize,
        /// Points needed.
        need: usize,
    },
    /// A point coordinate is NaN or infinite.
    #[error("{what} contains a non-finite coordinate")]
    NonFinitePoint {
        /// Which input.
        what: &'static str,
    },
    /// A feature value is NaN or infinite.
    #[error("{what}: feature row {row} has a non-finite value")]
    NonFiniteFeature {
        /// Which input.
        what: &'static str,
        /// Row (point index) of the bad value.
        row: usize,
    },
    /// The feature matrix does not have `points × dim` values, or `dim` is 0.
    #[error("{what}: {values} feature values for {points} points of dimension {dim}")]
    FeatureShape {
        /// Which input.
        what: &'static str,
        /// Values given.
        values: usize,
        /// Points given.
        points: usize,
        /// Declared dimension.
        dim: usize,
    },
    /// Source and target features have different dimensions.
    #[error("source features have dimension {source_dim}, target features {target_dim}")]
    DimensionMismatch {
        /// Source dimension.
        source_dim: usize,
        /// Target dimension.
        target_dim: usize,
    },
    /// A parameter is out of range.
    #[error("invalid parameter {name}: {reason}")]
    InvalidParameter {
        /// The parameter.
        name: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// The method needs something the call did not provide (an initial guess, features).
    #[error("method {method} needs {what}")]
    MissingInput {
        /// The method.
        method: &'static str,
        /// What is missing.
        what: &'static str,
    },
}

impl RegistrationError {
    /// Shorthand for [`RegistrationError::Failed`].
    pub fn failed(reason: FailureReason) -> Self {
        Self::Failed { reason }
    }
}

/// Per-point local features: positions in metres and a row-major `len × dim` feature matrix (FPFH: dim 33;
/// MinkUNeXt local features: 48–192).
#[derive(Debug, Clone, PartialEq)]
pub struct Features {
    points: Vec<Point3<f32>>,
    data: Vec<f32>,
    dim: usize,
}

impl Features {
    /// Checks the shape and that every point and value is finite. `what` names the input in errors.
    pub fn new(
        what: &'static str,
        points: Vec<Point3<f32>>,
        data: Vec<f32>,
        dim: usize,
    ) -> Result<Self, RegistrationError> {
        if dim == 0 || data.len() != points.len() * dim {
            return Err(RegistrationError::FeatureShape {
                what,
                values: data.len(),
                points: points.len(),
                dim,
            });
        }
        if points
            .iter()
            .any(|p| !p.coords.iter().all(|v| v.is_finite()))
        {
            return Err(RegistrationError::NonFinitePoint { what });
        }
        if let Some(row) = data
            .chunks_exact(dim)
            .position(|r| !r.iter().all(|v| v.is_finite()))
        {
            return Err(RegistrationError::NonFiniteFeature { what, row });
        }
        Ok(Self { points, data, dim })
    }

    /// Number of points (rows).
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// True when there are no points.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Feature dimension (columns).
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Positions, one per row.
    pub fn points(&self) -> &[Point3<f32>] {
        &self.points
    }

    /// Row-major feature matrix.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// Feature row `i`.
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }

    /// At most `max` rows spread evenly over the rows (rows `⌊k·len/max⌋`, in order), and their indices here;
    /// all rows when `max` is 0 or not below the length.
    pub fn evenly_thinned(&self, max: usize) -> (Features, Vec<u32>) {
        let n = self.len();
        if max == 0 || max >= n {
            return (self.clone(), (0..n as u32).collect());
        }
        let keep: Vec<u32> = (0..max).map(|k| (k * n / max) as u32).collect();
        let points = keep.iter().map(|&i| self.points[i as usize]).collect();
        let mut data = Vec::with_capacity(max * self.dim);
        for &i in &keep {
            data.extend_from_slice(self.row(i as usize));
        }
        (
            Features {
                points,
                data,
                dim: self.dim,
            },
            keep,
        )
    }
}

/// Wall time of each stage of one registration, in milliseconds (0 for stages that did not run).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct StageTimings {
    /// Downsampling and normals.
    pub preprocess_ms: f64,
    /// Feature computation (FPFH; 0 for caller-supplied features).
    pub features_ms: f64,
    /// Feature matching.
    pub matching_ms: f64,
    /// RANSAC.
    pub ransac_ms: f64,
    /// ICP.
    pub icp_ms: f64,
    /// Whole call.
    pub total_ms: f64,
}

/// The outcome of a registration.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Registration {
    /// The transform taking source coordinates to target coordinates.
    pub transform: Isometry3<f64>,
    /// Inlier ratio of the last stage: ICP inliers / source points, or RANSAC inliers / correspondences.
    pub fitness: f64,
    /// RMS distance of the inliers of the last stage (metres).
    pub rmse: f64,
    /// Inliers of the last stage.
    pub inliers: usize,
    /// Iterations of the last stage (ICP iterations or RANSAC hypotheses).
    pub iterations: usize,
    /// Feature correspondences fed to RANSAC (0 for plain ICP).
    pub correspondences: usize,
    /// Time per stage.
    pub timings: StageTimings,
}

/// Checks a point set: at least `need` points, all finite.
pub(crate) fn check_points(
    what: &'static str,
    points: &[Point3<f32>],
    need: usize,
) -> Result<(), RegistrationError> {
    if points.len() < need {
        return Err(RegistrationError::TooFewPoints {
            what,
            got: points.len(),
            need,
        });
    }
    if points
        .iter()
        .any(|p| !p.coords.iter().all(|v| v.is_finite()))
    {
        return Err(RegistrationError::NonFinitePoint { what });
    }
    Ok(())
}

/// Milliseconds since `t`.
pub(crate) fn ms_since(t: std::time::Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// True for NaN, zero and negative values (parameter checks).
pub(crate) fn not_positive(x: f64) -> bool {
    x.is_nan() || x <= 0.0
}
