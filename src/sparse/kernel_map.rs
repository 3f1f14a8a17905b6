//! Kernel maps with MinkowskiEngine semantics (docs/minkunext.md §2.2–2.5): for every kernel offset k, the
//! (input row, output row) pairs of a convolution. Stride-1 maps (odd K, centred, offsets scaled by the input
//! stride), stride-2 K = 2 maps (output = floor to the doubled stride, toward −∞; offsets anchored at +), and
//! transposed K = 2 maps (the strided map with its lists swapped, landing on the existing finer coordinates).
//! [`Pyramid`] builds every level and map of one MinkUNeXt forward once.
//!
//! No arithmetic on features here; `conv` consumes these maps.

use super::SparseError;
use super::coords::{Coord, CoordIndex, CoordMap, pack};
use rayon::prelude::*;
use std::sync::Arc;

/// The kernel offsets of a K×K×K hypercube at tensor stride `s`, in MinkowskiEngine order (x fastest, then y,
/// then z). Odd K is centred (`(i − ⌊K/2⌋)·s`), even K is anchored at the output and extends in + (`i·s`).
pub fn kernel_offsets(k: usize, s: i32) -> Vec<[i32; 3]> {
    let half = if !k.is_multiple_of(2) {
        (k / 2) as i32
    } else {
        0
    };
    let mut out = Vec::with_capacity(k * k * k);
    for iz in 0..k as i32 {
        for iy in 0..k as i32 {
            for ix in 0..k as i32 {
                out.push([(ix - half) * s, (iy - half) * s, (iz - half) * s]);
            }
        }
    }
    out
}

/// Pairs of a sparse convolution, grouped by kernel offset.
///
/// Within one offset every input row and every output row occurs at most once (true for all maps built here),
/// which lets the convolution scatter in parallel without races.
#[derive(Debug, Clone, PartialEq)]
pub struct KernelMap {
    /// Kernel volume (number of offsets, = leading dimension of the packed weights).
    pub volume: usize,
    /// Rows of the input tensor.
    pub n_in: usize,
    /// Rows of the output tensor.
    pub n_out: usize,
    /// `starts[k]..starts[k + 1]` indexes the pairs of offset k in `in_rows`/`out_rows`.
    pub starts: Vec<usize>,
    /// Input rows of the pairs.
    pub in_rows: Vec<u32>,
    /// Output rows of the pairs.
    pub out_rows: Vec<u32>,
    /// An offset whose pairs are exactly (i, i) for every row (the centre of a stride-1 conv): it holds no pairs
    /// in the lists and is computed as one direct GEMM.
    pub identity: Option<usize>,
}

impl KernelMap {
    /// Number of (input, output) pairs of offset k (all rows for the identity offset).
    pub fn pairs(&self, k: usize) -> usize {
        if self.identity == Some(k) {
            self.n_out
        } else {
            self.starts[k + 1] - self.starts[k]
        }
    }

    /// Total number of pairs (occupied input–output products), counting the identity offset.
    pub fn total_pairs(&self) -> usize {
        (0..self.volume).map(|k| self.pairs(k)).sum()
    }

    /// The (input rows, output rows) of offset k (empty for the identity offset).
    pub fn offset_pairs(&self, k: usize) -> (&[u32], &[u32]) {
        let r = self.starts[k]..self.starts[k + 1];
        (&self.in_rows[r.clone()], &self.out_rows[r])
    }

    /// The map of the transposed convolution: inputs and outputs swapped (ME reuses the swapped strided map).
    pub fn transposed(&self) -> KernelMap {
        KernelMap {
            volume: self.volume,
            n_in: self.n_out,
            n_out: self.n_in,
            starts: self.starts.clone(),
            in_rows: self.out_rows.clone(),
            out_rows: self.in_rows.clone(),
            identity: self.identity,
        }
    }

    /// The map of a 1×1 (or any identity) convolution on `n` rows.
    pub fn identity(n: usize) -> KernelMap {
        KernelMap {
            volume: 1,
            n_in: n,
            n_out: n,
            starts: vec![0, 0],
            in_rows: Vec::new(),
            out_rows: Vec::new(),
            identity: Some(0),
        }
    }

