//! Feature matching: mutual nearest neighbours in Euclidean feature space, with squared distances
//! `‖a‖² + ‖b‖² − 2 a·b` computed block by block with the `gemm` crate (memory stays bounded by the block sizes,
//! whatever the cloud sizes; a block's products stay in cache), both argmins (per row and per column) taken in one
//! vectorised pass over each block, and an optional Lowe ratio test on the source side. Works for any dimension
//! (33 for FPFH, 48–192 for network features); ties go to the lowest index, as numpy's argmin.
//!
//! Only matches features: no geometry, no outlier rejection beyond the ratio test.

use super::{Features, RegistrationError};
use rayon::prelude::*;
use serde::Serialize;

/// Matching settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MatchParams {
    /// Keep a match only if the nearest feature distance is below `ratio` × the second nearest (1 or more
    /// disables the test, as skimage's default `max_ratio = 1`).
    pub ratio: f32,
    /// Keep a match only if it is the nearest neighbour both ways (cross check).
    pub mutual: bool,
    /// Source rows per block.
    pub block_rows: usize,
    /// Target rows per block.
    pub block_cols: usize,
    /// Match at most this many source rows, spread evenly over the rows, against every target row (0 = all).
    /// The product costs source × target × dim (5k × 5k 192-d network features: 71 ms on 2 cores), while
    /// RANSAC needs a few hundred good matches and an ICP polish restores the precision. Only one side is
    /// thinned: thinning both keeps a physical point on both sides rarely (the square of the kept fraction).
    pub max_points: usize,
}

impl Default for MatchParams {
    fn default() -> Self {
        Self {
            ratio: 1.0,
            mutual: true,
            block_rows: 256,
            block_cols: 2048,
            max_points: 0,
        }
    }
}

/// One feature correspondence.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Match {
    /// Source row.
    pub source: u32,
    /// Target row.
    pub target: u32,
    /// Euclidean feature distance.
    pub distance: f32,
}

/// Best and second-best (squared distance, index) in ascending order, ties to the lower index.
#[derive(Clone, Copy)]
struct Best2 {
    d1: f32,
    i1: u32,
    d2: f32,
}

impl Best2 {
    const EMPTY: Self = Self {
        d1: f32::INFINITY,
        i1: u32::MAX,
        d2: f32::INFINITY,
    };
    #[inline]
    fn push(&mut self, d: f32, i: u32) {
        if d < self.d1 || (d == self.d1 && i < self.i1) {
            self.d2 = self.d1;
            self.d1 = d;
            self.i1 = i;
        } else if d < self.d2 {
            self.d2 = d;
        }
    }
}

fn sq_norms(f: &Features) -> Vec<f32> {
    f.data()
        .chunks_exact(f.dim())
        .map(|r| r.iter().map(|v| v * v).sum())
        .collect()
}

/// `out[i·nb + j] = a_i · b_j` for row-major `a` (na × d) and `b` (nb × d); blocks run in parallel already.
fn dots(a: &[f32], na: usize, b: &[f32], nb: usize, d: usize, out: &mut [f32]) {
    crate::linalg::matmul_abt(a, b, na, nb, d, out, false);
}

/// Lanes of the fused pass (one AVX2 register of f32).
const LANES: usize = 8;

/// One row of a block in one pass over its dot products: squared distances, the column minima (`cd`, `ci`, row
/// index `gi`) and the row's own minimum (value, column within the block; ties to the lower column). Written
/// lane-wise with selects so the compiler vectorises it.
#[inline]
fn fused_pass(
    line: &[f32],
    ai: f32,
    nb: &[f32],
    cd: &mut [f32],
    ci: &mut [u32],
    gi: u32,
) -> (f32, usize) {
    let mut best = [f32::INFINITY; LANES];
    let mut bidx = [0u32; LANES];
    let full = line.len() / LANES * LANES;
    for (k, (((v, b), dj), ij)) in line[..full]
        .chunks_exact(LANES)
        .zip(nb[..full].chunks_exact(LANES))
        .zip(cd[..full].chunks_exact_mut(LANES))
        .zip(ci[..full].chunks_exact_mut(LANES))
        .enumerate()
    {
        let base = (k * LANES) as u32;
        for l in 0..LANES {
            let dist = (ai + b[l] - 2.0 * v[l]).max(0.0);
            let col = dist < dj[l];
            dj[l] = if col { dist } else { dj[l] };
            ij[l] = if col { gi } else { ij[l] };
            let row = dist < best[l];
            best[l] = if row { dist } else { best[l] };
            bidx[l] = if row { base + l as u32 } else { bidx[l] };
        }
    }
    let mut out = (f32::INFINITY, usize::MAX);
    for l in 0..LANES {
        let j = bidx[l] as usize;
        if best[l] < out.0 || (best[l] == out.0 && j < out.1) {
            out = (best[l], j);
        }
    }
    for j in full..line.len() {
        let dist = (ai + nb[j] - 2.0 * line[j]).max(0.0);
        if dist < cd[j] {
            cd[j] = dist;
            ci[j] = gi;
        }
        if dist < out.0 {
            out = (dist, j);
        }
    }
    out
}

