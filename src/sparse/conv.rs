//! The fused sparse convolution: per kernel offset, gather the input rows into a reused scratch buffer, one GEMM
//! with the offset's weight slice, scatter-add into the output (rayon-parallel; rows are unique within an offset,
//! so the scatter is race-free). The identity (centre) offset is one direct GEMM. Weights are packed
//! `[K, Cin, Cout]` (row-major `Cin × Cout` slice per offset, ME layout). Also the hand-written backward
//! (dX, dW) and a candle [`CustomOp2`] wrapper so autodiff flows through it.
//!
//! Only f32 and f64 are supported. No kernel-map construction here.

use super::SparseError;
use super::kernel_map::KernelMap;
use candle_core::{CpuStorage, CustomOp2, DType, Layout, Shape, Storage, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;
use std::sync::Arc;

/// Element types the kernel supports (f32 for inference and training, f64 for gradient checks).
pub trait Elem:
    Copy + Send + Sync + Default + std::ops::AddAssign + std::ops::Mul<Output = Self> + 'static
{
    /// The value 1.
    const ONE: Self;
}
impl Elem for f32 {
    const ONE: Self = 1.0;
}
impl Elem for f64 {
    const ONE: Self = 1.0;
}

#[derive(Clone, Copy)]
struct SyncPtr<T>(*mut T);
unsafe impl<T> Send for SyncPtr<T> {}
unsafe impl<T> Sync for SyncPtr<T> {}

/// Minimum rows per rayon task in gathers and scatters.
const MIN_ROWS: usize = 256;

/// `dst (m × n) (+)= a (m × k) · b (k × n)`, every matrix described by (pointer, row stride, column stride).
#[allow(clippy::too_many_arguments)]
#[inline]
fn matmul<T: Elem>(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut T,
    dst_rs: usize,
    accumulate: bool,
    a: *const T,
    a_rs: isize,
    a_cs: isize,
    b: *const T,
    b_rs: isize,
    b_cs: isize,
) {
    if m == 0 || n == 0 {
        return;
    }
    let par = if m * n * k >= 1 << 15 {
        Parallelism::Rayon(0)
    } else {
        Parallelism::None
    };
    // SAFETY: callers pass pointers to buffers holding the described matrices; `dst` does not alias `a`/`b`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            accumulate,
            a,
            a_cs,
            a_rs,
            b,
            b_cs,
            b_rs,
            T::ONE,
            T::ONE,
            false,
            false,
            false,
            par,
        );
    }
}

fn gather<T: Elem>(src: &[T], rows: &[u32], width: usize, dst: &mut [T]) {
    dst[..rows.len() * width]
        .par_chunks_mut(width)
        .with_min_len(MIN_ROWS)
        .zip(rows.par_iter())
        .for_each(|(d, &r)| {
            let r = r as usize * width;
            d.copy_from_slice(&src[r..r + width]);
        });
}

fn scatter_add<T: Elem>(src: &[T], rows: &[u32], width: usize, dst: &mut [T]) {
    let ptr = SyncPtr(dst.as_mut_ptr());
    let len = dst.len();
    src[..rows.len() * width]
        .par_chunks(width)
        .with_min_len(MIN_ROWS)
        .zip(rows.par_iter())
        .for_each(|(s, &r)| {
            let p = ptr;
            let off = r as usize * width;
            assert!(off + width <= len);
            // SAFETY: rows are unique within one offset (KernelMap invariant), so no two tasks write one row;
            // the bound is checked above.
            let d = unsafe { std::slice::from_raw_parts_mut(p.0.add(off), width) };
            for (a, b) in d.iter_mut().zip(s) {
                *a += *b;
            }
        });
}

fn check(
    map: &KernelMap,
    x_len: usize,
    w_len: usize,
    cin: usize,
    cout: usize,
) -> Result<(), SparseError> {
    if x_len != map.n_in * cin {
        return Err(SparseError::Shape(format!(
            "input has {x_len} values, kernel map wants {} rows × {cin}",
            map.n_in
        )));
    }
    if w_len != map.volume * cin * cout {
        return Err(SparseError::Shape(format!(
            "weights have {w_len} values, want {} × {cin} × {cout}",
            map.volume
        )));
    }
    Ok(())
}

