//! Multi-head scaled dot-product attention as one fused op with its own backward, reading the
//! heads in place from the projections.
//!
//! Built from candle's ops, attention was a chain of copies: q, k and v each narrowed out of the
//! stacked projection, reshaped and transposed to `[b, h, len, d]` and made contiguous, q scaled,
//! two batched matmuls and a softmax, and the output transposed back and copied; backward
//! walked the same chain the other way, and each narrow's gradient was padded with zeros to the
//! full projection width and added. Here one kernel per (sample, head) pair calls gemm with the
//! row and column strides of the projection itself, keeps the softmax probabilities for the
//! backward, and writes every gradient straight into its columns of one buffer.
//!
//! Tasks are the (sample, head) pairs, split over rayon's threads: each task's arithmetic is the
//! same whatever thread runs it, so the bits do not depend on the thread count.

use crate::kernels::{max8, slice, sum8_zip, Real, PAR_MIN};
use candle_core::{
    backend::BackendStorage, CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor,
};
use rayon::prelude::*;
use std::sync::{Arc, Mutex};

/// The shapes of one attention: queries `[b, n, cq]` with q in columns `q_off..q_off + h d`,
/// keys and values `[b, m, ckv]` with k and v at `k_off` and `v_off`.
#[derive(Debug, Clone, Copy)]
struct Dims {
    b: usize,
    n: usize,
    m: usize,
    cq: usize,
    ckv: usize,
    heads: usize,
    d: usize,
    q_off: usize,
    k_off: usize,
    v_off: usize,
    scale: f64,
}

impl Dims {
    fn inner(&self) -> usize {
        self.heads * self.d
    }

    fn tasks(&self) -> usize {
        self.b * self.heads
    }

    fn parallel(&self) -> bool {
        self.b * self.n * self.m * self.heads >= PAR_MIN && rayon::current_num_threads() > 1
    }
}

/// The softmax probabilities of the forward pass, `[b, h, n, m]`, kept for the backward.
#[derive(Debug)]
enum Probs {
    F32(Vec<f32>),
    F64(Vec<f64>),
}

type Saved = Arc<Mutex<Option<Probs>>>;

fn poisoned() -> candle_core::Error {
    candle_core::Error::Msg("attention: the saved probabilities' lock was poisoned by a panic".into())
}

/// A raw pointer that tasks writing disjoint parts of one buffer may share.
#[derive(Clone, Copy)]
struct Ptr<T>(*mut T);
unsafe impl<T> Send for Ptr<T> {}
unsafe impl<T> Sync for Ptr<T> {}

/// `dst [rows x cols] = lhs [rows x k] . rhs [k x cols]`, each with its row and column strides.
/// SAFETY (caller): every addressed element lies inside its buffer, and `dst` overlaps nothing
/// another thread writes.
#[allow(clippy::too_many_arguments)]
#[inline]
unsafe fn mm<T: Real + 'static>(
    (rows, cols, k): (usize, usize, usize),
    dst: *mut T,
    (dst_rs, dst_cs): (usize, usize),
    lhs: *const T,
    (lhs_rs, lhs_cs): (usize, usize),
    rhs: *const T,
    (rhs_rs, rhs_cs): (usize, usize),
    beta: T,
) {
    gemm::gemm(
        rows,
        cols,
        k,
        dst,
        dst_cs as isize,
        dst_rs as isize,
        false,
        lhs,
        lhs_cs as isize,
        lhs_rs as isize,
        rhs,
        rhs_cs as isize,
        rhs_rs as isize,
        T::zero(),
        beta,
        false,
        false,
        false,
        gemm::Parallelism::None,
    )
}

#[inline(always)]
fn softmax_in_place<T: Real>(row: &mut [T]) {
    let mx = max8(row);
    row.iter_mut().for_each(|v| *v = (*v - mx).fexp());
    let inv = T::one() / sum8_zip(row, row, row, |v, _, _| v);
    row.iter_mut().for_each(|v| *v = *v * inv);
}

/// An output buffer that the attention's gemms write whole; zeroed where an inner dimension is
/// empty (no keys, no queries or no head width), where gemm writes nothing.
fn buffer<T: Real>(len: usize, s: &Dims) -> Vec<T> {
    if s.n == 0 || s.m == 0 || s.d == 0 {
        vec![T::zero(); len]
    } else {
        crate::kernels::filled_by_kernel(len)
    }
}

