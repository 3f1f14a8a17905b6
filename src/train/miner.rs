//! Hard-negative mining (as NetVLAD and PointNetVLAD mine them): an index of the current embeddings of every
//! training scan, refreshed every few hundred steps by a forward pass with no graph, from which a batch takes,
//! for each query, the scans the network currently confuses with it: the nearest embeddings among the scans
//! beyond the negative radius. A random 16-scan batch almost never holds those look-alike places a block away.

use super::tuples::TrainingTuples;

/// The embeddings of every training scan (row-major, `dim` columns), and when they were computed.
#[derive(Debug, Clone)]
pub struct HardNegativeMiner {
    dim: usize,
    emb: Vec<f32>,
    /// Optimiser step at which the embeddings were computed.
    pub refreshed_at: usize,
}

impl HardNegativeMiner {
    /// An index of `dim`-long embeddings, empty until [`Self::refresh`].
    pub fn new(dim: usize) -> Self {
        Self {
            dim,
            emb: Vec::new(),
            refreshed_at: 0,
        }
    }

    /// Replaces the embeddings (one row per training scan), computed at optimiser step `step`.
    pub fn refresh(&mut self, emb: Vec<f32>, step: usize) {
        self.emb = emb;
        self.refreshed_at = step;
    }

    /// Overwrites the embeddings of the scans `rows` (`rows.len() × dim`, row-major), e.g. with those a
    /// training batch or a partial refresh just computed; the rest stay as they were. A no-op before the first
    /// refresh; rows out of range or a length mismatch are an error.
    pub fn set_rows(&mut self, rows: &[usize], emb: &[f32]) -> Result<(), super::TrainError> {
        if self.is_empty() {
            return Ok(());
        }
        if emb.len() != rows.len() * self.dim || rows.iter().any(|&r| r >= self.len()) {
            return Err(super::TrainError::Shape(format!(
                "{} values for {} rows of {} (index of {})",
                emb.len(),
                rows.len(),
                self.dim,
                self.len()
            )));
        }
        for (&r, e) in rows.iter().zip(emb.chunks_exact(self.dim)) {
            self.emb[r * self.dim..(r + 1) * self.dim].copy_from_slice(e);
        }
        Ok(())
    }

    /// Number of indexed scans.
    pub fn len(&self) -> usize {
        self.emb.len() / self.dim.max(1)
    }

    /// True before the first refresh.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The embedding of scan `i`.
    pub fn row(&self, i: usize) -> &[f32] {
        &self.emb[i * self.dim..(i + 1) * self.dim]
    }

    /// The `k` negatives of scan `i` (beyond the negative radius) whose embeddings are nearest to scan `i`'s,
    /// nearest first (ties by index). Empty before the first refresh or for an index out of range.
    pub fn hardest_negatives(&self, i: usize, tuples: &TrainingTuples, k: usize) -> Vec<usize> {
        let n = self.len().min(tuples.len());
        if i >= n || k == 0 {
            return Vec::new();
        }
        let q = self.row(i);
        let mut cands: Vec<(f32, usize)> = (0..n)
            .filter(|&j| tuples.is_negative(i, j))
            .map(|j| {
                let d: f32 = q
                    .iter()
                    .zip(self.row(j))
                    .map(|(a, b)| (a - b) * (a - b))
                    .sum();
                (d, j)
            })
            .collect();
        let cmp = |a: &(f32, usize), b: &(f32, usize)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
        if cands.len() > k {
            cands.select_nth_unstable_by(k - 1, cmp);
            cands.truncate(k);
        }
        cands.sort_by(cmp);
        cands.into_iter().map(|c| c.1).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::tuples::TupleRadii;
    use rand::{Rng, SeedableRng};

    #[test]
    fn hardest_negatives_equal_a_brute_force_search_over_all_pairs() {
        // 120 scans on three parallel roads; random 8-d embeddings.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let xy: Vec<[f64; 2]> = (0..120)
            .map(|i| [(i % 40) as f64 * 4.7, (i / 40) as f64 * 40.0])
            .collect();
        let tuples = TrainingTuples::build(&xy, TupleRadii::default());
        let dim = 8;
        let emb: Vec<f32> = (0..120 * dim)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let mut miner = HardNegativeMiner::new(dim);
        assert!(miner.hardest_negatives(0, &tuples, 5).is_empty());
        miner.refresh(emb.clone(), 3);
        for i in [0usize, 17, 59, 119] {
            // Independent computation: every pair's distance in f64, sorted; negatives by geometry.
            let mut all: Vec<(f64, usize)> = (0..120)
                .filter(|&j| {
                    let d = ((xy[i][0] - xy[j][0]).powi(2) + (xy[i][1] - xy[j][1]).powi(2)).sqrt();
                    d > 25.0
                })
                .map(|j| {
                    let d: f64 = (0..dim)
                        .map(|c| (emb[i * dim + c] as f64 - emb[j * dim + c] as f64).powi(2))
                        .sum();
                    (d, j)
                })
                .collect();
            all.sort_by(|a, b| a.0.total_cmp(&b.0));
            let want: Vec<usize> = all.iter().take(7).map(|a| a.1).collect();
            assert_eq!(miner.hardest_negatives(i, &tuples, 7), want, "scan {i}");
        }
        assert!(miner.hardest_negatives(500, &tuples, 3).is_empty());
        assert_eq!(miner.refreshed_at, 3);
    }

    #[test]
    fn set_rows_overwrites_only_the_given_rows_and_checks_sizes() {
        let mut m = HardNegativeMiner::new(2);
        // Before the first refresh there is nothing to overwrite.
        m.set_rows(&[0], &[1.0, 2.0]).unwrap();
        assert!(m.is_empty());
        m.refresh(vec![0.0; 8], 3);
        m.set_rows(&[2, 0], &[5.0, 6.0, 7.0, 8.0]).unwrap();
        assert_eq!(m.row(0), &[7.0, 8.0]);
        assert_eq!(m.row(1), &[0.0, 0.0]);
        assert_eq!(m.row(2), &[5.0, 6.0]);
        assert_eq!(m.row(3), &[0.0, 0.0]);
        assert!(m.set_rows(&[4], &[1.0, 1.0]).is_err());
        assert!(m.set_rows(&[1], &[1.0]).is_err());
    }
}
