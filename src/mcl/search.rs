//! Nearest map descriptors by blocked GEMM: squared distances ‖q − d‖² = ‖q‖² + ‖d‖² − 2 q·d over the whole
//! descriptor matrix at once (row norms precomputed), instead of a k-d tree, which is useless in 128–512 dimensions.

/// A row-major descriptor matrix with precomputed squared row norms.
#[derive(Debug, Clone)]
pub struct DescriptorMatrix {
    data: Vec<f32>,
    dim: usize,
    sq_norms: Vec<f32>,
}

use crate::linalg::matmul_abt;

/// Rows per parallel block of [`DescriptorMatrix::nearest`].
const NEAREST_BLOCK_ROWS: usize = 2048;

/// The dot-product kernel of the descriptor search.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DotKernel {
    /// Baseline x86-64 / any target: eight accumulators the compiler vectorises with SSE2.
    Portable,
    /// The fastest this CPU runs (AVX2 + FMA where detected at run time, else the portable one).
    Fastest,
}

/// A dot product of two equally long rows.
type DotFn = fn(&[f32], &[f32]) -> f32;

/// The fastest dot product this CPU runs, chosen once per search. The portable build targets baseline x86-64
/// (SSE2, no FMA), where the search over the descriptor matrix is compute-bound once the matrix sits in a
/// large L3; AVX2 with FMA halves the instructions per element.
fn dot_for_this_cpu() -> DotFn {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        return |a, b| {
            // SAFETY: both features were detected at run time just above.
            unsafe { dot_avx2_fma(a, b) }
        };
    }
    dot_portable
}

/// Dot product with eight independent accumulators (vectorisable, no reduction-order dependence on threads).
fn dot_portable(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// Dot product with four 8-wide fused multiply-add accumulators (hides the FMA latency), then the tail.
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dot_avx2_fma(a: &[f32], b: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let n = a.len().min(b.len());
    let (pa, pb) = (a.as_ptr(), b.as_ptr());
    let mut acc = [_mm256_setzero_ps(); 4];
    let mut i = 0;
    // SAFETY: every load reads 8 floats at offsets below `n`, inside both slices.
    unsafe {
        while i + 32 <= n {
            for (k, acc) in acc.iter_mut().enumerate() {
                let o = i + 8 * k;
                *acc =
                    _mm256_fmadd_ps(_mm256_loadu_ps(pa.add(o)), _mm256_loadu_ps(pb.add(o)), *acc);
            }
            i += 32;
        }
        while i + 8 <= n {
            acc[0] = _mm256_fmadd_ps(
                _mm256_loadu_ps(pa.add(i)),
                _mm256_loadu_ps(pb.add(i)),
                acc[0],
            );
            i += 8;
        }
    }
    let sum = _mm256_add_ps(_mm256_add_ps(acc[0], acc[1]), _mm256_add_ps(acc[2], acc[3]));
    let mut lanes = [0.0f32; 8];
    // SAFETY: `lanes` holds exactly 8 floats.
    unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), sum) };
    let tail: f32 = a[i..n].iter().zip(&b[i..n]).map(|(x, y)| x * y).sum();
    lanes.iter().sum::<f32>() + tail
}

impl DescriptorMatrix {
    /// Wraps `rows × dim` row-major descriptors.
    pub fn new(data: Vec<f32>, dim: usize) -> Self {
        assert!(
            dim > 0 && data.len().is_multiple_of(dim),
            "descriptor matrix is not rows × dim"
        );
        let sq_norms = data
            .chunks_exact(dim)
            .map(|r| r.iter().map(|v| v * v).sum())
            .collect();
        Self {
            data,
            dim,
            sq_norms,
        }
    }

    /// Number of descriptors.
    pub fn rows(&self) -> usize {
        self.sq_norms.len()
    }

