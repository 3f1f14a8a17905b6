//! What a descriptor match means on this map, measured on the map itself: the distance between descriptors of
//! the same place seen on two different mapping drives (true revisits), and the distance from a node to its
//! nearest look-alike far away (the best match an unmapped or misplaced scan finds). A threshold between them
//! is what "place recognition agrees" means for this map, its descriptor and its sensor, instead of a number
//! tuned on one simulated world.
//!
//! Pure: node positions, drive indices and the descriptor matrix in, sorted distances out.

use super::search::DescriptorMatrix;
use rayon::prelude::*;

/// A true revisit: a node of another drive within this distance, metres (nodes lie about 1 m apart).
pub const TRUE_RADIUS_M: f64 = 2.0;
/// A look-alike: a node at least this far away, metres (the training's negative radius).
pub const FALSE_RADIUS_M: f64 = 25.0;
/// Nodes sampled for the calibration, at most (evenly spread over the map's node order).
pub const MAX_SAMPLES: usize = 1500;
/// Look-alikes of one node are at least this far from each other, metres: the next-best match elsewhere, not
/// the same place seen by another drive or one node along.
pub const LOOKALIKE_SEPARATION_M: f64 = 10.0;
/// Sampled nodes per distance block (one `block × nodes` GEMM at a time).
const BLOCK: usize = 64;

/// Sorted descriptor distances of true revisits and of look-alikes on one map.
#[derive(Debug, Clone, PartialEq)]
pub struct DescriptorCalibration {
    /// Each sampled node's distance to its best match among the other drives' nodes within
    /// [`TRUE_RADIUS_M`], ascending (empty for a single-drive map).
    pub true_distances: Vec<f32>,
    /// Each sampled node's distance to its best match beyond [`FALSE_RADIUS_M`], ascending.
    pub false_distances: Vec<f32>,
}

/// Quantile `q` ∈ [0, 1] of ascending values (nearest rank); `None` when empty.
fn quantile(sorted: &[f32], q: f64) -> Option<f32> {
    if sorted.is_empty() {
        return None;
    }
    let i = (q.clamp(0.0, 1.0) * (sorted.len() - 1) as f64).round() as usize;
    Some(sorted[i])
}

/// Share of ascending values at or below `t`.
fn share_at_most(sorted: &[f32], t: f32) -> Option<f64> {
    (!sorted.is_empty()).then(|| sorted.partition_point(|&v| v <= t) as f64 / sorted.len() as f64)
}

impl DescriptorCalibration {
    /// Measures the map: `xy` and `drive` per node, `descriptors` one row per node.
    pub fn measure(xy: &[[f64; 2]], drive: &[u32], descriptors: &DescriptorMatrix) -> Self {
        let pairs = sample_pairs(xy, drive, descriptors, MAX_SAMPLES, 1);
        let mut true_distances: Vec<f32> = pairs
            .iter()
            .filter_map(|p| p.revisit.map(|m| m.1))
            .collect();
        let mut false_distances: Vec<f32> = pairs
            .iter()
            .filter_map(|p| p.lookalikes.first().map(|m| m.1))
            .collect();
        true_distances.sort_by(f32::total_cmp);
        false_distances.sort_by(f32::total_cmp);
        Self {
            true_distances,
            false_distances,
        }
    }

    /// The largest distance that still counts as a match when at most `false_accept` of the look-alikes may
    /// pass (the look-alikes' `false_accept` quantile); `None` when the map has no look-alike pairs (a map
    /// smaller than [`FALSE_RADIUS_M`]).
    pub fn threshold(&self, false_accept: f64) -> Option<f32> {
        quantile(&self.false_distances, false_accept)
    }

    /// Share of the true revisits that a threshold keeps (`None` without revisits).
    pub fn true_accept(&self, threshold: f32) -> Option<f64> {
        share_at_most(&self.true_distances, threshold)
    }

    /// Share of the look-alikes that a threshold keeps.
    pub fn false_accept(&self, threshold: f32) -> Option<f64> {
        share_at_most(&self.false_distances, threshold)
    }

    /// Quantile of the true-revisit distances.
    pub fn true_quantile(&self, q: f64) -> Option<f32> {
        quantile(&self.true_distances, q)
    }

