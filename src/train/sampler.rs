//! Batches of positive pairs (the MinkUNeXt `BatchSampler` idea): each batch is made of anchors and one positive
//! each, preferring a positive from another drive so that every batch teaches invariance across months.
//!
//! Two ways to pick the anchors of a batch. [`pair_batches`] draws them at random over the whole training set, as
//! the reference does; with a few thousand clouds per batch that brings hard negatives along by chance, but with
//! 16 the negatives are places hundreds of metres away that no descriptor confuses. [`local_batches`] draws the
//! anchors of a batch from one neighbourhood, places a negative radius apart along the same roads: the negatives
//! a small batch sees are then the look-alike neighbours that retrieval actually confuses.

use super::miner::HardNegativeMiner;
use super::tuples::TrainingTuples;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rand::seq::{IndexedRandom, SliceRandom};
use rand::{Rng, SeedableRng};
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
    /// Anchors chained through mined hard negatives ([`mined_batch`]): each further anchor is, with
    /// probability `share`, one of the `top` current hardest negatives of an anchor already in the batch.
    Mined { top: usize, share: f64 },
}

/// One batch of `batch_size` scans (pairs of an anchor and its positive) built from the current embeddings:
/// the first anchor at random; each further anchor, with probability `share`, one of the `top` hardest negatives
/// ([`HardNegativeMiner::hardest_negatives`]) of an anchor already in the batch, else at random. So each query
/// meets the places the network confuses it with, and those places are queries too. Before the miner's first
/// refresh every anchor is random. Same rng state ⇒ same batch.
pub fn mined_batch(
    tuples: &TrainingTuples,
    drive_of: &[usize],
    miner: &HardNegativeMiner,
    batch_size: usize,
    top: usize,
    share: f64,
    rng: &mut ChaCha8Rng,
) -> Vec<usize> {
    let pairs = (batch_size / 2).max(1);
    let anchors: Vec<usize> = (0..tuples.len())
        .filter(|&i| !tuples.positives[i].is_empty())
        .collect();
    let mut batch: Vec<usize> = Vec::with_capacity(pairs * 2);
    let mut in_batch = std::collections::HashSet::new();
    let mut tries = 0;
    while batch.len() < pairs * 2 && tries < 16 * pairs && !anchors.is_empty() {
        tries += 1;
        let fits = |c: usize, in_batch: &std::collections::HashSet<usize>| {
            !tuples.positives[c].is_empty()
                && !in_batch.contains(&c)
                && batch.iter().all(|&b| tuples.is_negative(c, b))
        };
        let mined = if !batch.is_empty() && !miner.is_empty() && rng.random::<f64>() < share {
            let from = batch[2 * rng.random_range(0..batch.len() / 2)];
            let hard: Vec<usize> = miner
                .hardest_negatives(from, tuples, top.max(1) * 4)
                .into_iter()
                .filter(|&c| fits(c, &in_batch))
                .take(top.max(1))
                .collect();
            hard.choose(rng).copied()
        } else {
            None
        };
        let Some(a) = mined.or_else(|| anchors.choose(rng).copied()) else {
            break;
        };
        if !fits(a, &in_batch) {
            continue;
        }
        let Some(p) = pick_positive(tuples, drive_of, a, &in_batch, rng) else {
            continue;
        };
        batch.extend([a, p]);
        in_batch.insert(a);
        in_batch.insert(p);
    }
    batch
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
        // Mined batches are built step by step from the current embeddings; the epoch has as many as random.
        BatchSampler::Random | BatchSampler::Mined { .. } => {
            pair_batches(tuples, drive_of, batch_size, seed)
        }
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
    let Ok(tree) = ImmutableKdTree::<f64, 2>::new_from_slice(&anchor_xy) else {
        return Vec::new();
    };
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
    fn mined_batches_bring_each_anchors_confusers_along() {
        // Two drives over 10 parallel 200 m roads 40 m apart. Embeddings say road r looks like road r + 5.
        let (mut xy, mut drive) = (Vec::new(), Vec::new());
        for d in 0..2 {
            for road in 0..10 {
                for i in 0..50 {
                    xy.push([i as f64 * 4.0 + d as f64, road as f64 * 40.0]);
                    drive.push(d);
                }
            }
        }
        let t = TrainingTuples::build(&xy, TupleRadii::default());
        // Same class: embeddings within 1 of each other (a fixed scatter); other classes 1000 away.
        let emb: Vec<f32> = xy
            .iter()
            .enumerate()
            .flat_map(|(i, p)| {
                let class = (p[1] / 40.0) as usize % 5;
                [class as f32 * 1000.0, ((i * 7919) % 1000) as f32 / 1000.0]
            })
            .collect();
        let mut miner = HardNegativeMiner::new(2);
        miner.refresh(emb, 0);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let (mut confusers, mut pairs) = (0, 0);
        for _ in 0..20 {
            let b = mined_batch(&t, &drive, &miner, 16, 4, 1.0, &mut rng);
            assert_eq!(b.len(), 16);
            let mut s = b.clone();
            s.sort();
            s.dedup();
            assert_eq!(s.len(), 16, "no scan twice in a batch");
            for (k, pair) in b.chunks(2).enumerate() {
                assert!(t.is_positive(pair[0], pair[1]));
                assert_ne!(drive[pair[0]], drive[pair[1]]);
                for other in b.chunks(2).skip(k + 1) {
                    assert!(
                        t.is_negative(pair[0], other[0]),
                        "anchors are mutual negatives"
                    );
                }
                // Anchors after the first come from a look-alike road (5 roads away) of an earlier anchor.
                if k > 0 {
                    pairs += 1;
                    let road = |i: usize| (xy[i][1] / 40.0) as usize;
                    if b.chunks(2)
                        .take(k)
                        .any(|e| road(e[0]) % 5 == road(pair[0]) % 5)
                    {
                        confusers += 1;
                    }
                }
            }
        }
        // Mined anchors share an earlier anchor's look-alike class (unless every confuser conflicts); random
        // anchors (share 0) do only by chance.
        let (mut random_confusers, mut random_pairs) = (0, 0);
        for _ in 0..20 {
            let b = mined_batch(&t, &drive, &miner, 16, 4, 0.0, &mut rng);
            let road = |i: usize| (xy[i][1] / 40.0) as usize;
            for (k, pair) in b.chunks(2).enumerate().skip(1) {
                random_pairs += 1;
                if b.chunks(2)
                    .take(k)
                    .any(|e| road(e[0]) % 5 == road(pair[0]) % 5)
                {
                    random_confusers += 1;
                }
            }
        }
        let (mined, random) = (
            confusers as f64 / pairs as f64,
            random_confusers as f64 / random_pairs as f64,
        );
        assert!(
            mined > 0.95 && random < 0.8,
            "mined {mined}, random {random}"
        );
        let empty = HardNegativeMiner::new(2);
        assert_eq!(
            mined_batch(&t, &drive, &empty, 16, 4, 1.0, &mut rng).len(),
            16
        );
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
