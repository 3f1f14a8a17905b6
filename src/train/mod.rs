//! Training MinkUNeXt on mapping drives: training tuples from ground-truth poses, the losses, augmentation and
//! the retrieval evaluation (recall@N).
//!
//! The pieces here are independent of the network's internals: losses take an embedding tensor, tuples take
//! positions, recall takes descriptor matrices. The training loop that ties them to the network lives beside them.

pub mod augment;
pub mod cache;
pub mod evaluate;
pub mod loss;
pub mod memory;
pub mod miner;
pub mod multistage;
pub mod optim;
pub mod plot;
pub mod proxies;
pub mod recall;
mod run;
pub mod sampler;
pub mod trainer;
pub mod tuples;

use thiserror::Error;

/// Errors of the training pipeline.
#[derive(Debug, Error)]
pub enum TrainError {
    /// A loss or step got inputs of inconsistent sizes.
    #[error("shape mismatch: {0}")]
    Shape(String),
    /// No query in the batch has both a positive and a negative.
    #[error("no valid training tuples in the batch")]
    NoValidTuples,
    /// Reading or preparing the training data failed.
    #[error("training data: {0}")]
    Data(String),
    /// An error inside the tensor library.
    #[error("tensor error: {0}")]
    Tensor(#[from] candle_core::Error),
}