    fn from_lists(
        n_in: usize,
        n_out: usize,
        lists: Vec<Vec<(u32, u32)>>,
        identity: Option<usize>,
    ) -> Self {
        let mut starts = Vec::with_capacity(lists.len() + 1);
        let total: usize = lists.iter().map(Vec::len).sum();
        let (mut in_rows, mut out_rows) = (Vec::with_capacity(total), Vec::with_capacity(total));
        starts.push(0);
        for l in &lists {
            for &(i, o) in l {
                in_rows.push(i);
                out_rows.push(o);
            }
            starts.push(in_rows.len());
        }
        KernelMap {
            volume: lists.len(),
            n_in,
            n_out,
            starts,
            in_rows,
            out_rows,
            identity,
        }
    }
}

/// The stride-1 kernel map of an odd-K convolution on `map` (output = input coordinates): for output u and
/// offset k the input is `u + off_k` (offsets scaled by the map's stride).
pub fn submanifold_map(map: &CoordMap, k: usize) -> KernelMap {
    let offsets = kernel_offsets(k, map.stride);
    let vol = offsets.len();
    let centre = (!k.is_multiple_of(2)).then_some(vol / 2);
    let n = map.len();
    // Neighbour table, row-major [n, vol], u32::MAX where absent; built in parallel, then grouped per offset.
    let mut table = vec![u32::MAX; n * vol];
    table
        .par_chunks_mut(vol)
        .zip(map.coords.par_iter())
        .for_each(|(row, c)| {
            for (slot, off) in row.iter_mut().zip(&offsets) {
                let q = [c[0], c[1] + off[0], c[2] + off[1], c[3] + off[2]];
                if let Some(r) = map.row(q) {
                    *slot = r;
                }
            }
        });
    let mut lists: Vec<Vec<(u32, u32)>> = vec![Vec::new(); vol];
    for (u, row) in table.chunks(vol).enumerate() {
        for (kk, &r) in row.iter().enumerate() {
            if r != u32::MAX && Some(kk) != centre {
                lists[kk].push((r, u as u32));
            }
        }
    }
    KernelMap::from_lists(n, n, lists, centre)
}

/// Floors a coordinate to multiples of `s` per spatial axis (toward −∞), batch kept.
#[inline]
pub fn floor_to(c: Coord, s: i32) -> Coord {
    [
        c[0],
        c[1].div_euclid(s) * s,
        c[2].div_euclid(s) * s,
        c[3].div_euclid(s) * s,
    ]
}

/// The coarser map of a stride-2 K = 2 convolution on `fine` (stride s → 2s: coordinates floored to multiples
/// of 2s, first-occurrence order) and its kernel map: each fine voxel c feeds its parent through offset
/// `k(c) = Σ_a ((c_a − o_a)/s)·2^a`.
pub fn strided_map(fine: &CoordMap) -> Result<(CoordMap, KernelMap), SparseError> {
    let s = fine.stride;
    let s2 = 2 * s;
    let mut index = CoordIndex::with_capacity(fine.len() / 2);
    let mut coarse = Vec::new();
    let mut lists: Vec<Vec<(u32, u32)>> = vec![Vec::new(); 8];
    for (i, &c) in fine.coords.iter().enumerate() {
        let o = floor_to(c, s2);
        let key = pack(o).ok_or(SparseError::OutOfRange {
            coord: o.map(|v| v as i64),
        })?;
        let row = index.insert(key, coarse.len() as u32);
        if row as usize == coarse.len() {
            coarse.push(o);
        }
        let k = ((c[1] - o[1]) / s + 2 * ((c[2] - o[2]) / s) + 4 * ((c[3] - o[3]) / s)) as usize;
        lists[k].push((i as u32, row));
    }
    let n_out = coarse.len();
    let map = CoordMap::new(coarse, s2)?;
    Ok((map, KernelMap::from_lists(fine.len(), n_out, lists, None)))
}

