//! The ICP's exact nearest-neighbour index: a static, balanced 3-D k-d tree whose nearest-point query starts from
//! a known candidate and a distance bound.
//!
//! An ICP pass asks for the nearest target point of every source point, and from the second pass on each source
//! point has last pass's correspondence, a few centimetres from the answer. Seeded with that point's distance the
//! search prunes every subtree farther than it from the first level on, and a query with no target point within the
//! correspondence distance stops at that bound instead of finding a far one that would be thrown away. A general
//! k-d tree (kiddo's, which this replaces in [`super::icp::IcpTarget`]) starts every query from infinity.
//!
//! Layout: the points are reordered into leaf order and kept as three coordinate arrays (the leaf scan is a short
//! loop over contiguous floats); the inner nodes are an implicit heap (children of node `i` at `2i + 1`, `2i + 2`),
//! each a split value and axis (the widest extent of its points). The tree has `depth` levels of inner nodes and
//! `2^depth` leaves; leaf `l` holds points `⌊l·n / 2^depth⌋ ..⌊(l+1)·n / 2^depth⌋` of the leaf order, so the leaves'
//! sizes differ by at most one and no node stores a range.

/// Slots per leaf (a leaf holds between half of this and all of it; unused slots are far away).
pub(crate) const LEAF: usize = 8;

/// Coordinate of an unused slot: its squared distance to a query within `FAR` of the origin is above `FAR`, the
/// largest bound a query takes.
const FAR: f32 = 1e18;

/// One leaf's points, coordinate by coordinate.
#[derive(Clone, Copy)]
struct Leaf {
    x: [f32; LEAF],
    y: [f32; LEAF],
    z: [f32; LEAF],
}

/// The tree; positions in and out of queries are slots, `leaf · LEAF + k` (see [`NnTree::build`]).
pub(crate) struct NnTree {
    leaves: Vec<Leaf>,
    split: Vec<f32>,
    axis: Vec<u8>,
}

impl NnTree {
    /// Builds the tree over finite `points`; returns it and the slot table (`slots[s]`: the input index of the
    /// point in slot `s`, or `None` for an unused slot).
    pub(crate) fn build(points: &[[f32; 3]]) -> (Self, Vec<Option<u32>>) {
        let n = points.len();
        let mut depth = 0u32;
        while n.div_ceil(1usize << depth) > LEAF {
            depth += 1;
        }
        let inner = (1usize << depth) - 1;
        let mut order: Vec<u32> = (0..n as u32).collect();
        let mut split = vec![0.0f32; inner];
        let mut axis = vec![0u8; inner];
        for level in 0..depth {
            for idx in 0..(1usize << level) {
                let (lo, hi) = (span(idx, level, n), span(idx + 1, level, n));
                let mid = span(2 * idx + 1, level + 1, n);
                let slice = &mut order[lo..hi];
                let a = widest_axis(points, slice);
                let node = (1usize << level) - 1 + idx;
                axis[node] = a as u8;
                if mid > lo && mid < hi {
                    slice.select_nth_unstable_by(mid - lo, |&i, &j| {
                        points[i as usize][a].total_cmp(&points[j as usize][a])
                    });
                    split[node] = points[order[mid] as usize][a];
                } else {
                    // An empty side (only for tiny clouds): every point goes to the other one.
                    split[node] = if mid <= lo {
                        f32::NEG_INFINITY
                    } else {
                        f32::INFINITY
                    };
                }
            }
        }
        let count = 1usize << depth;
        let empty = Leaf {
            x: [FAR; LEAF],
            y: [FAR; LEAF],
            z: [FAR; LEAF],
        };
        let mut leaves = vec![empty; count];
        let mut slots = vec![None; count * LEAF];
        for (l, leaf) in leaves.iter_mut().enumerate() {
            let (lo, hi) = (span(l, depth, n), span(l + 1, depth, n));
            for (k, &i) in order[lo..hi].iter().enumerate() {
                let p = points[i as usize];
                (leaf.x[k], leaf.y[k], leaf.z[k]) = (p[0], p[1], p[2]);
                slots[l * LEAF + k] = Some(i);
            }
        }
        (
            Self {
                leaves,
                split,
                axis,
            },
            slots,
        )
    }

    /// Number of slots (`LEAF` per leaf, used or not).
    #[cfg(test)]
    pub(crate) fn slots(&self) -> usize {
        self.leaves.len() * LEAF
    }

    /// The nearest point to `q` closer than `bound2` (squared), or `None`: (slot, squared distance). `seed`, a
    /// slot near the answer (last pass's), first tightens the bound with its leaf's points. Exact: the answer is a
    /// nearest point, ties broken by the search order.
    pub(crate) fn nearest_within(
        &self,
        q: &[f32; 3],
        bound2: f32,
        seed: Option<usize>,
    ) -> Option<(usize, f32)> {
        let mut best = (usize::MAX, bound2.min(FAR));
        let inner = self.split.len();
        if let Some(l) = seed.map(|s| s / LEAF).filter(|&l| l < self.leaves.len()) {
            self.scan(q, l, &mut best);
        }
        // Deferred far children: (node, squared distance of its cell, q's offsets from it).
        let mut stack = [(0usize, 0.0f32, [0.0f32; 3]); 40];
        let mut sp = 0;
        let (mut node, mut rd, mut off) = (0usize, 0.0f32, [0.0f32; 3]);
        loop {
            while node < inner {
                let a = self.axis[node] as usize;
                let diff = q[a] - self.split[node];
                let (near, far) = if diff < 0.0 {
                    (2 * node + 1, 2 * node + 2)
                } else {
                    (2 * node + 2, 2 * node + 1)
                };
                let far_rd = rd - off[a] * off[a] + diff * diff;
                if far_rd < best.1 && sp < stack.len() {
                    let mut o = off;
                    o[a] = diff;
                    stack[sp] = (far, far_rd, o);
                    sp += 1;
                }
                node = near;
            }
            self.scan(q, node - inner, &mut best);
            loop {
                if sp == 0 {
                    return (best.0 != usize::MAX).then_some(best);
                }
                sp -= 1;
                let (n, r, o) = stack[sp];
                if r < best.1 {
                    (node, rd, off) = (n, r, o);
                    break;
                }
            }
        }
    }

