//! Sparse voxel tensors for MinkUNeXt: integer coordinates (batch index + x, y, z), quantisation of point clouds,
//! a fast coordinate hash, MinkowskiEngine-compatible kernel maps (stride-1, stride-2 K = 2 and transposed K = 2
//! convolutions) and the fused gather–GEMM–scatter convolution wrapped as a candle custom op.
//!
//! This module knows nothing about networks, weights or point-cloud files; it must not depend on `net` or `cloud`
//! readers. Semantics follow `docs/minkunext.md` §2.

pub mod conv;
pub mod coords;
pub mod kernel_map;

pub use conv::{SparseConvOp, sparse_conv, sparse_conv_backward, sparse_conv_forward};
pub use coords::{Coord, CoordIndex, CoordMap, Quantized, quantize};
pub use kernel_map::{KernelMap, Pyramid, kernel_offsets, strided_map, submanifold_map};

use thiserror::Error;

/// Errors from building sparse tensors and kernel maps.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SparseError {
    /// No points or voxels were given.
    #[error("no points to quantise")]
    Empty,
    /// A point has a NaN or infinite coordinate.
    #[error("point {index} has a non-finite coordinate")]
    NonFinite {
        /// Index of the first offending point.
        index: usize,
    },
    /// The quantisation size is not a positive finite number.
    #[error("quantisation size must be positive and finite, got {0}")]
    BadQuantization(f64),
    /// A voxel coordinate does not fit the packed 18-bit-per-axis key (|c| < 131072) or the batch index range.
    #[error(
        "voxel coordinate {coord:?} out of the supported range (batch 0..1023, |x|,|y|,|z| < 131072)"
    )]
    OutOfRange {
        /// The offending coordinate `[b, x, y, z]`.
        coord: [i64; 4],
    },
    /// The same coordinate occurs twice in a map that must hold unique coordinates.
    #[error("duplicate coordinate {0:?} in a coordinate map")]
    Duplicate([i32; 4]),
    /// A coordinate is not a multiple of the map's tensor stride.
    #[error("coordinate {coord:?} is not a multiple of the tensor stride {stride}")]
    NotOnStride {
        /// The offending coordinate.
        coord: [i32; 4],
        /// The map's tensor stride.
        stride: i32,
    },
    /// Shapes of features, weights and kernel map disagree.
    #[error("shape mismatch: {0}")]
    Shape(String),
}