fn run_tasks(dims: &Dims, f: impl Fn(usize) + Sync + Send) {
    if dims.parallel() {
        (0..dims.tasks()).into_par_iter().for_each(f);
    } else {
        (0..dims.tasks()).for_each(f);
    }
}

/// Forward: the output `[b, n, h d]` and the probabilities `[b, h, n, m]`.
fn forward<T: Real + 'static>(q: &[T], kv: &[T], s: &Dims) -> (Vec<T>, Vec<T>) {
    let (n, m, d, inner) = (s.n, s.m, s.d, s.inner());
    // every element written below: the tasks' gemms (inner dimensions d and m) cover all of
    // `probs` and all `h d` columns of `out`
    let mut out = buffer::<T>(s.b * n * inner, s);
    let mut probs = buffer::<T>(s.tasks() * n * m, s);
    let (op, pp) = (Ptr(out.as_mut_ptr()), Ptr(probs.as_mut_ptr()));
    let scale = <T as candle_core::WithDType>::from_f64(s.scale);
    run_tasks(s, |t| {
        let (bi, hi) = (t / s.heads, t % s.heads);
        let (op, pp) = (op, pp);
        // SAFETY: task t writes probs[t n m ..][.. n m] and out's columns hi d .. (hi + 1) d of
        // sample bi's rows: disjoint across tasks; reads stay inside q and kv (dims from layouts).
        unsafe {
            let qp = q.as_ptr().add(bi * n * s.cq + s.q_off + hi * d);
            let kp = kv.as_ptr().add(bi * m * s.ckv + s.k_off + hi * d);
            let vp = kv.as_ptr().add(bi * m * s.ckv + s.v_off + hi * d);
            let p = pp.0.add(t * n * m);
            // S = scale q k^T: k^T's (feature i, key j) is kp[j ckv + i]
            mm((n, m, d), p, (m, 1), qp, (s.cq, 1), kp, (1, s.ckv), scale);
            let rows = std::slice::from_raw_parts_mut(p, n * m);
            softmax_rows_best(rows, m);
            mm((n, d, m), op.0.add(bi * n * inner + hi * d), (inner, 1), p, (m, 1), vp, (s.ckv, 1), T::one());
        }
    });
    (out, probs)
}

/// Backward into `dq` (laid out as q, `[b, n, cq]`) and `dkv` (as kv): the same buffer in
/// self-attention, whose q, k and v columns are disjoint. Columns that are none of q, k or v
/// stay zero.
fn backward<T: Real + 'static>(q: &[T], kv: &[T], probs: &[T], g: &[T], s: &Dims, dq: Ptr<T>, dkv: Ptr<T>) {
    let (n, m, d, inner) = (s.n, s.m, s.d, s.inner());
    let scale = <T as candle_core::WithDType>::from_f64(s.scale);
    run_tasks(s, |t| {
        let (bi, hi) = (t / s.heads, t % s.heads);
        let (dq, dkv) = (dq, dkv);
        // written whole by the dP gemm (inner dimension d)
        let mut ds = buffer(n * m, s);
        // SAFETY: as in `forward`; task t writes only columns hi d .. (hi + 1) d of q, k and v in
        // sample bi's rows of dq / dkv, which no other task writes.
        unsafe {
            let qp = q.as_ptr().add(bi * n * s.cq + s.q_off + hi * d);
            let kp = kv.as_ptr().add(bi * m * s.ckv + s.k_off + hi * d);
            let vp = kv.as_ptr().add(bi * m * s.ckv + s.v_off + hi * d);
            let p = probs.as_ptr().add(t * n * m);
            let gp = g.as_ptr().add(bi * n * inner + hi * d);
            let dqp = dq.0.add(bi * n * s.cq + s.q_off + hi * d);
            let dkp = dkv.0.add(bi * m * s.ckv + s.k_off + hi * d);
            let dvp = dkv.0.add(bi * m * s.ckv + s.v_off + hi * d);
            // dV = P^T dO
            mm((m, d, n), dvp, (s.ckv, 1), p, (1, m), gp, (inner, 1), T::one());
            // dP = dO V^T
            mm((n, m, d), ds.as_mut_ptr(), (m, 1), gp, (inner, 1), vp, (1, s.ckv), T::one());
            // dS = scale P (dP - rowsum(P dP))
            let pr = std::slice::from_raw_parts(p, n * m);
            softmax_grad_best(&mut ds, pr, m, scale);
            // dQ = dS K, dK = dS^T Q
            mm((n, d, m), dqp, (s.cq, 1), ds.as_ptr(), (m, 1), kp, (s.ckv, 1), T::one());
            mm((m, d, n), dkp, (s.ckv, 1), ds.as_ptr(), (1, m), qp, (s.cq, 1), T::one());
        }
    });
}