    /// Offers leaf `l`'s points to `best`.
    #[inline]
    fn scan(&self, q: &[f32; 3], l: usize, best: &mut (usize, f32)) {
        let leaf = &self.leaves[l];
        let d: [f32; LEAF] = std::array::from_fn(|k| {
            let (dx, dy, dz) = (leaf.x[k] - q[0], leaf.y[k] - q[1], leaf.z[k] - q[2]);
            dx * dx + dy * dy + dz * dz
        });
        // A pairwise minimum (lanes k and k + w), which the compiler turns into vector minima.
        let mut m = d;
        let mut w = LEAF / 2;
        while w > 0 {
            for k in 0..w {
                m[k] = m[k].min(m[k + w]);
            }
            w /= 2;
        }
        let m = m[0];
        if m < best.1 {
            let k = d.iter().position(|&v| v == m).unwrap_or(0);
            *best = (l * LEAF + k, m);
        }
    }
}

/// Start of node `idx`'s range at `level` over `n` points: `⌊idx·n / 2^level⌋`.
#[inline]
fn span(idx: usize, level: u32, n: usize) -> usize {
    ((idx as u64 * n as u64) >> level) as usize
}

/// The axis along which the points of `ids` spread widest.
fn widest_axis(points: &[[f32; 3]], ids: &[u32]) -> usize {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for &i in ids {
        let p = points[i as usize];
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (0..3)
        .max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])))
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A deterministic scatter with clusters, planes and duplicates, like a downsampled scan.
    fn cloud(n: usize) -> Vec<[f32; 3]> {
        let mut s = 0x2545_f491_u64;
        let mut r = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s % 10_000) as f32 / 10_000.0
        };
        (0..n)
            .map(|i| match i % 4 {
                0 => [r() * 40.0 - 20.0, r() * 40.0 - 20.0, 0.0],
                1 => [5.0, r() * 10.0, r() * 3.0],
                2 => [r(), r(), r()],
                _ => [1.0, 1.0, 1.0],
            })
            .collect()
    }

    fn brute(points: &[[f32; 3]], q: &[f32; 3]) -> f32 {
        points
            .iter()
            .map(|p| (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2))
            .fold(f32::INFINITY, f32::min)
    }

    /// Squared distance from `q` to input point `p`.
    fn d2(p: &[f32; 3], q: &[f32; 3]) -> f32 {
        (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)
    }

    #[test]
    fn finds_the_brute_force_nearest_distance_with_and_without_a_seed() {
        for n in [1usize, 2, 5, 8, 9, 17, 100, 2049] {
            let pts = cloud(n);
            let (tree, slots) = NnTree::build(&pts);
            assert_eq!(slots.len(), tree.slots());
            let mut seen: Vec<u32> = slots.iter().flatten().copied().collect();
            seen.sort_unstable();
            assert!(
                seen.iter().enumerate().all(|(i, &j)| i as u32 == j),
                "n {n}"
            );
            assert_eq!(seen.len(), n);
            for k in 0..200 {
                let base = pts[(k * 7) % n];
                let q = [
                    base[0] + 0.3 * (k % 5) as f32,
                    base[1] - 0.1,
                    base[2] + 0.05,
                ];
                let truth = brute(&pts, &q);
                for seed in [
                    None,
                    Some(0),
                    Some(k % tree.slots()),
                    Some(tree.slots() + 3),
                ] {
                    let (s, d) = tree.nearest_within(&q, f32::INFINITY, seed).expect("found");
                    assert_eq!(d, truth, "n {n} query {k} seed {seed:?}");
                    let i = slots[s].expect("a used slot") as usize;
                    assert_eq!(d2(&pts[i], &q), d, "the slot maps back to the input point");
                }
            }
        }
    }

    #[test]
    fn the_bound_excludes_farther_points() {
        let pts = cloud(500);
        let (tree, _) = NnTree::build(&pts);
        let q = [100.0, 100.0, 100.0];
        let truth = brute(&pts, &q);
        assert!(tree.nearest_within(&q, truth * 0.99, None).is_none());
        assert!(tree.nearest_within(&q, truth * 0.99, Some(3)).is_none());
        assert_eq!(
            tree.nearest_within(&q, truth * 1.01, None).map(|b| b.1),
            Some(truth)
        );
        assert!(
            NnTree::build(&[])
                .0
                .nearest_within(&q, f32::INFINITY, Some(0))
                .is_none()
        );
    }
}