    /// Quantile of the look-alike distances.
    pub fn false_quantile(&self, q: f64) -> Option<f32> {
        quantile(&self.false_distances, q)
    }
}

/// One sampled node and its best matches: `(node, descriptor distance)`.
#[derive(Debug, Clone, PartialEq)]
pub struct PairSample {
    /// The sampled node.
    pub query: usize,
    /// The best-matching node of another drive within [`TRUE_RADIUS_M`] (a true revisit).
    pub revisit: Option<(usize, f32)>,
    /// The best-matching nodes at least [`FALSE_RADIUS_M`] away (the look-alikes a misplaced scan finds), best
    /// first, each at least [`LOOKALIKE_SEPARATION_M`] from the others.
    pub lookalikes: Vec<(usize, f32)>,
}

/// Up to `max_samples` nodes, evenly spread over the node order, each with its best true revisit and its best
/// `lookalikes` look-alikes (the pairs both the descriptor and the fine-stage calibrations measure).
pub fn sample_pairs(
    xy: &[[f64; 2]],
    drive: &[u32],
    descriptors: &DescriptorMatrix,
    max_samples: usize,
    lookalikes: usize,
) -> Vec<PairSample> {
    let n = xy.len().min(drive.len()).min(descriptors.rows());
    let samples: Vec<usize> = if n <= max_samples {
        (0..n).collect()
    } else {
        (0..max_samples).map(|k| k * n / max_samples).collect()
    };
    samples
        .par_chunks(BLOCK)
        .flat_map_iter(|block| {
            let mut rows = Vec::with_capacity(block.len() * descriptors.dim());
            for &i in block {
                rows.extend_from_slice(descriptors.row(i));
            }
            let d2 = descriptors.squared_distances(&rows);
            let cols = descriptors.rows();
            block
                .iter()
                .enumerate()
                .map(|(b, &i)| {
                    let d = &d2[b * cols..(b + 1) * cols];
                    best_pairs(i, d, &xy[..n], &drive[..n], lookalikes)
                })
                .collect::<Vec<_>>()
        })
        .collect()
}