/// Every coordinate map and kernel map one MinkUNeXt forward needs, built once: levels at tensor strides
/// 1, 2, 4, 8, 16; the K = 5 map at stride 1; K = 3 maps at strides 2–16 (shared by both 3³ convs of a block);
/// strided maps between consecutive levels (their swaps serve the transposed convs).
#[derive(Debug, Clone)]
pub struct Pyramid {
    /// Coordinate maps, index l at tensor stride 2^l (l = 0..=4).
    pub levels: Vec<CoordMap>,
    /// K = 5 stride-1 map at level 0.
    pub stem: Arc<KernelMap>,
    /// K = 3 stride-1 maps; index l (1..=4) at level l, index 0 is unused (empty).
    pub k3: Vec<Arc<KernelMap>>,
    /// Strided maps; index l (0..=3) maps level l → level l + 1.
    pub down: Vec<Arc<KernelMap>>,
    /// Transposed maps; index l (0..=3) maps level l + 1 → level l.
    pub up: Vec<Arc<KernelMap>>,
}

impl Pyramid {
    /// Builds the pyramid from unique stride-1 coordinates (batch items may be interleaved; rows keep order).
    /// `depth` is the number of strided levels to build (4 for the full network).
    pub fn build(coords: Vec<Coord>, depth: usize) -> Result<Self, SparseError> {
        if coords.is_empty() {
            return Err(SparseError::Empty);
        }
        let l0 = CoordMap::new(coords, 1)?;
        let stem = Arc::new(submanifold_map(&l0, 5));
        let mut levels = vec![l0];
        let mut down = Vec::new();
        let mut up = Vec::new();
        let mut k3 = vec![Arc::new(KernelMap::identity(0))];
        for l in 0..depth {
            let (next, km) = strided_map(&levels[l])?;
            k3.push(Arc::new(submanifold_map(&next, 3)));
            up.push(Arc::new(km.transposed()));
            down.push(Arc::new(km));
            levels.push(next);
        }
        Ok(Self {
            levels,
            stem,
            k3,
            down,
            up,
        })
    }