    /// Descriptor length.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// One descriptor.
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }

    /// The raw row-major data.
    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }

    /// Squared distances from each of `queries` (row-major, `q × dim`) to every row: `q × rows`, row-major.
    pub fn squared_distances(&self, queries: &[f32]) -> Vec<f32> {
        let q = queries.len() / self.dim;
        let n = self.rows();
        let mut dots = vec![0.0f32; q * n];
        matmul_abt(queries, &self.data, q, n, self.dim, &mut dots, true);
        for (qi, qrow) in queries.chunks_exact(self.dim).enumerate() {
            let qn: f32 = qrow.iter().map(|v| v * v).sum();
            for (j, d) in dots[qi * n..(qi + 1) * n].iter_mut().enumerate() {
                *d = (qn + self.sq_norms[j] - 2.0 * *d).max(0.0);
            }
        }
        dots
    }

    /// Indices and Euclidean distances of the `b` rows nearest to `query`, nearest first (ties by index).
    ///
    /// One query against the matrix is a matrix–vector product bound by memory bandwidth (36k × 512 f32 is
    /// 74 MB): rows are streamed once, in parallel blocks, each block keeping its own best `b`, so no distance
    /// vector is materialised.
    pub fn nearest(&self, query: &[f32], b: usize) -> Vec<(usize, f32)> {
        self.nearest_with(query, b, DotKernel::Fastest)
    }

    /// [`Self::nearest`] with a chosen dot-product kernel (the benchmark compares them in one run).
    ///
    /// A query may hold several `dim`-long vectors (an oriented descriptor's copies of one scan turned by
    /// several yaws): a row is then as near as the nearest of them.
    pub fn nearest_with(&self, query: &[f32], b: usize, kernel: DotKernel) -> Vec<(usize, f32)> {
        use rayon::prelude::*;
        let n = self.rows();
        let b = b.min(n);
        if b == 0 || query.is_empty() || !query.len().is_multiple_of(self.dim) {
            return vec![];
        }
        let vectors: Vec<(&[f32], f32)> = query
            .chunks_exact(self.dim)
            .map(|q| (q, q.iter().map(|v| v * v).sum()))
            .collect();
        let cmp = |x: &(f32, usize), y: &(f32, usize)| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1));
        let dot = match kernel {
            DotKernel::Portable => dot_portable,
            DotKernel::Fastest => dot_for_this_cpu(),
        };
        let mut best: Vec<(f32, usize)> = self
            .data
            .par_chunks(NEAREST_BLOCK_ROWS * self.dim)
            .enumerate()
            .flat_map_iter(|(blk, rows)| {
                let first = blk * NEAREST_BLOCK_ROWS;
                let mut local: Vec<(f32, usize)> = rows
                    .chunks_exact(self.dim)
                    .enumerate()
                    .map(|(r, row)| {
                        let j = first + r;
                        let d2 = vectors
                            .iter()
                            .map(|&(q, qn)| qn + self.sq_norms[j] - 2.0 * dot(q, row))
                            .fold(f32::INFINITY, f32::min);
                        (d2.max(0.0), j)
                    })
                    .collect();
                if local.len() > b {
                    local.select_nth_unstable_by(b - 1, cmp);
                    local.truncate(b);
                }
                local
            })
            .collect();
        if best.len() > b {
            best.select_nth_unstable_by(b - 1, cmp);
            best.truncate(b);
        }
        best.sort_by(cmp);
        best.into_iter().map(|(d, i)| (i, d.sqrt())).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_dot_product_kernel_matches_the_definition() {
        // Lengths around the 8- and 32-wide loops' edges, and the descriptor sizes in use.
        for n in [0, 1, 7, 8, 9, 31, 32, 33, 63, 128, 160, 511, 512] {
            let a: Vec<f32> = (0..n).map(|i| ((i * 31 % 17) as f32 - 8.0) / 7.0).collect();
            let b: Vec<f32> = (0..n).map(|i| ((i * 13 % 11) as f32 - 5.0) / 3.0).collect();
            let want: f64 = a.iter().zip(&b).map(|(x, y)| *x as f64 * *y as f64).sum();
            for (name, dot) in [
                ("portable", dot_portable as DotFn),
                ("chosen", dot_for_this_cpu()),
            ] {
                let got = dot(&a, &b) as f64;
                assert!(
                    (got - want).abs() < 1e-4 * (1.0 + want.abs()),
                    "{name}, n = {n}: {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn gemm_distances_match_direct_computation() {
        let dim = 37;
        let rows = 300;
        let data: Vec<f32> = (0..rows * dim)
            .map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0)
            .collect();
        let m = DescriptorMatrix::new(data.clone(), dim);
        let q: Vec<f32> = (0..dim).map(|i| (i as f32 * 0.37).sin()).collect();
        let d2 = m.squared_distances(&q);
        for j in 0..rows {
            let direct: f32 = data[j * dim..(j + 1) * dim]
                .iter()
                .zip(&q)
                .map(|(a, b)| (a - b) * (a - b))
                .sum();
            assert!(
                (d2[j] - direct).abs() < 1e-3 * (1.0 + direct),
                "{j}: {} vs {direct}",
                d2[j]
            );
        }
        let near = m.nearest(&q, 5);
        let mut brute: Vec<(f32, usize)> = d2
            .iter()
            .copied()
            .enumerate()
            .map(|(i, d)| (d, i))
            .collect();
        brute.sort_by(|a, b| a.0.total_cmp(&b.0));
        assert_eq!(
            near.iter().map(|n| n.0).collect::<Vec<_>>(),
            brute[..5].iter().map(|b| b.1).collect::<Vec<_>>()
        );
        assert_eq!(m.nearest(m.row(42), 1)[0].0, 42);
        // A query of three vectors: each row is as near as the nearest of them.
        let mut three = m.row(7).to_vec();
        three.extend_from_slice(&q);
        three.extend_from_slice(m.row(99));
        let near3 = m.nearest(&three, 3);
        assert_eq!(near3[0].0.min(near3[1].0), 7);
        assert_eq!(near3[0].0.max(near3[1].0), 99);
        assert!(near3[0].1 < 1e-2 && near3[1].1 < 1e-2, "{near3:?}");
        assert!(m.nearest(&q[..dim - 1], 3).is_empty());
        let portable = m.nearest_with(&q, 5, DotKernel::Portable);
        assert_eq!(
            portable.iter().map(|n| n.0).collect::<Vec<_>>(),
            near.iter().map(|n| n.0).collect::<Vec<_>>()
        );
    }
}