/// The ratio-test variant of [`fused_pass`]: also keeps the second-best distance of the row.
#[allow(clippy::too_many_arguments)]
fn second_pass(
    line: &[f32],
    ai: f32,
    nb: &[f32],
    cd: &mut [f32],
    ci: &mut [u32],
    gi: u32,
    c0: usize,
    rb: &mut Best2,
) {
    for (j, &v) in line.iter().enumerate() {
        let dist = (ai + nb[j] - 2.0 * v).max(0.0);
        if dist < cd[j] {
            cd[j] = dist;
            ci[j] = gi;
        }
        if dist < rb.d2 {
            rb.push(dist, (c0 + j) as u32);
        }
    }
}

/// Matches `source` rows to `target` rows (see the module documentation). Returns matches sorted by source row.
pub fn match_features(
    source: &Features,
    target: &Features,
    params: &MatchParams,
) -> Result<Vec<Match>, RegistrationError> {
    if source.dim() != target.dim() {
        return Err(RegistrationError::DimensionMismatch {
            source_dim: source.dim(),
            target_dim: target.dim(),
        });
    }
    if params.block_rows == 0 || params.block_cols == 0 {
        return Err(RegistrationError::InvalidParameter {
            name: "block size",
            reason: "block sizes must be positive".into(),
        });
    }
    if super::not_positive(params.ratio as f64) {
        return Err(RegistrationError::InvalidParameter {
            name: "ratio",
            reason: format!("{} is not positive", params.ratio),
        });
    }
    if params.max_points > 0 && source.len() > params.max_points {
        let (s, si) = source.evenly_thinned(params.max_points);
        let all = MatchParams {
            max_points: 0,
            ..*params
        };
        let mut out = match_features(&s, target, &all)?;
        for m in &mut out {
            m.source = si[m.source as usize];
        }
        return Ok(out);
    }
    let (n, m, d) = (source.len(), target.len(), source.dim());
    if n == 0 || m == 0 {
        return Ok(Vec::new());
    }
    let na = sq_norms(source);
    let nb = sq_norms(target);
    let (br, bc) = (params.block_rows, params.block_cols);
    let need_second = params.ratio < 1.0;
    // Each source block: best (two) per source row over all targets, and best source row per target column.
    let blocks: Vec<(Vec<Best2>, Vec<f32>, Vec<u32>)> = (0..n.div_ceil(br))
        .into_par_iter()
        .map(|bi| {
            let r0 = bi * br;
            let rows = br.min(n - r0);
            let a = &source.data()[r0 * d..(r0 + rows) * d];
            let mut row_best = vec![Best2::EMPTY; rows];
            let mut col_d = vec![f32::INFINITY; m];
            let mut col_i = vec![u32::MAX; m];
            let mut buf = vec![0.0f32; rows * bc.min(m)];
            for c0 in (0..m).step_by(bc) {
                let cols = bc.min(m - c0);
                let b = &target.data()[c0 * d..(c0 + cols) * d];
                dots(a, rows, b, cols, d, &mut buf[..rows * cols]);
                let nbb = &nb[c0..c0 + cols];
                let (cd, ci) = (&mut col_d[c0..c0 + cols], &mut col_i[c0..c0 + cols]);
                for (i, line) in buf[..rows * cols].chunks_exact(cols).enumerate() {
                    let gi = (r0 + i) as u32;
                    let ai = na[r0 + i];
                    let rb = &mut row_best[i];
                    if need_second {
                        second_pass(line, ai, nbb, cd, ci, gi, c0, rb);
                    } else {
                        let (bd, bj) = fused_pass(line, ai, nbb, cd, ci, gi);
                        if bd < rb.d1 {
                            rb.d1 = bd;
                            rb.i1 = (c0 + bj) as u32;
                        }
                    }
                }
            }
            (row_best, col_d, col_i)
        })
        .collect();
    // Merge the per-block column minima in block order: ties keep the lower source row.
    let mut col_best = vec![(f32::INFINITY, u32::MAX); m];
    for (_, cd, ci) in &blocks {
        for ((acc, &d), &i) in col_best.iter_mut().zip(cd).zip(ci) {
            if d < acc.0 {
                *acc = (d, i);
            }
        }
    }
    let ratio2 = params.ratio * params.ratio;
    let mut out = Vec::new();
    for (bi, (rows, _, _)) in blocks.iter().enumerate() {
        for (k, b) in rows.iter().enumerate() {
            let i = (bi * br + k) as u32;
            if b.i1 == u32::MAX {
                continue;
            }
            if params.mutual && col_best[b.i1 as usize].1 != i {
                continue;
            }
            if params.ratio < 1.0 && b.d1 >= ratio2 * b.d2 {
                continue;
            }
            out.push(Match {
                source: i,
                target: b.i1,
                distance: b.d1.sqrt(),
            });
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_features(n: usize, d: usize, seed: u64) -> Features {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let data: Vec<f32> = (0..n * d).map(|_| rng.random_range(-1.0..1.0)).collect();
        Features::new("test", vec![Point3::origin(); n], data, d).expect("features")
    }

    /// Brute force reference: mutual nearest neighbours with f64 distances.
    fn brute(a: &Features, b: &Features) -> Vec<(u32, u32)> {
        let dist = |i: usize, j: usize| -> f64 {
            a.row(i)
                .iter()
                .zip(b.row(j))
                .map(|(x, y)| ((x - y) as f64).powi(2))
                .sum()
        };
        let argmin = |n: usize, f: &dyn Fn(usize) -> f64| {
            (0..n).min_by(|&x, &y| f(x).total_cmp(&f(y))).unwrap_or(0)
        };
        (0..a.len())
            .filter_map(|i| {
                let j = argmin(b.len(), &|j| dist(i, j));
                (argmin(a.len(), &|k| dist(k, j)) == i).then_some((i as u32, j as u32))
            })
            .collect()
    }

    #[test]
    fn matches_brute_force_across_block_sizes_and_dimensions() {
        for (d, n, m) in [(33, 300, 260), (192, 90, 130), (1, 17, 23)] {
            let a = random_features(n, d, 1);
            let b = random_features(m, d, 2);
            let expect = brute(&a, &b);
            for (br, bc) in [(7, 11), (256, 2048), (1, 1)] {
                let p = MatchParams {
                    block_rows: br,
                    block_cols: bc,
                    ..MatchParams::default()
                };
                let got: Vec<_> = match_features(&a, &b, &p)
                    .expect("match")
                    .iter()
                    .map(|m| (m.source, m.target))
                    .collect();
                assert_eq!(got, expect, "d {d} blocks {br}×{bc}");
            }
        }
    }

    #[test]
    fn thinned_matching_is_brute_force_on_the_evenly_spread_source_rows() {
        let a = random_features(500, 48, 11);
        let b = random_features(430, 48, 12);
        let p = MatchParams {
            max_points: 100,
            ..MatchParams::default()
        };
        let got: Vec<(u32, u32)> = match_features(&a, &b, &p)
            .expect("match")
            .iter()
            .map(|m| (m.source, m.target))
            .collect();
        let (ta, ia) = a.evenly_thinned(100);
        assert_eq!(ia.len(), 100);
        assert!(ia.windows(2).all(|w| w[0] < w[1]) && ia[0] == 0 && *ia.last().unwrap() == 495);
        let want: Vec<(u32, u32)> = brute(&ta, &b)
            .into_iter()
            .map(|(i, j)| (ia[i as usize], j))
            .collect();
        assert!(!want.is_empty());
        assert_eq!(got, want);
        // A cap at or above both sizes changes nothing.
        let all = match_features(&a, &b, &MatchParams::default()).expect("match");
        let capped = match_features(
            &a,
            &b,
            &MatchParams {
                max_points: 500,
                ..MatchParams::default()
            },
        )
        .expect("match");
        assert_eq!(all, capped);
    }

    #[test]
    fn identical_sets_match_themselves_and_ratio_filters() {
        let a = random_features(200, 48, 3);
        let m = match_features(&a, &a, &MatchParams::default()).expect("match");
        assert_eq!(m.len(), 200);
        assert!(m.iter().all(|x| x.source == x.target && x.distance < 1e-2));
        let b = random_features(200, 48, 4);
        let all = match_features(&a, &b, &MatchParams::default())
            .expect("match")
            .len();
        let strict = match_features(
            &a,
            &b,
            &MatchParams {
                ratio: 0.8,
                ..MatchParams::default()
            },
        )
        .expect("match")
        .len();
        assert!(strict < all, "{strict} vs {all}");
    }

    #[test]
    fn bad_input_is_an_error() {
        let a = random_features(10, 33, 5);
        let b = random_features(10, 32, 6);
        assert!(matches!(
            match_features(&a, &b, &MatchParams::default()),
            Err(RegistrationError::DimensionMismatch { .. })
        ));
        let mut data = vec![0.0f32; 33 * 4];
        data[40] = f32::NAN;
        assert!(matches!(
            Features::new("q", vec![Point3::origin(); 4], data, 33),
            Err(RegistrationError::NonFiniteFeature { row: 1, .. })
        ));
        assert!(matches!(
            Features::new("q", vec![Point3::origin(); 4], vec![0.0; 5], 33),
            Err(RegistrationError::FeatureShape { .. })
        ));
    }
}
