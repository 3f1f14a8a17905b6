//! Place-recognition networks and descriptors: MinkUNeXt (global descriptors and deep local features) and the
//! classical Scan Context baseline, behind the [`descriptor::PlaceDescriptor`] trait.
//!
//! This layer turns a preprocessed [`crate::cloud::PointCloud`] into vectors; it knows nothing of maps or filters.

pub mod bench;
pub mod config;
pub mod descriptor;
pub mod gelu;
pub mod gem;
pub mod infer;
pub mod layernorm;
pub mod layers;
pub mod minkunext;
pub mod preprocess;
pub mod pth;
pub mod scancontext;
pub mod weights;

pub use config::MinkConfig;
pub use minkunext::{LocalFeatures, MinkUNeXt, Mode, SparseInput, expected_state_dict};
pub use preprocess::{GlobalPreprocess, LocalPreprocess, MinkUNeXtDescriptor, Normalization};

use std::path::PathBuf;
use thiserror::Error;

/// Errors from descriptor computation, weights and checkpoints.
#[derive(Debug, Error)]
pub enum NetError {
    /// The cloud has no points (after preprocessing, if any).
    #[error("empty point cloud: no points left to describe")]
    EmptyCloud,
    /// Too few points or voxels to run the model.
    #[error("too few points: {got} (need at least {need})")]
    TooFewPoints { got: usize, need: usize },
    /// The input holds NaN or infinite coordinates.
    #[error("{count} point(s) with NaN/Inf coordinates; drop them before describing")]
    NonFinite { count: usize },
    /// Weights or checkpoint do not fit the requested architecture.
    #[error("weights do not match the architecture: {0}")]
    ConfigMismatch(String),
    /// A weights or checkpoint file is unreadable or malformed.
    #[error("{path}: {reason}")]
    BadWeights { path: PathBuf, reason: String },
    /// An I/O failure on a named file.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A descriptor's length does not match the descriptor's configuration.
    #[error("descriptor length {got} does not match the configured dimension {expected}")]
    DimMismatch { expected: usize, got: usize },
    /// Every point lies outside the descriptor's range, so nothing is left to describe.
    #[error("none of the {total} point(s) lies within the descriptor's {max_radius} m radius")]
    NoPointsInRange { total: usize, max_radius: f32 },
    /// A descriptor configuration value is unusable (zero bins, a non-positive radius, ...).
    #[error("invalid descriptor configuration: {0}")]
    InvalidConfig(String),
    /// The weights file was made for another architecture configuration than the one requested.
    #[error("{path}: weights are for config `{found}`, but `{requested}` was requested")]
    WrongConfig {
        /// The weights file.
        path: PathBuf,
        /// The config named in its metadata.
        found: String,
        /// The config the caller asked for.
        requested: String,
    },
    /// An unknown configuration name.
    #[error("unknown MinkUNeXt config `{0}` (expected paper, small or tiny)")]
    UnknownConfig(String),
    /// An unknown layer name for local features.
    #[error("unknown layer `{name}` for local features (known: {known})")]
    UnknownLayer {
        /// The requested name.
        name: String,
        /// The names that exist.
        known: String,
    },
    /// A preprocessing parameter is invalid.
    #[error("invalid preprocessing parameter: {0}")]
    BadParameter(String),
    /// Building sparse tensors or kernel maps failed.
    #[error("sparse tensor: {0}")]
    Sparse(#[from] crate::sparse::SparseError),
    /// An error inside the tensor library.
    #[error("tensor error: {0}")]
    Tensor(#[from] candle_core::Error),
}