/// [`softmax_in_place`] over rows of `m`, compiled for AVX2 + FMA where the CPU has them.
fn softmax_rows_best<T: Real>(rows: &mut [T], m: usize) {
    #[inline(always)]
    fn each<T: Real>(rows: &mut [T], m: usize) {
        for r in rows.chunks_exact_mut(m) {
            softmax_in_place(r);
        }
    }
    #[cfg(target_arch = "x86_64")]
    if crate::kernels::has_avx512() {
        #[target_feature(enable = "avx512f,avx2,fma")]
        fn avx512<T: Real>(rows: &mut [T], m: usize) {
            each(rows, m)
        }
        // SAFETY: the CPU has AVX-512F, AVX2 and FMA (checked).
        unsafe { avx512(rows, m) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if crate::kernels::has_avx2() {
        #[target_feature(enable = "avx2,fma")]
        fn avx2<T: Real>(rows: &mut [T], m: usize) {
            each(rows, m)
        }
        // SAFETY: the CPU has AVX2 and FMA (checked).
        unsafe { avx2(rows, m) };
        return;
    }
    each(rows, m)
}

/// `dS = scale P (dP - rowsum(P dP))` in place over rows of `m`, compiled for AVX2 + FMA where
/// the CPU has them (as a closure handed to `best` it was not inlined, and ran unvectorised).
fn softmax_grad_best<T: Real>(ds: &mut [T], p: &[T], m: usize, scale: T) {
    #[inline(always)]
    fn each<T: Real>(ds: &mut [T], p: &[T], m: usize, scale: T) {
        for (dr, prow) in ds.chunks_exact_mut(m).zip(p.chunks_exact(m)) {
            let dot = sum8_zip(dr, prow, dr, |d, p, _| d * p);
            for (x, &y) in dr.iter_mut().zip(prow) {
                *x = y * (*x - dot) * scale;
            }
        }
    }
    #[cfg(target_arch = "x86_64")]
    if crate::kernels::has_avx2() {
        #[target_feature(enable = "avx2,fma")]
        fn avx2<T: Real>(ds: &mut [T], p: &[T], m: usize, scale: T) {
            each(ds, p, m, scale)
        }
        // SAFETY: the CPU has AVX2 and FMA (checked).
        unsafe { avx2(ds, p, m, scale) };
        return;
    }
    each(ds, p, m, scale)
}

/// Self-attention's backward: `dqkv`, laid out as `qkv`.
fn self_bwd<T: Real + 'static>(qkv: &[T], probs: &[T], g: &[T], s: &Dims) -> Vec<T> {
    // q, k and v are the whole width (`SelfAttn::dims`): every element written by `backward`
    let mut dx = buffer(qkv.len(), s);
    let dp = Ptr(dx.as_mut_ptr());
    backward(qkv, qkv, probs, g, s, dp, dp);
    dx
}

/// Cross-attention's backward: `[dq | dkv]` in one buffer.
fn cross_bwd<T: Real + 'static>(q: &[T], kv: &[T], probs: &[T], g: &[T], s: &Dims) -> Vec<T> {
    // q is `h d` wide and kv `2 h d` (`CrossAttn::dims`): every element written by `backward`
    let mut dx = buffer::<T>(q.len() + kv.len(), s);
    let base = dx.as_mut_ptr();
    // SAFETY: dq is the first q.len() elements, dkv the rest
    let (dq, dkv) = (Ptr(base), Ptr(unsafe { base.add(q.len()) }));
    backward(q, kv, probs, g, s, dq, dkv);
    dx
}

fn dims3(l: &Layout, what: &str) -> Result<(usize, usize, usize)> {
    match l.dims() {
        &[a, b, c] => Ok((a, b, c)),
        d => candle_core::bail!("attention: {what} must be [b, len, width], got {d:?}"),
    }
}