/// Inputs with at most this many channels use the output-major direct kernel (the K = 5 stem has Cin = 1, where
/// per-offset GEMMs would be all overhead).
const DIRECT_MAX_CIN: usize = 2;

/// Output-major direct kernel for tiny Cin: per output row (rayon), accumulate `x[i][c] · W[k][c][:]` over its
/// (input, offset) list in ascending offset order.
fn forward_direct<T: Elem>(map: &KernelMap, x: &[T], w: &[T], cin: usize, cout: usize) -> Vec<T> {
    let n = map.n_out;
    let mut start = vec![0usize; n + 1];
    for k in 0..map.volume {
        if map.identity == Some(k) {
            start[1..].iter_mut().for_each(|s| *s += 1);
        } else {
            for &o in map.offset_pairs(k).1 {
                start[o as usize + 1] += 1;
            }
        }
    }
    for i in 0..n {
        start[i + 1] += start[i];
    }
    let mut fill = start.clone();
    let mut list = vec![(0u32, 0u32); start[n]];
    for k in 0..map.volume {
        if map.identity == Some(k) {
            for o in 0..n {
                list[fill[o]] = (o as u32, k as u32);
                fill[o] += 1;
            }
        } else {
            let (ins, outs) = map.offset_pairs(k);
            for (&i, &o) in ins.iter().zip(outs) {
                list[fill[o as usize]] = (i, k as u32);
                fill[o as usize] += 1;
            }
        }
    }
    let mut out = vec![T::default(); n * cout];
    out.par_chunks_mut(cout)
        .with_min_len(64)
        .enumerate()
        .for_each(|(o, row)| {
            for &(i, k) in &list[start[o]..start[o + 1]] {
                for c in 0..cin {
                    let xv = x[i as usize * cin + c];
                    let wr = &w[(k as usize * cin + c) * cout..][..cout];
                    for (r, &wv) in row.iter_mut().zip(wr) {
                        *r += xv * wv;
                    }
                }
            }
        });
    out
}

/// Forward: `out[o] = Σ_k Σ_{(i, o) ∈ pairs_k} x[i] · W[k]`, `x` row-major `[n_in, cin]`, `w` `[K, cin, cout]`;
/// returns `[n_out, cout]`.
pub fn sparse_conv_forward<T: Elem>(
    map: &KernelMap,
    x: &[T],
    w: &[T],
    cin: usize,
    cout: usize,
) -> Result<Vec<T>, SparseError> {
    check(map, x.len(), w.len(), cin, cout)?;
    if cin <= DIRECT_MAX_CIN && map.volume > 1 {
        return Ok(forward_direct(map, x, w, cin, cout));
    }
    let mut out = vec![T::default(); map.n_out * cout];
    let wk = |k: usize| w[k * cin * cout..].as_ptr();
    if let Some(c) = map.identity {
        matmul(
            map.n_out,
            cout,
            cin,
            out.as_mut_ptr(),
            cout,
            false,
            x.as_ptr(),
            cin as isize,
            1,
            wk(c),
            cout as isize,
            1,
        );
    }
    let max = (0..map.volume)
        .filter(|&k| Some(k) != map.identity)
        .map(|k| map.pairs(k))
        .max()
        .unwrap_or(0);
    let mut xin = vec![T::default(); max * cin];
    let mut prod = vec![T::default(); max * cout];
    for k in 0..map.volume {
        let (ins, outs) = map.offset_pairs(k);
        if ins.is_empty() {
            continue;
        }
        gather(x, ins, cin, &mut xin);
        matmul(
            ins.len(),
            cout,
            cin,
            prod.as_mut_ptr(),
            cout,
            false,
            xin.as_ptr(),
            cin as isize,
            1,
            wk(k),
            cout as isize,
            1,
        );
        scatter_add(&prod, outs, cout, &mut out);
    }
    Ok(out)
}

