//! Dense f32 matrix products shared by the layers above (descriptor search, feature matching): one safe wrapper
//! around the `gemm` crate, so the unsafe pointer-and-stride call lives in exactly one place.

/// `dst (m×n) = a (m×k) · bᵀ`, with `a` row-major `m×k` and `b` row-major `n×k`. `parallel` lets gemm use the
/// rayon pool; callers that already parallelise over blocks pass `false`.
///
/// Panics if a buffer is shorter than its shape says (a caller bug, never input-dependent).
pub fn matmul_abt(
    a: &[f32],
    b: &[f32],
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    parallel: bool,
) {
    assert!(
        a.len() >= m * k && b.len() >= n * k && dst.len() >= m * n,
        "matmul_abt: buffer too small"
    );
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        dst[..m * n].fill(0.0);
        return;
    }
    let parallelism = if parallel {
        gemm::Parallelism::Rayon(0)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the assert above bounds every index gemm touches: dst is m×n row-major (row stride n, column
    // stride 1), a is m×k row-major, and bᵀ is read as k×n with row stride 1 and column stride k; dst is a
    // unique borrow, so it aliases neither input.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.as_ptr(),
            1,
            k as isize,
            b.as_ptr(),
            k as isize,
            1,
            0.0f32,
            1.0f32,
            false,
            false,
            false,
            parallelism,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_naive_product() {
        let (m, n, k) = (5, 7, 3);
        let a: Vec<f32> = (0..m * k).map(|i| i as f32 * 0.5 - 3.0).collect();
        let b: Vec<f32> = (0..n * k).map(|i| (i as f32).sin()).collect();
        for parallel in [false, true] {
            let mut d = vec![0.0; m * n];
            matmul_abt(&a, &b, m, n, k, &mut d, parallel);
            for i in 0..m {
                for j in 0..n {
                    let want: f32 = (0..k).map(|t| a[i * k + t] * b[j * k + t]).sum();
                    assert!((d[i * n + j] - want).abs() < 1e-5);
                }
            }
        }
    }
}