/// Self-attention over one stacked projection `qkv [b, n, 3 h d]` (q, k, v in that order).
struct SelfAttn {
    heads: usize,
    d: usize,
    scale: f64,
    saved: Saved,
}

impl SelfAttn {
    fn dims(&self, l: &Layout) -> Result<Dims> {
        let (b, n, c) = dims3(l, "qkv")?;
        let inner = self.heads * self.d;
        if c != 3 * inner {
            candle_core::bail!("self-attention: qkv width {c}, want 3 x {inner}");
        }
        Ok(Dims {
            b,
            n,
            m: n,
            cq: c,
            ckv: c,
            heads: self.heads,
            d: self.d,
            q_off: 0,
            k_off: inner,
            v_off: 2 * inner,
            scale: self.scale,
        })
    }
}

impl CustomOp1 for SelfAttn {
    fn name(&self) -> &'static str {
        "nbagent-self-attention"
    }

    fn cpu_fwd(&self, st: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let s = self.dims(l)?;
        let (out, probs) = match st.dtype() {
            DType::F32 => {
                let x = slice::<f32>(st, l)?;
                let (o, p) = forward(x, x, &s);
                (CpuStorage::F32(o), Probs::F32(p))
            }
            DType::F64 => {
                let x = slice::<f64>(st, l)?;
                let (o, p) = forward(x, x, &s);
                (CpuStorage::F64(o), Probs::F64(p))
            }
            dt => candle_core::bail!("self-attention: dtype {dt:?}"),
        };
        *self.saved.lock().map_err(|_| poisoned())? = Some(probs);
        Ok((out, Shape::from((s.b, s.n, s.inner()))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let op = SelfAttnBwd(SelfAttn { heads: self.heads, d: self.d, scale: self.scale, saved: self.saved.clone() });
        Ok(Some(arg.apply_op2_no_bwd(&grad.contiguous()?, &op)?))
    }
}

/// `(qkv, dO) -> dqkv`.
struct SelfAttnBwd(SelfAttn);

impl CustomOp2 for SelfAttnBwd {
    fn name(&self) -> &'static str {
        "nbagent-self-attention-bwd"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let s = self.0.dims(l1)?;
        let saved = self.0.saved.lock().map_err(|_| poisoned())?;
        let out = match (s1.dtype(), saved.as_ref()) {
            (DType::F32, Some(Probs::F32(p))) => CpuStorage::F32(self_bwd(slice(s1, l1)?, p, slice(s2, l2)?, &s)),
            (DType::F64, Some(Probs::F64(p))) => CpuStorage::F64(self_bwd(slice(s1, l1)?, p, slice(s2, l2)?, &s)),
            (dt, _) => candle_core::bail!("self-attention backward: dtype {dt:?} without its forward's probabilities"),
        };
        Ok((out, l1.shape().clone()))
    }
}

/// Cross-attention of queries `q [b, n, h d]` over stacked keys and values `kv [b, m, 2 h d]`.
struct CrossAttn {
    heads: usize,
    d: usize,
    scale: f64,
    saved: Saved,
}

impl CrossAttn {
    fn dims(&self, lq: &Layout, lkv: &Layout) -> Result<Dims> {
        let (b, n, cq) = dims3(lq, "q")?;
        let (b2, m, ckv) = dims3(lkv, "kv")?;
        let inner = self.heads * self.d;
        if b != b2 || cq != inner || ckv != 2 * inner {
            candle_core::bail!(
                "cross-attention: q [{b}, {n}, {cq}] and kv [{b2}, {m}, {ckv}], want widths {inner} and 2 x {inner}"
            );
        }
        Ok(Dims { b, n, m, cq, ckv, heads: self.heads, d: self.d, q_off: 0, k_off: 0, v_off: inner, scale: self.scale })
    }
}