/// Backward: given `g = ∂L/∂out` `[n_out, cout]`, returns `(∂L/∂x [n_in, cin], ∂L/∂W [K, cin, cout])`.
pub fn sparse_conv_backward<T: Elem>(
    map: &KernelMap,
    x: &[T],
    w: &[T],
    g: &[T],
    cin: usize,
    cout: usize,
) -> Result<(Vec<T>, Vec<T>), SparseError> {
    check(map, x.len(), w.len(), cin, cout)?;
    if g.len() != map.n_out * cout {
        return Err(SparseError::Shape(format!(
            "output gradient has {} values, want {} × {cout}",
            g.len(),
            map.n_out
        )));
    }
    let mut dx = vec![T::default(); map.n_in * cin];
    let mut dw = vec![T::default(); w.len()];
    let (ci, co) = (cin as isize, cout as isize);
    if let Some(c) = map.identity {
        let woff = c * cin * cout;
        // dX = G · W[c]ᵀ; W[c]ᵀ as (cout × cin): row stride 1, column stride cout.
        matmul(
            map.n_in,
            cin,
            cout,
            dx.as_mut_ptr(),
            cin,
            false,
            g.as_ptr(),
            co,
            1,
            w[woff..].as_ptr(),
            1,
            co,
        );
        // dW[c] = Xᵀ · G; Xᵀ as (cin × n): row stride 1, column stride cin.
        matmul(
            cin,
            cout,
            map.n_in,
            dw[woff..].as_mut_ptr(),
            cout,
            false,
            x.as_ptr(),
            1,
            ci,
            g.as_ptr(),
            co,
            1,
        );
    }
    let max = (0..map.volume)
        .filter(|&k| Some(k) != map.identity)
        .map(|k| map.pairs(k))
        .max()
        .unwrap_or(0);
    let mut xin = vec![T::default(); max * cin];
    let mut gk = vec![T::default(); max * cout];
    let mut dxk = vec![T::default(); max * cin];
    for k in 0..map.volume {
        let (ins, outs) = map.offset_pairs(k);
        if ins.is_empty() {
            continue;
        }
        let n = ins.len();
        let woff = k * cin * cout;
        gather(x, ins, cin, &mut xin);
        gather(g, outs, cout, &mut gk);
        matmul(
            cin,
            cout,
            n,
            dw[woff..].as_mut_ptr(),
            cout,
            false,
            xin.as_ptr(),
            1,
            ci,
            gk.as_ptr(),
            co,
            1,
        );
        matmul(
            n,
            cin,
            cout,
            dxk.as_mut_ptr(),
            cin,
            false,
            gk.as_ptr(),
            co,
            1,
            w[woff..].as_ptr(),
            1,
            co,
        );
        scatter_add(&dxk, ins, cin, &mut dx);
    }
    Ok((dx, dw))
}

/// The sparse convolution as a candle op on `(x [n_in, cin], W [K, cin, cout])`, with a hand-written backward.
#[derive(Debug, Clone)]
pub struct SparseConvOp {
    /// The kernel map (shared by every conv that uses it in one forward).
    pub map: Arc<KernelMap>,
}

fn cpu_slice<'a, T: candle_core::WithDType>(
    s: &'a CpuStorage,
    l: &Layout,
) -> candle_core::Result<&'a [T]> {
    let all = s.as_slice::<T>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&all[a..b]),
        None => Err(candle_core::Error::Msg(
            "sparse conv needs contiguous tensors".into(),
        )),
    }
}

fn dims(l1: &Layout, l2: &Layout) -> candle_core::Result<(usize, usize)> {
    let (_, cin) = l1.shape().dims2()?;
    let (_, wcin, cout) = l2.shape().dims3()?;
    if wcin != cin {
        candle_core::bail!("sparse conv: input has {cin} channels, weights expect {wcin}");
    }
    Ok((cin, cout))
}

fn sparse_err(e: SparseError) -> candle_core::Error {
    candle_core::Error::Msg(e.to_string())
}

