//! Batches of positive pairs (the MinkUNeXt `BatchSampler` idea): each batch is made of anchors and one positive
//! each, preferring a positive from another drive so that every batch teaches invariance across months.
//!
//! Two ways to pick the anchors of a batch. [`pair_batches`] draws them at random over the whole training set, as
//! the reference does; with a few thousand clouds per batch that brings hard negatives along by chance, but with
//! 16 the negatives are places hundreds of metres away that no descriptor confuses. [`local_batches`] draws the
//! anchors of a batch from one neighbourhood, places a negative radius apart along the same roads: the negatives
//! a small batch sees are then the look-alike neighbours that retrieval actually confuses.

use super::tuples::TrainingTuples;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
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
        let Some(p) = pick_positive(tuples, drive_of, a, &in_batch, &mut rng) else {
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

/// A random positive of anchor `a` not yet in the batch, from another drive where there is one.
fn pick_positive(
    tuples: &TrainingTuples,
    drive_of: &[usize],
    a: usize,
    in_batch: &std::collections::HashSet<usize>,
    rng: &mut ChaCha8Rng,
) -> Option<usize> {
    let free = |cross: bool| -> Vec<usize> {
        tuples.positives[a]
            .iter()
            .map(|&p| p as usize)
            .filter(|&p| (!cross || drive_of[p] != drive_of[a]) && !in_batch.contains(&p))
            .collect()
    };
    let mut cands = free(true);
    if cands.is_empty() {
        cands = free(false);
    }
    cands.choose(rng).copied()
}

/// How the anchors of a batch are chosen.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum BatchSampler {
    /// Anchors at random over the whole training set ([`pair_batches`]).
    Random,
    /// Anchors from one neighbourhood of this radius, metres ([`local_batches`]).
    Local { radius_m: f64 },
}

/// The batches of one epoch for the chosen sampler.
pub fn batches(
    sampler: BatchSampler,
    tuples: &TrainingTuples,
    xy: &[[f64; 2]],
    drive_of: &[usize],
    batch_size: usize,
    seed: u64,
) -> Vec<Vec<usize>> {
    match sampler {
        BatchSampler::Random => pair_batches(tuples, drive_of, batch_size, seed),
        BatchSampler::Local { radius_m } => {
            local_batches(tuples, xy, drive_of, batch_size, radius_m, seed)
        }
    }
}