impl CustomOp2 for CrossAttn {
    fn name(&self) -> &'static str {
        "nbagent-cross-attention"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let s = self.dims(l1, l2)?;
        let (out, probs) = match s1.dtype() {
            DType::F32 => {
                let (o, p) = forward(slice::<f32>(s1, l1)?, slice::<f32>(s2, l2)?, &s);
                (CpuStorage::F32(o), Probs::F32(p))
            }
            DType::F64 => {
                let (o, p) = forward(slice::<f64>(s1, l1)?, slice::<f64>(s2, l2)?, &s);
                (CpuStorage::F64(o), Probs::F64(p))
            }
            dt => candle_core::bail!("cross-attention: dtype {dt:?}"),
        };
        *self.saved.lock().map_err(|_| poisoned())? = Some(probs);
        Ok((out, Shape::from((s.b, s.n, s.inner()))))
    }

    fn bwd(&self, q: &Tensor, kv: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let op = CrossAttnBwd(CrossAttn { heads: self.heads, d: self.d, scale: self.scale, saved: self.saved.clone() });
        // one flat buffer [dq | dkv], split into views
        let flat = q.apply_op3_no_bwd(kv, &grad.contiguous()?, &op)?;
        let nq = q.elem_count();
        let dq = flat.narrow(0, 0, nq)?.reshape(q.shape())?;
        let dkv = flat.narrow(0, nq, kv.elem_count())?.reshape(kv.shape())?;
        Ok((Some(dq), Some(dkv)))
    }
}

/// `(q, kv, dO) -> [dq | dkv]` flattened.
struct CrossAttnBwd(CrossAttn);

impl CustomOp3 for CrossAttnBwd {
    fn name(&self) -> &'static str {
        "nbagent-cross-attention-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let s = self.0.dims(l1, l2)?;
        let total = l1.shape().elem_count() + l2.shape().elem_count();
        let saved = self.0.saved.lock().map_err(|_| poisoned())?;
        let out = match (s1.dtype(), saved.as_ref()) {
            (DType::F32, Some(Probs::F32(p))) => {
                CpuStorage::F32(cross_bwd(slice(s1, l1)?, slice(s2, l2)?, p, slice(s3, l3)?, &s))
            }
            (DType::F64, Some(Probs::F64(p))) => {
                CpuStorage::F64(cross_bwd(slice(s1, l1)?, slice(s2, l2)?, p, slice(s3, l3)?, &s))
            }
            (dt, _) => candle_core::bail!("cross-attention backward: dtype {dt:?} without its forward's probabilities"),
        };
        Ok((out, Shape::from(total)))
    }
}

/// Multi-head self-attention `[b, n, 3 h d] -> [b, n, h d]`: heads of `d` columns each of q, k
/// and v in that order, scores scaled by `d^-1/2`.
pub fn self_attention(qkv: &Tensor, heads: usize, d: usize) -> Result<Tensor> {
    if crate::kernels::composed::off_cpu(qkv) {
        return crate::kernels::composed::self_attention(qkv, heads, d);
    }
    let saved = Arc::new(Mutex::new(None));
    qkv.contiguous()?.apply_op1(SelfAttn { heads, d, scale: (d as f64).powf(-0.5), saved })
}

/// Multi-head attention of `q [b, n, h d]` over `kv [b, m, 2 h d]` (k then v) -> `[b, n, h d]`.
pub fn cross_attention(q: &Tensor, kv: &Tensor, heads: usize, d: usize) -> Result<Tensor> {
    if crate::kernels::composed::off_cpu(q) {
        return crate::kernels::composed::cross_attention(q, kv, heads, d);
    }
    let saved = Arc::new(Mutex::new(None));
    q.contiguous()?.apply_op2(&kv.contiguous()?, CrossAttn { heads, d, scale: (d as f64).powf(-0.5), saved })
}