impl CustomOp2 for SparseConvOp {
    fn name(&self) -> &'static str {
        "sparse-conv"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (cin, cout) = dims(l1, l2)?;
        let shape = Shape::from((self.map.n_out, cout));
        match (s1, s2) {
            (CpuStorage::F32(_), CpuStorage::F32(_)) => {
                let out = sparse_conv_forward(
                    &self.map,
                    cpu_slice::<f32>(s1, l1)?,
                    cpu_slice(s2, l2)?,
                    cin,
                    cout,
                )
                .map_err(sparse_err)?;
                Ok((CpuStorage::F32(out), shape))
            }
            (CpuStorage::F64(_), CpuStorage::F64(_)) => {
                let out = sparse_conv_forward(
                    &self.map,
                    cpu_slice::<f64>(s1, l1)?,
                    cpu_slice(s2, l2)?,
                    cin,
                    cout,
                )
                .map_err(sparse_err)?;
                Ok((CpuStorage::F64(out), shape))
            }
            _ => candle_core::bail!("sparse conv supports f32 or f64 inputs of one dtype"),
        }
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (x, w, grad) = (x.contiguous()?, w.contiguous()?, grad.contiguous()?);
        let (cin, cout) = dims(x.layout(), w.layout())?;
        let (xs, xl) = x.storage_and_layout();
        let (ws, wl) = w.storage_and_layout();
        let (gs, gl) = grad.storage_and_layout();
        let (Storage::Cpu(xs), Storage::Cpu(ws), Storage::Cpu(gs)) = (&*xs, &*ws, &*gs) else {
            candle_core::bail!("sparse conv backward runs on the CPU only");
        };
        let dev = x.device();
        match x.dtype() {
            DType::F32 => {
                let (dx, dw) = sparse_conv_backward(
                    &self.map,
                    cpu_slice::<f32>(xs, xl)?,
                    cpu_slice(ws, wl)?,
                    cpu_slice(gs, gl)?,
                    cin,
                    cout,
                )
                .map_err(sparse_err)?;
                Ok((
                    Some(Tensor::from_vec(dx, x.shape(), dev)?),
                    Some(Tensor::from_vec(dw, w.shape(), dev)?),
                ))
            }
            DType::F64 => {
                let (dx, dw) = sparse_conv_backward(
                    &self.map,
                    cpu_slice::<f64>(xs, xl)?,
                    cpu_slice(ws, wl)?,
                    cpu_slice(gs, gl)?,
                    cin,
                    cout,
                )
                .map_err(sparse_err)?;
                Ok((
                    Some(Tensor::from_vec(dx, x.shape(), dev)?),
                    Some(Tensor::from_vec(dw, w.shape(), dev)?),
                ))
            }
            d => candle_core::bail!("sparse conv backward: unsupported dtype {d:?}"),
        }
    }
}

