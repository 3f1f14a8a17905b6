//! Cross-batch memory: detached embeddings of the most recent training scans, ranked against each new batch.
//!
//! The reference builds batches of 2,048 clouds so that every query meets near-miss negatives; here a batch is
//! a few dozen clouds, and a random batch of that size rarely holds a place that looks like another. Embeddings
//! drift slowly under a small learning rate, so those of the last few thousand scans are close enough to the
//! current model's to serve as extra candidates (Wang et al., "Cross-Batch Memory for Embedding Learning",
//! CVPR 2020). They enter the loss as constants: no gradient flows into them.

use super::TrainError;
use super::tuples::TrainingTuples;
use candle_core::Tensor;
use std::collections::VecDeque;

/// A first-in first-out queue of (training-scan index, embedding).
#[derive(Debug, Clone)]
pub struct CrossBatchMemory {
    capacity: usize,
    dim: usize,
    entries: VecDeque<(usize, Vec<f32>)>,
}

impl CrossBatchMemory {
    /// An empty memory holding at most `capacity` embeddings of `dim` values (capacity 0: always empty).
    pub fn new(capacity: usize, dim: usize) -> Self {
        Self {
            capacity,
            dim,
            entries: VecDeque::with_capacity(capacity),
        }
    }

    /// Embeddings held.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether nothing is held.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Appends the rows of `emb` (B,dim) for the scans `batch`, dropping the oldest beyond capacity.
    pub fn push(&mut self, batch: &[usize], emb: &Tensor) -> Result<(), TrainError> {
        if self.capacity == 0 {
            return Ok(());
        }
        let (b, d) = emb.dims2()?;
        if b != batch.len() || d != self.dim {
            return Err(TrainError::Shape(format!(
                "memory of {}-d embeddings got {b}×{d} for {} scans",
                self.dim,
                batch.len()
            )));
        }
        let rows: Vec<Vec<f32>> = emb.detach().to_dtype(candle_core::DType::F32)?.to_vec2()?;
        for (&i, row) in batch.iter().zip(rows) {
            if self.entries.len() == self.capacity {
                self.entries.pop_front();
            }
            self.entries.push_back((i, row));
        }
        Ok(())
    }

    /// The keys for a batch: its own embeddings followed by the memory's (constants), and the `B × (B+M)`
    /// positive / negative masks. A remembered copy of a batch scan is its positive (same place, another
    /// augmentation, slightly older weights).
    pub fn keys_and_masks(
        &self,
        batch: &[usize],
        emb: &Tensor,
        tuples: &TrainingTuples,
    ) -> Result<(Tensor, Vec<bool>, Vec<bool>), TrainError> {
        let (bp, bn) = tuples.batch_masks(batch);
        if self.entries.is_empty() {
            return Ok((emb.clone(), bp, bn));
        }
        let b = batch.len();
        let m = self.entries.len();
        let k = b + m;
        let mut flat = Vec::with_capacity(m * self.dim);
        for (_, row) in &self.entries {
            flat.extend_from_slice(row);
        }
        let mem = Tensor::from_vec(flat, (m, self.dim), emb.device())?.to_dtype(emb.dtype())?;
        let keys = Tensor::cat(&[emb, &mem], 0)?;
        let (mut pos, mut neg) = (vec![false; b * k], vec![false; b * k]);
        for (qi, &a) in batch.iter().enumerate() {
            pos[qi * k..qi * k + b].copy_from_slice(&bp[qi * b..(qi + 1) * b]);
            neg[qi * k..qi * k + b].copy_from_slice(&bn[qi * b..(qi + 1) * b]);
            for (mj, (s, _)) in self.entries.iter().enumerate() {
                pos[qi * k + b + mj] = *s == a || tuples.is_positive(a, *s);
                neg[qi * k + b + mj] = tuples.is_negative(a, *s);
            }
        }
        Ok((keys, pos, neg))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::tuples::TupleRadii;
    use candle_core::Device;

    #[test]
    fn memory_keeps_the_newest_and_masks_by_place() {
        // Scans 0..6 at 0, 5, 100, 105, 200, 205 m: pairs of positives, every pair a negative of the others.
        let xy: Vec<[f64; 2]> = [0.0, 5.0, 100.0, 105.0, 200.0, 205.0]
            .iter()
            .map(|&x| [x, 0.0])
            .collect();
        let tuples = TrainingTuples::build(&xy, TupleRadii::default());
        let mut mem = CrossBatchMemory::new(3, 2);
        let e = |v: &[f32]| Tensor::from_vec(v.to_vec(), (v.len() / 2, 2), &Device::Cpu).unwrap();
        mem.push(&[0, 2], &e(&[1., 1., 2., 2.])).unwrap();
        mem.push(&[4, 5], &e(&[3., 3., 4., 4.])).unwrap();
        assert_eq!(mem.len(), 3, "capacity bounds the queue");
        // Held now: scans 2, 4, 5 (scan 0 was the oldest).
        let (keys, pos, neg) = mem
            .keys_and_masks(&[1, 3], &e(&[9., 9., 8., 8.]), &tuples)
            .unwrap();
        assert_eq!(keys.dims2().unwrap(), (5, 2));
        let k = 5;
        // Query scan 1 (5 m): batch scan 3 is a negative; remembered 2, 4, 5 are negatives.
        assert_eq!(&pos[..k], &[false, false, false, false, false]);
        assert_eq!(&neg[..k], &[false, true, true, true, true]);
        // Query scan 3 (105 m): remembered scan 2 (100 m) is a positive.
        assert_eq!(&pos[k..], &[false, false, true, false, false]);
        assert_eq!(&neg[k..], &[true, false, false, true, true]);
        let rows: Vec<Vec<f32>> = keys.to_vec2().unwrap();
        assert_eq!(rows[2], vec![2., 2.]);
        assert_eq!(rows[4], vec![4., 4.]);
        assert!(matches!(
            mem.push(&[0], &e(&[1., 1., 2., 2.])),
            Err(TrainError::Shape(_))
        ));
    }

    #[test]
    fn an_empty_or_disabled_memory_leaves_the_batch_alone() {
        let xy = vec![[0.0, 0.0], [5.0, 0.0], [100.0, 0.0]];
        let tuples = TrainingTuples::build(&xy, TupleRadii::default());
        let mut mem = CrossBatchMemory::new(0, 2);
        let e = Tensor::from_vec(vec![0f32; 6], (3, 2), &Device::Cpu).unwrap();
        mem.push(&[0, 1, 2], &e).unwrap();
        assert!(mem.is_empty());
        let (keys, pos, neg) = mem.keys_and_masks(&[0, 1, 2], &e, &tuples).unwrap();
        assert_eq!(keys.dims2().unwrap(), (3, 2));
        assert_eq!((pos, neg), tuples.batch_masks(&[0, 1, 2]));
    }
}