/// Node `i`'s best true revisit and its `k` best look-alikes, from its squared distances to every node.
fn best_pairs(i: usize, d2: &[f32], xy: &[[f64; 2]], drive: &[u32], k: usize) -> PairSample {
    let mut t = (f32::INFINITY, 0);
    let mut far: Vec<(f32, usize)> = Vec::new();
    let planar2 = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2);
    for (j, &d) in d2.iter().enumerate().take(xy.len()) {
        let g2 = planar2(xy[j], xy[i]);
        if drive[j] != drive[i] && g2 <= TRUE_RADIUS_M * TRUE_RADIUS_M {
            if d < t.0 {
                t = (d, j);
            }
        } else if g2 >= FALSE_RADIUS_M * FALSE_RADIUS_M && d.is_finite() {
            far.push((d, j));
        }
    }
    far.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let mut lookalikes: Vec<(usize, f32)> = Vec::with_capacity(k);
    for (d, j) in far {
        if lookalikes.len() >= k {
            break;
        }
        let apart = lookalikes
            .iter()
            .all(|&(m, _)| planar2(xy[m], xy[j]) >= LOOKALIKE_SEPARATION_M.powi(2));
        if apart {
            lookalikes.push((j, d.max(0.0).sqrt()));
        }
    }
    PairSample {
        query: i,
        revisit: t.0.is_finite().then(|| (t.1, t.0.max(0.0).sqrt())),
        lookalikes,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two drives along a line; descriptors encode the position (so true revisits are near in descriptor
    /// space) plus a per-drive offset, and the far end repeats the start (a look-alike).
    fn line_map() -> (Vec<[f64; 2]>, Vec<u32>, DescriptorMatrix) {
        let (mut xy, mut drive, mut data) = (vec![], vec![], vec![]);
        for d in 0..2u32 {
            for k in 0..100 {
                let x = k as f64;
                xy.push([x, 0.0]);
                drive.push(d);
                // Place signature: a half turn over 60 m, repeated, so x and x + 60 look alike but for one
                // feature (0.3), plus a per-drive offset (0.05).
                let phase = (x % 60.0) as f32 / 60.0 * std::f32::consts::PI;
                let far_end = if x >= 60.0 { 0.3 } else { 0.0 };
                data.extend_from_slice(&[phase.cos(), phase.sin(), 0.05 * d as f32, far_end]);
            }
        }
        (xy, drive, DescriptorMatrix::new(data, 4))
    }

    #[test]
    fn true_revisits_are_nearer_than_look_alikes() {
        let (xy, drive, dm) = line_map();
        let c = DescriptorCalibration::measure(&xy, &drive, &dm);
        assert_eq!(c.true_distances.len(), 200);
        assert_eq!(c.false_distances.len(), 200);
        // A revisit differs by the drive offset only (0.05, up to the 1 m position term).
        let median_true = c.true_quantile(0.5).unwrap();
        assert!((0.049..0.06).contains(&median_true), "{median_true}");
        // The best match ≥ 25 m away is the look-alike about 60 m away (0.3 off) for most nodes; nodes at 40–60 m
        // have none and match a place further along the half turn.
        let t = c.threshold(0.01).unwrap();
        assert!((0.29..0.31).contains(&t), "{t}");
        assert!((0.29..0.31).contains(&c.false_quantile(0.5).unwrap()));
        assert!(c.false_quantile(1.0).unwrap() > 0.8);
        assert_eq!(c.true_accept(t), Some(1.0));
        assert_eq!(c.false_accept(0.29), Some(0.0));
    }

    #[test]
    fn thresholds_and_shares_follow_the_sorted_values() {
        let c = DescriptorCalibration {
            true_distances: vec![0.1, 0.2, 0.3, 0.4],
            false_distances: vec![0.35, 0.5, 0.6, 0.7, 0.8],
        };
        assert_eq!(c.threshold(0.0), Some(0.35));
        assert_eq!(c.threshold(1.0), Some(0.8));
        assert_eq!(c.true_accept(0.35), Some(0.75));
        assert_eq!(c.false_accept(0.35), Some(0.2));
        let empty = DescriptorCalibration {
            true_distances: vec![],
            false_distances: vec![],
        };
        assert_eq!(empty.threshold(0.01), None);
        assert_eq!(empty.true_accept(1.0), None);
    }

    #[test]
    fn look_alikes_are_the_best_matches_far_away_and_apart_from_each_other() {
        let (xy, drive, dm) = line_map();
        let pairs = sample_pairs(&xy, &drive, &dm, 200, 3);
        // Node 5 (x = 5, drive 0): its look-alike place is x = 65 (0.3 off, on both drives); the next ones are
        // 10 m further along, where the half turn has moved on. Each is ≥ 25 m from x = 5 and ≥ 10 m apart.
        let p = &pairs[5];
        assert_eq!(p.query, 5);
        assert_eq!(p.revisit.map(|r| xy[r.0]), Some([5.0, 0.0]));
        assert_eq!(p.lookalikes.len(), 3);
        assert_eq!(xy[p.lookalikes[0].0], [65.0, 0.0]);
        assert!((p.lookalikes[0].1 - 0.3).abs() < 1e-4, "{:?}", p.lookalikes);
        for (a, &(m, d)) in p.lookalikes.iter().enumerate() {
            assert!((xy[m][0] - 5.0).abs() >= FALSE_RADIUS_M);
            assert!(a == 0 || d >= p.lookalikes[a - 1].1, "best first");
            for &(o, _) in &p.lookalikes[..a] {
                assert!((xy[m][0] - xy[o][0]).abs() >= LOOKALIKE_SEPARATION_M);
            }
        }
        // One per node is the best match beyond 25 m, as the descriptor calibration uses.
        let one = sample_pairs(&xy, &drive, &dm, 200, 1);
        assert_eq!(one[5].lookalikes, p.lookalikes[..1]);
    }

    #[test]
    fn a_single_drive_has_no_revisits_and_a_small_map_no_look_alikes() {
        let xy: Vec<[f64; 2]> = (0..10).map(|k| [k as f64, 0.0]).collect();
        let dm = DescriptorMatrix::new((0..10).flat_map(|k| [k as f32, 1.0]).collect(), 2);
        let c = DescriptorCalibration::measure(&xy, &[0; 10], &dm);
        assert!(c.true_distances.is_empty());
        assert!(c.false_distances.is_empty());
    }
}