/// The same attention from candle's ops (the reference the fused kernels are tested against).
pub fn attention_composed(q: &Tensor, k: &Tensor, v: &Tensor, heads: usize, d: usize) -> Result<Tensor> {
    let (b, n, _) = q.dims3()?;
    let m = k.dim(1)?;
    let split =
        |t: &Tensor, len: usize| -> Result<Tensor> { t.reshape((b, len, heads, d))?.transpose(1, 2)?.contiguous() };
    let att = (split(q, n)? * (d as f64).powf(-0.5))?.matmul(&split(k, m)?.t()?)?;
    let att = candle_nn::ops::softmax_last_dim(&att)?;
    att.matmul(&split(v, m)?)?.transpose(1, 2)?.reshape((b, n, heads * d))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn close(a: &Tensor, b: &Tensor, tol: f64) {
        let a: Vec<f64> = a.flatten_all().unwrap().to_dtype(DType::F64).unwrap().to_vec1().unwrap();
        let b: Vec<f64> = b.flatten_all().unwrap().to_dtype(DType::F64).unwrap().to_vec1().unwrap();
        assert_eq!(a.len(), b.len());
        for (i, (x, y)) in a.iter().zip(&b).enumerate() {
            assert!((x - y).abs() < tol * (1.0 + y.abs()), "[{i}] {x} vs {y}");
        }
    }

    /// The fused forward equals candle's composition, f32, on both the serial and parallel paths.
    #[test]
    fn fused_attention_matches_the_composition() {
        let dev = Device::Cpu;
        for (b, n, m, h, d) in [(2, 5, 7, 2, 3), (4, 64, 96, 4, 32)] {
            let qkv =
                crate::util::randn("attn.rs:496", 0.0, 1.0, (b, n, 3 * h * d), candle_core::DType::F32, &dev).unwrap();
            let inner = h * d;
            let (q, k, v) = (
                qkv.narrow(2, 0, inner).unwrap(),
                qkv.narrow(2, inner, inner).unwrap(),
                qkv.narrow(2, 2 * inner, inner).unwrap(),
            );
            let want =
                attention_composed(&q.contiguous().unwrap(), &k.contiguous().unwrap(), &v.contiguous().unwrap(), h, d)
                    .unwrap();
            close(&self_attention(&qkv, h, d).unwrap(), &want, 1e-5);
            let q = crate::util::randn("attn.rs:507", 0.0, 1.0, (b, n, inner), candle_core::DType::F32, &dev).unwrap();
            let kv =
                crate::util::randn("attn.rs:508", 0.0, 1.0, (b, m, 2 * inner), candle_core::DType::F32, &dev).unwrap();
            let (k, v) = (
                kv.narrow(2, 0, inner).unwrap().contiguous().unwrap(),
                kv.narrow(2, inner, inner).unwrap().contiguous().unwrap(),
            );
            close(&cross_attention(&q, &kv, h, d).unwrap(), &attention_composed(&q, &k, &v, h, d).unwrap(), 1e-5);
        }
    }

    /// Gradients of `sum(attention * w)` against central differences in f64, for every input.
    #[test]
    fn fused_attention_gradients_are_right() {
        let dev = Device::Cpu;
        let (b, n, m, h, d) = (2, 3, 4, 2, 3);
        let inner = h * d;
        let check = |inputs: Vec<Var>, f: &dyn Fn(&[Tensor]) -> Tensor| {
            let ts: Vec<Tensor> = inputs.iter().map(|v| v.as_tensor().clone()).collect();
            let y = f(&ts);
            let w = crate::util::randn("attn.rs:526", 0.0, 1.0, y.shape(), candle_core::DType::F64, &dev).unwrap();
            let grads = y.mul(&w).unwrap().sum_all().unwrap().backward().unwrap();
            let loss = |ts: &[Tensor]| f(ts).mul(&w).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap();
            for (i, var) in inputs.iter().enumerate() {
                let g: Vec<f64> = grads.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
                let base: Vec<f64> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
                for j in 0..base.len() {
                    let at = |e: f64| {
                        let mut x = base.clone();
                        x[j] += e;
                        let mut ts = ts.clone();
                        ts[i] = Tensor::from_vec(x, var.as_tensor().shape(), &dev).unwrap();
                        loss(&ts)
                    };
                    let numeric = (at(1e-6) - at(-1e-6)) / 2e-6;
                    assert!(
                        (numeric - g[j]).abs() < 1e-7 * (1.0 + numeric.abs()),
                        "input {i}[{j}]: {} vs {numeric}",
                        g[j]
                    );
                }
            }
        };
        let qkv = Var::from_tensor(
            &crate::util::randn("attn.rs:549", 0.0, 1.0, (b, n, 3 * inner), candle_core::DType::F64, &dev).unwrap(),
        )
        .unwrap();
        check(vec![qkv], &|t| self_attention(&t[0], h, d).unwrap());
        let q = Var::from_tensor(
            &crate::util::randn("attn.rs:551", 0.0, 1.0, (b, n, inner), candle_core::DType::F64, &dev).unwrap(),
        )
        .unwrap();
        let kv = Var::from_tensor(
            &crate::util::randn("attn.rs:552", 0.0, 1.0, (b, m, 2 * inner), candle_core::DType::F64, &dev).unwrap(),
        )
        .unwrap();
        check(vec![q, kv], &|t| cross_attention(&t[0], &t[1], h, d).unwrap());
    }
}