/// Applies the sparse convolution of `map` to features `x [n_in, cin]` with packed weights `w [K, cin, cout]`.
pub fn sparse_conv(x: &Tensor, w: &Tensor, map: &Arc<KernelMap>) -> candle_core::Result<Tensor> {
    x.contiguous()?
        .apply_op2(&w.contiguous()?, SparseConvOp { map: map.clone() })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sparse::coords::CoordMap;
    use crate::sparse::kernel_map::{strided_map, submanifold_map};
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_coords(n: usize, extent: i32, seed: u64) -> Vec<[i32; 4]> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut seen = std::collections::HashSet::new();
        let mut out = Vec::new();
        while out.len() < n {
            let c = [
                0,
                rng.random_range(-extent..extent),
                rng.random_range(-extent..extent),
                rng.random_range(-extent / 2..extent / 2),
            ];
            if seen.insert(c) {
                out.push(c);
            }
        }
        out
    }

    /// Direct definition, one output at a time, from the kernel map's pair lists.
    fn naive(map: &KernelMap, x: &[f64], w: &[f64], cin: usize, cout: usize) -> Vec<f64> {
        let mut out = vec![0.0; map.n_out * cout];
        for k in 0..map.volume {
            let pairs: Vec<(usize, usize)> = if map.identity == Some(k) {
                (0..map.n_out).map(|i| (i, i)).collect()
            } else {
                let (a, b) = map.offset_pairs(k);
                a.iter()
                    .zip(b)
                    .map(|(&i, &o)| (i as usize, o as usize))
                    .collect()
            };
            for (i, o) in pairs {
                for c in 0..cin {
                    for d in 0..cout {
                        out[o * cout + d] += x[i * cin + c] * w[(k * cin + c) * cout + d];
                    }
                }
            }
        }
        out
    }

    fn rand_vec(n: usize, rng: &mut ChaCha8Rng) -> Vec<f64> {
        (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    /// Central finite differences of L = Σ r ⊙ conv(x, W) against the custom op's backward, in f64.
    fn grad_check(map: Arc<KernelMap>, cin: usize, cout: usize, seed: u64) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let dev = Device::Cpu;
        let xv = rand_vec(map.n_in * cin, &mut rng);
        let wv = rand_vec(map.volume * cin * cout, &mut rng);
        let rv = rand_vec(map.n_out * cout, &mut rng);
        let fwd = naive(&map, &xv, &wv, cin, cout);
        let fast = sparse_conv_forward(&map, &xv, &wv, cin, cout).unwrap();
        for (a, b) in fwd.iter().zip(&fast) {
            assert!((a - b).abs() < 1e-10, "forward differs: {a} vs {b}");
        }
        let x = Var::from_vec(xv.clone(), (map.n_in, cin), &dev).unwrap();
        let w = Var::from_vec(wv.clone(), (map.volume, cin, cout), &dev).unwrap();
        let r = Tensor::from_vec(rv.clone(), (map.n_out, cout), &dev).unwrap();
        let loss = (sparse_conv(&x, &w, &map).unwrap() * &r)
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        let gx = grads
            .get(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        let gw = grads
            .get(&w)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        let loss_of = |xv: &[f64], wv: &[f64]| -> f64 {
            naive(&map, xv, wv, cin, cout)
                .iter()
                .zip(&rv)
                .map(|(a, b)| a * b)
                .sum()
        };
        let h = 1e-6;
        for _ in 0..12 {
            let i = rng.random_range(0..xv.len());
            let (mut p, mut m) = (xv.clone(), xv.clone());
            p[i] += h;
            m[i] -= h;
            let fd = (loss_of(&p, &wv) - loss_of(&m, &wv)) / (2.0 * h);
            assert!(
                (fd - gx[i]).abs() < 1e-6 * (1.0 + fd.abs()),
                "dx[{i}]: fd {fd} vs {}",
                gx[i]
            );
            let j = rng.random_range(0..wv.len());
            let (mut p, mut m) = (wv.clone(), wv.clone());
            p[j] += h;
            m[j] -= h;
            let fd = (loss_of(&xv, &p) - loss_of(&xv, &m)) / (2.0 * h);
            assert!(
                (fd - gw[j]).abs() < 1e-6 * (1.0 + fd.abs()),
                "dw[{j}]: fd {fd} vs {}",
                gw[j]
            );
        }
    }

    #[test]
    fn stride1_conv_matches_definition_and_gradients() {
        let m = CoordMap::new(random_coords(400, 6, 1), 1).unwrap();
        grad_check(Arc::new(submanifold_map(&m, 3)), 3, 5, 2);
        grad_check(Arc::new(submanifold_map(&m, 5)), 1, 4, 3);
        grad_check(Arc::new(KernelMap::identity(m.len())), 4, 3, 4);
    }

    #[test]
    fn strided_and_transposed_conv_gradients() {
        let m = CoordMap::new(random_coords(300, 5, 5), 1).unwrap();
        let (_, km) = strided_map(&m).unwrap();
        grad_check(Arc::new(km.clone()), 3, 4, 6);
        grad_check(Arc::new(km.transposed()), 4, 3, 7);
    }

    #[test]
    fn f32_forward_agrees_with_f64() {
        let m = CoordMap::new(random_coords(2000, 12, 8), 1).unwrap();
        let km = submanifold_map(&m, 3);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let x = rand_vec(km.n_in * 16, &mut rng);
        let w = rand_vec(27 * 16 * 32, &mut rng);
        let want = sparse_conv_forward(&km, &x, &w, 16, 32).unwrap();
        let xf: Vec<f32> = x.iter().map(|&v| v as f32).collect();
        let wf: Vec<f32> = w.iter().map(|&v| v as f32).collect();
        let got = sparse_conv_forward(&km, &xf, &wf, 16, 32).unwrap();
        for (a, b) in want.iter().zip(&got) {
            assert!((a - *b as f64).abs() < 1e-4);
        }
        assert!(matches!(
            sparse_conv_forward(&km, &xf[1..], &wf, 16, 32),
            Err(SparseError::Shape(_))
        ));
    }
}