    /// Voxel counts per level, as (tensor stride, voxels).
    pub fn voxels(&self) -> Vec<(i32, usize)> {
        self.levels.iter().map(|m| (m.stride, m.len())).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offsets_follow_minkowski_order() {
        let k2 = kernel_offsets(2, 1);
        assert_eq!(
            k2,
            vec![
                [0, 0, 0],
                [1, 0, 0],
                [0, 1, 0],
                [1, 1, 0],
                [0, 0, 1],
                [1, 0, 1],
                [0, 1, 1],
                [1, 1, 1]
            ]
        );
        let k3 = kernel_offsets(3, 4);
        assert_eq!(k3.len(), 27);
        assert_eq!(k3[0], [-4, -4, -4]);
        assert_eq!(k3[1], [0, -4, -4]);
        assert_eq!(k3[3], [-4, 0, -4]);
        assert_eq!(k3[9], [-4, -4, 0]);
        assert_eq!(k3[13], [0, 0, 0]);
        assert_eq!(k3[14], [4, 0, 0]);
        assert_eq!(k3[26], [4, 4, 4]);
        let k5 = kernel_offsets(5, 1);
        assert_eq!(k5[0], [-2, -2, -2]);
        assert_eq!(k5[1], [-1, -2, -2]);
        assert_eq!(k5[5], [-2, -1, -2]);
        assert_eq!(k5[25], [-2, -2, -1]);
        assert_eq!(k5[62], [0, 0, 0]);
        assert_eq!(k5[124], [2, 2, 2]);
    }

    #[test]
    fn submanifold_pairs_gather_from_u_plus_offset() {
        // Three voxels on a line at stride 2: 0, 2, 4 along x, plus one at y = 2.
        let m = CoordMap::new(
            vec![[0, 0, 0, 0], [0, 2, 0, 0], [0, 4, 0, 0], [0, 0, 2, 0]],
            2,
        )
        .unwrap();
        let km = submanifold_map(&m, 3);
        assert_eq!(km.identity, Some(13));
        // Offset 14 = (+2, 0, 0): output u takes input u + (2,0,0).
        assert_eq!(km.offset_pairs(14), (&[1u32, 2][..], &[0u32, 1][..]));
        // Offset 12 = (−2, 0, 0).
        assert_eq!(km.offset_pairs(12), (&[0u32, 1][..], &[1u32, 2][..]));
        // Offset 16 = (0, +2, 0): only voxel 0 has a neighbour at y + 2.
        assert_eq!(km.offset_pairs(16), (&[3u32][..], &[0u32][..]));
        // Centre 4, ±x 2 + 2, ±y 1 + 1, and the two diagonals (±2, ∓2, 0) between voxels 1 and 3.
        assert_eq!(km.total_pairs(), 4 + 2 + 2 + 1 + 1 + 1 + 1);
    }

    #[test]
    fn strided_floors_negatives_toward_minus_infinity() {
        let fine = CoordMap::new(
            vec![
                [0, -1, 0, 0],
                [0, -2, 0, 0],
                [0, -3, 1, -1],
                [0, 1, 1, 1],
                [0, 0, 0, 0],
                [1, -1, 0, 0],
            ],
            1,
        )
        .unwrap();
        let (coarse, km) = strided_map(&fine).unwrap();
        assert_eq!(coarse.stride, 2);
        assert_eq!(
            coarse.coords,
            vec![[0, -2, 0, 0], [0, -4, 0, -2], [0, 0, 0, 0], [1, -2, 0, 0]]
        );
        // (-1,0,0) → parent (-2,0,0), octant x = 1 → k = 1.
        // (-2,0,0) → parent (-2,0,0), k = 0. (-3,1,-1) → parent (-4,0,-2), k = 1 + 2 + 4 = 7.
        // (1,1,1) → parent (0,0,0), k = 7. (0,0,0) → k = 0. Batch 1 (-1,0,0) → k = 1.
        assert_eq!(km.offset_pairs(0), (&[1u32, 4][..], &[0u32, 2][..]));
        assert_eq!(km.offset_pairs(1), (&[0u32, 5][..], &[0u32, 3][..]));
        assert_eq!(km.offset_pairs(7), (&[2u32, 3][..], &[1u32, 2][..]));
        assert_eq!(km.total_pairs(), 6);

        // Level 2 → 4: stride-2 offsets are scaled by the input stride (2).
        let (c4, km4) = strided_map(&coarse).unwrap();
        assert_eq!(
            c4.coords,
            vec![[0, -4, 0, 0], [0, -4, 0, -4], [0, 0, 0, 0], [1, -4, 0, 0]]
        );
        // (-2,0,0) in parent (-4,0,0): (−2 − −4)/2 = 1 → k = 1. (-4,0,-2) in (-4,0,-4): z → k = 4.
        assert_eq!(km4.offset_pairs(1), (&[0u32, 3][..], &[0u32, 3][..]));
        assert_eq!(km4.offset_pairs(4), (&[1u32][..], &[1u32][..]));
    }

    #[test]
    fn transposed_outputs_land_on_the_encoder_coordinates() {
        let fine = CoordMap::new(
            vec![[0, 2, 2, 0], [0, 0, 0, 0], [0, -2, 2, 2], [0, 6, 0, 0]],
            2,
        )
        .unwrap();
        let p = Pyramid::build(
            vec![[0, 2, 2, 0], [0, 0, 0, 0], [0, -2, 2, 2], [0, 6, 0, 0]],
            2,
        )
        .unwrap();
        let (coarse, km) = strided_map(&fine).unwrap();
        let tr = km.transposed();
        assert_eq!((tr.n_in, tr.n_out), (coarse.len(), fine.len()));
        // Every fine voxel receives exactly one contribution, from its parent, via its octant.
        let mut seen = vec![0; fine.len()];
        for k in 0..8 {
            let (ins, outs) = tr.offset_pairs(k);
            for (&c, &f) in ins.iter().zip(outs) {
                seen[f as usize] += 1;
                let fc = fine.coords[f as usize];
                let cc = coarse.coords[c as usize];
                assert_eq!(floor_to(fc, 4), cc);
                let off = kernel_offsets(2, 2)[k];
                assert_eq!(
                    [cc[1] + off[0], cc[2] + off[1], cc[3] + off[2]],
                    [fc[1], fc[2], fc[3]]
                );
            }
        }
        assert_eq!(seen, vec![1; 4]);
        // The pyramid's up map at level 1 → 0 lands on level 0 rows.
        assert_eq!(p.up[0].n_out, p.levels[0].len());
        assert_eq!(p.up[1].n_out, p.levels[1].len());
        assert_eq!(p.voxels()[0], (1, 4));
    }
}
