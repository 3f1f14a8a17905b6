//! Batches of positive pairs (the MinkUNeXt `BatchSampler` idea): each batch is made of anchors and one positive
//! each, preferring a positive from another drive so that every batch teaches invariance across months.

use super::tuples::TrainingTuples;
use rand::SeedableRng;
use rand::seq::{IndexedRandom, SliceRandom};
use rand_chacha::ChaCha8Rng;

/// Builds the batches of one epoch: `batch_size` scans each (an even number ≥ 2), anchors in a shuffled order
/// without repetition inside a batch. Scans without positives are never anchors. Same seed ⇒ same batches.
pub fn pair_batches(
    tuples: &TrainingTuples,
    drive_of: &[usize],
    batch_size: usize,
    seed: u64,
) -> Vec<Vec<usize>> {
    assert_eq!(drive_of.len(), tuples.len(), "one drive id per scan");
    let pairs_per_batch = (batch_size / 2).max(1);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut anchors: Vec<usize> = (0..tuples.len())
        .filter(|&i| !tuples.positives[i].is_empty())
        .collect();
    anchors.shuffle(&mut rng);
    let mut batches = Vec::new();
    let mut current: Vec<usize> = Vec::with_capacity(pairs_per_batch * 2);
    let mut in_batch = std::collections::HashSet::new();
    for a in anchors {
        if in_batch.contains(&a) {
            continue;
        }
        let pos = &tuples.positives[a];
        let mut cross: Vec<usize> = pos
            .iter()
            .map(|&p| p as usize)
            .filter(|&p| drive_of[p] != drive_of[a] && !in_batch.contains(&p))
            .collect();
        if cross.is_empty() {
            cross = pos
                .iter()
                .map(|&p| p as usize)
                .filter(|p| !in_batch.contains(p))
                .collect();
        }
        let Some(&p) = cross.choose(&mut rng) else {
            continue;
        };
        current.extend([a, p]);
        in_batch.insert(a);
        in_batch.insert(p);
        if current.len() >= pairs_per_batch * 2 {
            batches.push(std::mem::take(&mut current));
            in_batch.clear();
        }
    }
    if current.len() >= 4 {
        batches.push(current);
    }
    batches
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::tuples::TupleRadii;

    #[test]
    fn batches_hold_cross_drive_pairs_deterministically() {
        // Two drives over the same 200 m line, scans every 2 m.
        let mut xy = Vec::new();
        let mut drive = Vec::new();
        for d in 0..2 {
            for i in 0..100 {
                xy.push([i as f64 * 2.0 + d as f64 * 0.5, 0.0]);
                drive.push(d);
            }
        }
        let t = TrainingTuples::build(&xy, TupleRadii::default());
        let a = pair_batches(&t, &drive, 16, 7);
        let b = pair_batches(&t, &drive, 16, 7);
        assert_eq!(a, b);
        assert_ne!(a, pair_batches(&t, &drive, 16, 8));
        assert!(a.len() >= 10);
        for batch in &a {
            assert!(batch.len() <= 16 && batch.len() % 2 == 0);
            let mut s = batch.clone();
            s.sort();
            s.dedup();
            assert_eq!(s.len(), batch.len(), "no scan twice in a batch");
            for pair in batch.chunks(2) {
                assert!(t.is_positive(pair[0], pair[1]));
                assert_ne!(
                    drive[pair[0]], drive[pair[1]],
                    "positive from the other drive"
                );
            }
        }
    }
}