/// Builds the batches of one epoch from neighbourhoods: each batch starts at an anchor not yet used as a batch
/// seed (shuffled order), then takes further anchors among the scans within `radius_m` of it, each at least the
/// negative radius from every anchor already taken, so that the places of a batch are mutual negatives; each
/// anchor brings one positive, from another drive where there is one. A neighbourhood with too few places is
/// topped up with anchors from anywhere. As many batches as [`pair_batches`] makes, so an epoch costs the same.
/// Same seed ⇒ same batches.
pub fn local_batches(
    tuples: &TrainingTuples,
    xy: &[[f64; 2]],
    drive_of: &[usize],
    batch_size: usize,
    radius_m: f64,
    seed: u64,
) -> Vec<Vec<usize>> {
    assert_eq!(drive_of.len(), tuples.len(), "one drive id per scan");
    assert_eq!(xy.len(), tuples.len(), "one position per scan");
    let pairs_per_batch = (batch_size / 2).max(1);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut anchors: Vec<usize> = (0..tuples.len())
        .filter(|&i| !tuples.positives[i].is_empty())
        .collect();
    if anchors.len() < 2 {
        return Vec::new();
    }
    anchors.shuffle(&mut rng);
    let n_batches = anchors.len() / pairs_per_batch;
    let anchor_xy: Vec<[f64; 2]> = anchors.iter().map(|&i| xy[i]).collect();
    let tree: ImmutableKdTree<f64, 2> =
        ImmutableKdTree::new_from_slice(&anchor_xy).expect("k-d tree of a non-empty anchor set");
    let neg2 = tuples.radii.neg_radius * tuples.radii.neg_radius;
    let far_enough = |taken: &[usize], c: usize| {
        taken.iter().all(|&a| {
            let (dx, dy) = (xy[a][0] - xy[c][0], xy[a][1] - xy[c][1]);
            dx * dx + dy * dy >= neg2
        })
    };
    let mut out = Vec::with_capacity(n_batches);
    for b in 0..n_batches {
        let seed_anchor = anchors[b];
        let mut near: Vec<usize> = tree
            .query(&xy[seed_anchor])
            .within::<SquaredEuclidean<f64>>(radius_m * radius_m)
            .unsorted()
            .execute()
            .into_iter()
            .map(|n| anchors[n.item as usize])
            .collect();
        near.sort_unstable();
        near.shuffle(&mut rng);
        let mut taken = vec![seed_anchor];
        for c in near {
            if taken.len() >= pairs_per_batch {
                break;
            }
            if far_enough(&taken, c) {
                taken.push(c);
            }
        }
        // Top up from anywhere (another site or district is still a negative).
        let mut tries = 0;
        while taken.len() < pairs_per_batch && tries < 64 * pairs_per_batch {
            tries += 1;
            let Some(&c) = anchors.choose(&mut rng) else {
                break;
            };
            if far_enough(&taken, c) {
                taken.push(c);
            }
        }
        let mut batch = Vec::with_capacity(taken.len() * 2);
        let mut in_batch: std::collections::HashSet<usize> = taken.iter().copied().collect();
        for &a in &taken {
            if let Some(p) = pick_positive(tuples, drive_of, a, &in_batch, &mut rng) {
                batch.extend([a, p]);
                in_batch.insert(p);
            }
        }
        if batch.len() >= 4 {
            out.push(batch);
        }
    }
    out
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

    #[test]
    fn local_batches_hold_mutually_negative_neighbouring_places() {
        // Two drives over 20 parallel 200 m roads 30 m apart, scans every 2 m.
        let mut xy = Vec::new();
        let mut drive = Vec::new();
        for d in 0..2 {
            for road in 0..20 {
                for i in 0..100 {
                    xy.push([i as f64 * 2.0 + d as f64 * 0.5, road as f64 * 30.0]);
                    drive.push(d);
                }
            }
        }
        let t = TrainingTuples::build(&xy, TupleRadii::default());
        let a = local_batches(&t, &xy, &drive, 16, 100.0, 3);
        assert_eq!(a, local_batches(&t, &xy, &drive, 16, 100.0, 3));
        assert_ne!(a, local_batches(&t, &xy, &drive, 16, 100.0, 4));
        let random = pair_batches(&t, &drive, 16, 3);
        assert!(a.len() + 2 >= random.len() && a.len() <= random.len() + 2);
        let spread = |batch: &[usize]| {
            let anchors: Vec<[f64; 2]> = batch.chunks(2).map(|p| xy[p[0]]).collect();
            let mut m: f64 = 0.0;
            for p in &anchors {
                for q in &anchors {
                    m = m.max(((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt());
                }
            }
            m
        };
        let (mut local_spread, mut random_spread) = (Vec::new(), Vec::new());
        for batch in &a {
            let mut s = batch.clone();
            s.sort();
            s.dedup();
            assert_eq!(s.len(), batch.len(), "no scan twice in a batch");
            for (i, pair) in batch.chunks(2).enumerate() {
                assert!(t.is_positive(pair[0], pair[1]));
                assert_ne!(
                    drive[pair[0]], drive[pair[1]],
                    "positive from the other drive"
                );
                for other in batch.chunks(2).skip(i + 1) {
                    let (p, q) = (xy[pair[0]], xy[other[0]]);
                    let d = ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt();
                    assert!(d >= 25.0, "anchors of a batch are mutual negatives ({d} m)");
                }
            }
            local_spread.push(spread(batch));
        }
        for batch in &random {
            random_spread.push(spread(batch));
        }
        local_spread.sort_by(f64::total_cmp);
        random_spread.sort_by(f64::total_cmp);
        let (lm, rm) = (
            local_spread[local_spread.len() / 2],
            random_spread[random_spread.len() / 2],
        );
        // 8 places 25 m apart fit within 100 m of any scan: the batch stays in its neighbourhood.
        assert!(
            lm <= 200.0 && rm > 300.0,
            "median spread local {lm} m, random {rm} m"
        );
    }
}
