//! Fused CPU kernels with their own backward: softmax over the last dimension, LayerNorm and
//! GEGLU. candle builds these from chains of elementwise ops (a LayerNorm is ~9 ops forward and
//! ~20 backward, each a pass over memory and an allocation), which made them most of a training
//! step; candle's own fused softmax and LayerNorm have no backward at all (stack-notes). Each
//! kernel works row by row, rows split over rayon's threads: a row's arithmetic does not depend
//! on the thread count, so the bits do not either. Gradients are checked against finite
//! differences in `layers.rs`.

use crate::voxel::CHANNELS;
use candle_core::{
    backend::BackendStorage, CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor,
};
use rayon::prelude::*;

/// Rows at or above this many elements in all are split across threads.
pub(crate) const PAR_MIN: usize = 1 << 15;

pub trait Real: num_traits::Float + candle_core::WithDType + Send + Sync {
    fn erf(self) -> Self;
    /// `e^x`; for f32 a branch-free polynomial that the compiler vectorises (see [`exp_f32`]).
    fn fexp(self) -> Self;
}

/// `e^x` in f32 without libm: `2^n * p(r)` with `r = x - n ln 2` in [-ln2/2, ln2/2] and `p` the
/// degree-6 Taylor polynomial (relative error < 2e-7, about one ulp). Rounding by the 1.5 * 2^23
/// trick and no branches, so loops over it vectorise; libm's expf was half of softmax's time.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    const MAGIC: f32 = 12_582_912.0;
    let x = x.max(-87.0).min(88.0);
    let t = x * LOG2E + MAGIC;
    let n = t - MAGIC;
    let r = x - n * LN2_HI - n * LN2_LO;
    // n as an integer from t's bit pattern (an `as i32` cast would not vectorise)
    let ni = t.to_bits().wrapping_sub(MAGIC.to_bits());
    let p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    p * f32::from_bits(ni.wrapping_add(127) << 23)
}
impl Real for f32 {
    /// Abramowitz & Stegun 7.1.26 (|error| < 1.5e-7, at f32's own resolution near 1), evaluated in
    /// f64: one exp and a polynomial, several times faster than libm's erff, which dominated the
    /// feed-forward blocks. f64 keeps libm's erf (the gradient checks run in f64).
    #[inline(always)]
    fn erf(self) -> f32 {
        let x = self;
        let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
        let poly = t * (0.254_829_6 + t * (-0.284_496_74 + t * (1.421_413_8 + t * (-1.453_152 + t * 1.061_405_4))));
        let y = 1.0 - poly * exp_f32(-x * x);
        y.copysign(x)
    }
    #[inline(always)]
    fn fexp(self) -> f32 {
        exp_f32(self)
    }
}
impl Real for f64 {
    fn erf(self) -> f64 {
        libm::erf(self)
    }
    fn fexp(self) -> f64 {
        self.exp()
    }
}

/// Sum of `f(i)` for `i` in `0..n` in 8 interleaved partial sums (a fixed order, so the bits are
/// fixed too): a plain `+=` chain is one long dependency that neither vectorises nor pipelines.
/// Over slices, [`sum8_zip`] gives the same bits and vectorises (this one's closure indexes with
/// a bounds check per lane, which keeps it scalar).
#[inline(always)]
pub(crate) fn sum8<T: Real>(n: usize, f: impl Fn(usize) -> T) -> T {
    let mut acc = [T::zero(); 8];
    let full = n / 8 * 8;
    let mut i = 0;
    while i < full {
        for (l, a) in acc.iter_mut().enumerate() {
            *a = *a + f(i + l);
        }
        i += 8;
    }
    let mut s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for j in full..n {
        s = s + f(j);
    }
    s
}

/// [`sum8`] of `f(a[i], b[i], c[i])` over `i` in `0..a.len()`, in the same order and so with the
/// same bits, but over `chunks_exact(8)` of the slices, which the compiler vectorises (the
/// softmax's and LayerNorm's row sums ran as scalar adds, `perf annotate`). `b` and `c` must be
/// at least as long as `a`; a caller with fewer operands passes `a` again and ignores it.
#[inline(always)]
pub(crate) fn sum8_zip<T: Real>(a: &[T], b: &[T], c: &[T], f: impl Fn(T, T, T) -> T) -> T {
    let n = a.len();
    let (b, c) = (&b[..n], &c[..n]);
    let mut acc = [T::zero(); 8];
    for ((x, y), z) in a.chunks_exact(8).zip(b.chunks_exact(8)).zip(c.chunks_exact(8)) {
        for l in 0..8 {
            acc[l] = acc[l] + f(x[l], y[l], z[l]);
        }
    }
    let mut s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for j in n / 8 * 8..n {
        s = s + f(a[j], b[j], c[j]);
    }
    s
}

/// Max of a slice in 8 lanes.
#[inline(always)]
pub(crate) fn max8<T: Real>(v: &[T]) -> T {
    let mut acc = [T::neg_infinity(); 8];
    let chunks = v.chunks_exact(8);
    let rem = chunks.remainder();
    for c in chunks {
        for l in 0..8 {
            acc[l] = if c[l] > acc[l] { c[l] } else { acc[l] };
        }
    }
    let mut m = T::neg_infinity();
    for &a in acc.iter().chain(rem) {
        m = if a > m { a } else { m };
    }
    m
}

/// An output buffer of `n` elements for a kernel that writes every element before anything reads
/// it, without the memset of `vec![0; n]` (those memsets were ~3% of a training step, `perf`).
/// Each caller names the kernel that fills it; the fused ops' tests compare every output with a
/// reference built from candle's ops, so an element left unwritten would show there.
pub(crate) fn filled_by_kernel<T: Real>(n: usize) -> Vec<T> {
    let mut v = Vec::with_capacity(n);
    // SAFETY: `T` is f32 or f64 (plain bits, no drop glue), and the caller writes all `n` elements
    // before any is read.
    unsafe { v.set_len(n) };
    v
}

pub(crate) fn slice<'a, T: candle_core::WithDType>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [T]> {
    let (a, b) =
        l.contiguous_offsets().ok_or_else(|| candle_core::Error::Msg("fused op on a non-contiguous tensor".into()))?;
    Ok(&s.as_slice::<T>()?[a..b])
}

/// The CPU storage behind a `storage_and_layout` guard, to read a tensor in place (its slice
/// then by [`slice`]); `op` names the caller in the error for any other device.
pub(crate) fn cpu<'a>(s: &'a candle_core::Storage, op: &str) -> Result<&'a CpuStorage> {
    match s {
        candle_core::Storage::Cpu(c) => Ok(c),
        _ => candle_core::bail!("{op}: not a CPU tensor"),
    }
}

/// Rows per parallel task.
const ROWS_PER_TASK: usize = 64;

#[inline(always)]
fn each_row<T: Real>(input: &[T], d_in: usize, out: &mut [T], d_out: usize, f: &(impl Fn(&[T], &mut [T]) + Sync)) {
    out.chunks_mut(d_out).zip(input.chunks(d_in)).for_each(|(o, i)| f(i, o));
}

/// The same loop compiled for AVX2 + FMA, so that the row kernels (inlined into it) vectorise
/// 8-wide; chosen at run time, like gemm's kernels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn each_row_avx2<T: Real>(
    input: &[T],
    d_in: usize,
    out: &mut [T],
    d_out: usize,
    f: &(impl Fn(&[T], &mut [T]) + Sync),
) {
    each_row(input, d_in, out, d_out, f)
}

/// The widest kernels the fused ops may take: `NBAGENT_SIMD` = `scalar` (0), `avx2` (1) or
/// `avx512` (2, the default: whatever the CPU has). For comparing the paths on one machine
/// (`tests/simd.rs`); read once per process.
pub(crate) fn simd_cap() -> u8 {
    static CAP: std::sync::OnceLock<u8> = std::sync::OnceLock::new();
    *CAP.get_or_init(|| match std::env::var("NBAGENT_SIMD").as_deref() {
        Ok("scalar") => 0,
        Ok("avx2") => 1,
        Ok("avx512") | Err(_) => 2,
        Ok(other) => {
            eprintln!("warning: NBAGENT_SIMD={other:?} is not scalar, avx2 or avx512: ignored");
            2
        }
    })
}

pub fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *HAS.get_or_init(|| simd_cap() >= 1 && is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

fn each_row_best<T: Real>(input: &[T], d_in: usize, out: &mut [T], d_out: usize, f: &(impl Fn(&[T], &mut [T]) + Sync)) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: the CPU has AVX2 and FMA (checked above).
        unsafe { each_row_avx2(input, d_in, out, d_out, f) };
        return;
    }
    each_row(input, d_in, out, d_out, f)
}

/// Run `f(row_in, row_out)` over rows of `d_in` / `d_out` elements, in parallel for big inputs.
fn rows<T: Real>(input: &[T], d_in: usize, out: &mut [T], d_out: usize, f: impl Fn(&[T], &mut [T]) + Sync) {
    if input.len() >= PAR_MIN && rayon::current_num_threads() > 1 {
        out.par_chunks_mut(d_out * ROWS_PER_TASK)
            .zip(input.par_chunks(d_in * ROWS_PER_TASK))
            .for_each(|(o, i)| each_row_best(i, d_in, o, d_out, &f));
    } else {
        each_row_best(input, d_in, out, d_out, &f);
    }
}

fn to_vec<T: Real>(t: &Tensor) -> Result<Vec<T>> {
    t.flatten_all()?.to_vec1::<T>()
}

// ---------------------------------------------------------------- softmax

struct Softmax;

#[inline(always)]
fn softmax_row<T: Real>(x: &[T], y: &mut [T]) {
    let m = max8(x);
    for (o, &v) in y.iter_mut().zip(x) {
        *o = (v - m).fexp();
    }
    let inv = T::one() / sum8_zip(y, y, y, |v, _, _| v);
    y.iter_mut().for_each(|o| *o = *o * inv);
}

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "nbagent-softmax-last"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let d = l.dims()[l.dims().len() - 1];
        let out = match s.dtype() {
            DType::F32 => {
                let x = slice::<f32>(s, l)?;
                // every row written by `softmax_row`
                let mut y = filled_by_kernel::<f32>(x.len());
                rows(x, d, &mut y, d, softmax_row);
                CpuStorage::F32(y)
            }
            DType::F64 => {
                let x = slice::<f64>(s, l)?;
                let mut y = filled_by_kernel::<f64>(x.len());
                rows(x, d, &mut y, d, softmax_row);
                CpuStorage::F64(y)
            }
            dt => candle_core::bail!("softmax: dtype {dt:?}"),
        };
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(res.apply_op2_no_bwd(&grad.contiguous()?, &SoftmaxBwd)?))
    }
}

/// `dx = y * (g - sum(g * y))` per row, from (y, g).
struct SoftmaxBwd;

fn softmax_bwd_rows<T: Real>(y: &[T], g: &[T], d: usize) -> Vec<T> {
    // every element written by the row loop below
    let mut out = filled_by_kernel(y.len());
    let f = |(o, (yr, gr)): (&mut [T], (&[T], &[T]))| {
        let dot = sum8_zip(yr, gr, yr, |p, q, _| p * q);
        for ((o, &p), &q) in o.iter_mut().zip(yr).zip(gr) {
            *o = p * (q - dot);
        }
    };
    if y.len() >= PAR_MIN && rayon::current_num_threads() > 1 {
        out.par_chunks_mut(d).zip(y.par_chunks(d).zip(g.par_chunks(d))).for_each(f);
    } else {
        out.chunks_mut(d).zip(y.chunks(d).zip(g.chunks(d))).for_each(f);
    }
    out
}

impl CustomOp2 for SoftmaxBwd {
    fn name(&self) -> &'static str {
        "nbagent-softmax-bwd"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let d = l1.dims()[l1.dims().len() - 1];
        let out = match s1.dtype() {
            DType::F32 => CpuStorage::F32(softmax_bwd_rows(slice::<f32>(s1, l1)?, slice::<f32>(s2, l2)?, d)),
            DType::F64 => CpuStorage::F64(softmax_bwd_rows(slice::<f64>(s1, l1)?, slice::<f64>(s2, l2)?, d)),
            dt => candle_core::bail!("softmax bwd: dtype {dt:?}"),
        };
        Ok((out, l1.shape().clone()))
    }
}

/// Softmax over the last dimension, with a backward.
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Softmax)
}

// ---------------------------------------------------------------- values kept for a backward

/// Values a fused op's forward computes and its backward reuses (the same values, so the same bits).
#[derive(Debug)]
enum Kept {
    F32(Vec<f32>),
    F64(Vec<f64>),
}

/// Where a forward leaves its [`Kept`] values for the backward, which takes them.
type Saved = std::sync::Arc<std::sync::Mutex<Option<Kept>>>;

/// A slot for an op whose output will be differentiated (any of `inputs` tracks a gradient), else
/// none: inference keeps nothing.
fn saved_if_tracked(inputs: &[&Tensor]) -> Option<Saved> {
    inputs.iter().any(|t| t.track_op()).then(|| std::sync::Arc::new(std::sync::Mutex::new(None)))
}

fn store(saved: &Option<Saved>, kept: Option<Kept>, op: &str) -> Result<()> {
    if let Some(s) = saved {
        *s.lock().map_err(|_| candle_core::Error::Msg(format!("{op}: a poisoned lock")))? = kept;
    }
    Ok(())
}

fn take(saved: &Option<Saved>, op: &str) -> Result<Option<Kept>> {
    match saved {
        Some(s) => Ok(s.lock().map_err(|_| candle_core::Error::Msg(format!("{op}: a poisoned lock")))?.take()),
        None => Ok(None),
    }
}

// ---------------------------------------------------------------- LayerNorm

/// LayerNorm; `saved` (when the input tracks a gradient) receives each row's mean and
/// `1 / sqrt(var + eps)` from the forward, which both backward passes reuse instead of computing
/// them twice more (the same function of the same row, so the same bits).
struct LayerNormOp {
    eps: f64,
    /// per row `[mean, 1 / sqrt(var + eps)]`, `[rows, 2]`
    saved: Option<Saved>,
}

#[inline(always)]
fn mean_var<T: Real>(x: &[T]) -> (T, T) {
    let n = <T as candle_core::WithDType>::from_f64(x.len() as f64);
    let mean = sum8_zip(x, x, x, |v, _, _| v) / n;
    let var = sum8_zip(x, x, x, |v, _, _| (v - mean) * (v - mean)) / n;
    (mean, var)
}

/// A row's mean and `1 / sqrt(var + eps)`, as the forward and the backward both use them.
#[inline(always)]
fn mean_inv<T: Real>(x: &[T], eps: T) -> (T, T) {
    let (mean, var) = mean_var(x);
    (mean, T::one() / (var + eps).sqrt())
}

#[inline(always)]
fn ln_row<T: Real>(x: &[T], w: &[T], b: &[T], y: &mut [T], eps: T) -> (T, T) {
    let (mean, inv) = mean_inv(x, eps);
    for i in 0..x.len() {
        y[i] = (x[i] - mean) * inv * w[i] + b[i];
    }
    (mean, inv)
}

/// The forward, and each row's `[mean, inv]` when `keep`.
fn ln_fwd<T: Real>(x: &[T], w: &[T], b: &[T], eps: f64, keep: bool) -> (Vec<T>, Option<Vec<T>>) {
    let d = w.len();
    let eps = <T as candle_core::WithDType>::from_f64(eps);
    // every row written by `ln_row`
    let mut y = filled_by_kernel(x.len());
    if !keep {
        rows(x, d, &mut y, d, |xr, yr| {
            ln_row(xr, w, b, yr, eps);
        });
        return (y, None);
    }
    // every row's two statistics written by `ln_fwd_rows_best`
    let mut st = filled_by_kernel(2 * (x.len() / d.max(1)));
    let c = d * ROWS_PER_TASK;
    let run = |((yc, sc), xc): ((&mut [T], &mut [T]), &[T])| ln_fwd_rows_best(xc, w, b, yc, sc, eps);
    if x.len() >= PAR_MIN && rayon::current_num_threads() > 1 {
        y.par_chunks_mut(c).zip(st.par_chunks_mut(2 * ROWS_PER_TASK)).zip(x.par_chunks(c)).for_each(run);
    } else {
        y.chunks_mut(c).zip(st.chunks_mut(2 * ROWS_PER_TASK)).zip(x.chunks(c)).for_each(run);
    }
    (y, Some(st))
}

/// [`ln_row`] over consecutive rows, writing each row's `[mean, inv]`, compiled for AVX2 + FMA
/// where the CPU has them.
fn ln_fwd_rows_best<T: Real>(x: &[T], w: &[T], b: &[T], y: &mut [T], st: &mut [T], eps: T) {
    #[inline(always)]
    fn each<T: Real>(x: &[T], w: &[T], b: &[T], y: &mut [T], st: &mut [T], eps: T) {
        let d = w.len();
        for ((xr, yr), sr) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)).zip(st.chunks_exact_mut(2)) {
            let (mean, inv) = ln_row(xr, w, b, yr, eps);
            sr[0] = mean;
            sr[1] = inv;
        }
    }
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        #[target_feature(enable = "avx2,fma")]
        fn avx2<T: Real>(x: &[T], w: &[T], b: &[T], y: &mut [T], st: &mut [T], eps: T) {
            each(x, w, b, y, st, eps)
        }
        // SAFETY: the CPU has AVX2 and FMA (checked).
        unsafe { avx2(x, w, b, y, st, eps) };
        return;
    }
    each(x, w, b, y, st, eps)
}

/// (dx, dw, db) of LayerNorm for rows of `x` and upstream `g`, from the forward's row statistics
/// when it kept them (`st`, `[rows, 2]`), else computing them.
fn ln_bwd<T: Real>(x: &[T], w: &[T], g: &[T], st: Option<&[T]>, eps: f64) -> (Vec<T>, Vec<T>, Vec<T>) {
    let d = w.len();
    let eps = <T as candle_core::WithDType>::from_f64(eps);
    let owned;
    let st = match st {
        Some(s) => s,
        None => {
            owned = x.chunks_exact(d).flat_map(|r| <[T; 2]>::from(mean_inv(r, eps))).collect::<Vec<T>>();
            &owned[..]
        }
    };
    // every row written by `ln_bwd_best`'s `Dx` pass
    let mut dx = filled_by_kernel(x.len());
    // per-row dx in parallel; dw/db summed over rows afterwards in a fixed order
    let c = d * ROWS_PER_TASK;
    let run = |(dxc, (xc, (gc, sc))): (&mut [T], (&[T], (&[T], &[T])))| ln_bwd_best(xc, gc, sc, w, LnPart::Dx(dxc));
    let sc = 2 * ROWS_PER_TASK;
    if x.len() >= PAR_MIN && rayon::current_num_threads() > 1 {
        dx.par_chunks_mut(c).zip(x.par_chunks(c).zip(g.par_chunks(c).zip(st.par_chunks(sc)))).for_each(run);
    } else {
        dx.chunks_mut(c).zip(x.chunks(c).zip(g.chunks(c).zip(st.chunks(sc)))).for_each(run);
    }
    let mut dw = vec![T::zero(); d];
    let mut db = vec![T::zero(); d];
    ln_bwd_best(x, g, st, w, LnPart::Wb(&mut dw, &mut db));
    (dx, dw, db)
}

/// What one pass of [`ln_bwd_rows`] computes.
enum LnPart<'a, T> {
    Dx(&'a mut [T]),
    Wb(&'a mut [T], &'a mut [T]),
}

/// [`ln_bwd_rows`] compiled for AVX2 + FMA where the CPU has them: the rows are looped over
/// inside the `target_feature` function, so they vectorise (a closure handed to it would not be).
fn ln_bwd_best<T: Real>(x: &[T], g: &[T], st: &[T], w: &[T], part: LnPart<'_, T>) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        #[target_feature(enable = "avx2,fma")]
        fn avx2<T: Real>(x: &[T], g: &[T], st: &[T], w: &[T], part: LnPart<'_, T>) {
            ln_bwd_rows(x, g, st, w, part)
        }
        // SAFETY: the CPU has AVX2 and FMA (checked).
        unsafe { avx2(x, g, st, w, part) };
        return;
    }
    ln_bwd_rows(x, g, st, w, part)
}

#[inline(always)]
fn ln_bwd_rows<T: Real>(x: &[T], g: &[T], st: &[T], w: &[T], part: LnPart<'_, T>) {
    let d = w.len();
    let n = <T as candle_core::WithDType>::from_f64(d as f64);
    let rows = x.chunks_exact(d).zip(g.chunks_exact(d)).zip(st.chunks_exact(2));
    match part {
        LnPart::Dx(dx) => {
            for (dxr, ((xr, gr), sr)) in dx.chunks_exact_mut(d).zip(rows) {
                let (mean, inv) = (sr[0], sr[1]);
                let s1 = sum8_zip(gr, w, xr, |g, w, _| g * w);
                let s2 = sum8_zip(gr, w, xr, |g, w, x| g * w * (x - mean) * inv);
                let (m1, m2) = (s1 / n, s2 / n);
                for i in 0..d {
                    let xh = (xr[i] - mean) * inv;
                    dxr[i] = inv * (gr[i] * w[i] - m1 - xh * m2);
                }
            }
        }
        LnPart::Wb(dw, db) => {
            for ((xr, gr), sr) in rows {
                let (mean, inv) = (sr[0], sr[1]);
                for i in 0..d {
                    dw[i] = dw[i] + gr[i] * (xr[i] - mean) * inv;
                    db[i] = db[i] + gr[i];
                }
            }
        }
    }
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "nbagent-layer-norm"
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
        let keep = self.saved.is_some();
        let (out, st) = match s1.dtype() {
            DType::F32 => {
                let (y, st) = ln_fwd(slice::<f32>(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?, self.eps, keep);
                (CpuStorage::F32(y), st.map(Kept::F32))
            }
            DType::F64 => {
                let (y, st) = ln_fwd(slice::<f64>(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?, self.eps, keep);
                (CpuStorage::F64(y), st.map(Kept::F64))
            }
            dt => candle_core::bail!("layer norm: dtype {dt:?}"),
        };
        store(&self.saved, st, "layer norm")?;
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (shape, d, dev) = (x.shape().clone(), w.dim(0)?, x.device().clone());
        // x and the gradient read in place
        let (x, grad) = (x.contiguous()?, grad.contiguous()?);
        let ((xg, xl), (gg, gl)) = (x.storage_and_layout(), grad.storage_and_layout());
        let (xs, gs) = (cpu(&xg, "layer norm bwd")?, cpu(&gg, "layer norm bwd")?);
        let saved = take(&self.saved, "layer norm")?;
        let (dx, dw, db) = match x.dtype() {
            DType::F32 => {
                let st = match &saved {
                    Some(Kept::F32(v)) => Some(&v[..]),
                    _ => None,
                };
                let (a, b, c) = ln_bwd::<f32>(slice(xs, xl)?, &to_vec(w)?, slice(gs, gl)?, st, self.eps);
                (Tensor::from_vec(a, shape, &dev)?, Tensor::from_vec(b, d, &dev)?, Tensor::from_vec(c, d, &dev)?)
            }
            DType::F64 => {
                let st = match &saved {
                    Some(Kept::F64(v)) => Some(&v[..]),
                    _ => None,
                };
                let (a, b, c) = ln_bwd::<f64>(slice(xs, xl)?, &to_vec(w)?, slice(gs, gl)?, st, self.eps);
                (Tensor::from_vec(a, shape, &dev)?, Tensor::from_vec(b, d, &dev)?, Tensor::from_vec(c, d, &dev)?)
            }
            dt => candle_core::bail!("layer norm bwd: dtype {dt:?}"),
        };
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// LayerNorm over the last dimension with weight and bias, with a backward for all three.
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op3(w, b, LayerNormOp { eps, saved: saved_if_tracked(&[x, w, b]) })
}

// ---------------------------------------------------------------- bias add

/// `x [.., d] + b [d]`; the bias gradient is a row sum in one contiguous pass (candle's
/// broadcast-add backward reduces over the leading dims element by element).
struct BiasAdd;

fn bias_add<T: Real>(x: &[T], b: &[T]) -> Vec<T> {
    let d = b.len();
    // every element written by the row loop below
    let mut y = filled_by_kernel(x.len());
    rows(x, d, &mut y, d, |xr, yr| {
        for i in 0..d {
            yr[i] = xr[i] + b[i];
        }
    });
    y
}

#[inline(always)]
fn col_sums<T: Real>(g: &[T], d: usize) -> Vec<T> {
    let mut s = vec![T::zero(); d];
    for r in g.chunks(d) {
        for i in 0..d {
            s[i] = s[i] + r[i];
        }
    }
    s
}

impl CustomOp2 for BiasAdd {
    fn name(&self) -> &'static str {
        "nbagent-bias-add"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let out = match s1.dtype() {
            DType::F32 => CpuStorage::F32(bias_add(slice::<f32>(s1, l1)?, slice::<f32>(s2, l2)?)),
            DType::F64 => CpuStorage::F64(bias_add(slice::<f64>(s1, l1)?, slice::<f64>(s2, l2)?)),
            dt => candle_core::bail!("bias add: dtype {dt:?}"),
        };
        Ok((out, l1.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, b: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let d = b.dim(0)?;
        // the column sums read the gradient in place
        let grad_c = grad.contiguous()?;
        let (gs, gl) = grad_c.storage_and_layout();
        let gs = cpu(&gs, "bias add bwd")?;
        let db = match grad.dtype() {
            DType::F32 => {
                let g = slice::<f32>(gs, gl)?;
                Tensor::from_vec(best(|| col_sums(g, d)), d, grad.device())?
            }
            DType::F64 => {
                let g = slice::<f64>(gs, gl)?;
                Tensor::from_vec(best(|| col_sums(g, d)), d, grad.device())?
            }
            dt => candle_core::bail!("bias add bwd: dtype {dt:?}"),
        };
        Ok((Some(grad.clone()), Some(db)))
    }
}

/// `x + b` broadcast over the last dimension.
pub fn add_bias(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op2(&b.contiguous()?, BiasAdd)
}

// ---------------------------------------------------------------- GEGLU

/// GEGLU; `saved` (when the input tracks a gradient) receives the forward's `1 + erf(g / sqrt 2)`
/// per hidden unit, which the backward reuses instead of computing the erf again (it was about
/// half of the backward's arithmetic): the same values, so the same bits.
struct Geglu {
    /// `1 + erf(g / sqrt 2)`, `[rows, h]`
    saved: Option<Saved>,
}

const FRAC_1_SQRT_2: f64 = std::f64::consts::FRAC_1_SQRT_2;
/// 1 / sqrt(2 pi)
const INV_SQRT_2PI: f64 = 0.398_942_280_401_432_7;

/// `1 + erf(g / sqrt 2)`: twice the normal CDF, as `gelu` and its gradient use it.
#[inline(always)]
fn one_plus_erf<T: Real>(g: T) -> T {
    T::one() + (g * <T as candle_core::WithDType>::from_f64(FRAC_1_SQRT_2)).erf()
}

#[inline(always)]
fn gelu<T: Real>(g: T) -> T {
    let half = <T as candle_core::WithDType>::from_f64(0.5);
    half * g * one_plus_erf(g)
}

/// The forward `[rows, 2h] -> [rows, h]`, and `1 + erf` of the gate half when `keep`.
fn geglu_fwd<T: Real>(x: &[T], h: usize, keep: bool) -> (Vec<T>, Option<Vec<T>>) {
    // every element written by `geglu_fwd_rows_best` (and of `e` too, when kept)
    let mut y = filled_by_kernel(x.len() / 2);
    let mut e = if keep { filled_by_kernel(x.len() / 2) } else { Vec::new() };
    let run = |((yc, ec), xc): ((&mut [T], &mut [T]), &[T])| geglu_fwd_rows_best(xc, yc, ec, h);
    // chunks of ROWS_PER_TASK rows of x (2h) and y (h)
    let (cx, cy) = (2 * h * ROWS_PER_TASK, h * ROWS_PER_TASK);
    if x.len() >= PAR_MIN && rayon::current_num_threads() > 1 {
        if keep {
            y.par_chunks_mut(cy).zip(e.par_chunks_mut(cy)).zip(x.par_chunks(cx)).for_each(run);
        } else {
            y.par_chunks_mut(cy).zip(x.par_chunks(cx)).for_each(|(yc, xc)| geglu_fwd_rows_best(xc, yc, &mut [], h));
        }
    } else if keep {
        y.chunks_mut(cy).zip(e.chunks_mut(cy)).zip(x.chunks(cx)).for_each(run);
    } else {
        y.chunks_mut(cy).zip(x.chunks(cx)).for_each(|(yc, xc)| geglu_fwd_rows_best(xc, yc, &mut [], h));
    }
    (y, keep.then_some(e))
}

/// GEGLU's forward over consecutive rows (and `1 + erf` into `e` unless it is empty), compiled for
/// AVX2 + FMA where the CPU has them (as a row closure handed to [`rows`] it was not inlined into
/// the AVX2 loop, and ran unvectorised).
fn geglu_fwd_rows_best<T: Real>(x: &[T], y: &mut [T], e: &mut [T], h: usize) {
    #[inline(always)]
    fn each<T: Real>(x: &[T], y: &mut [T], e: &mut [T], h: usize) {
        let half = <T as candle_core::WithDType>::from_f64(0.5);
        if e.is_empty() {
            for (xr, yr) in x.chunks_exact(2 * h).zip(y.chunks_exact_mut(h)) {
                for i in 0..h {
                    yr[i] = xr[i] * gelu(xr[h + i]);
                }
            }
        } else {
            for ((xr, yr), er) in x.chunks_exact(2 * h).zip(y.chunks_exact_mut(h)).zip(e.chunks_exact_mut(h)) {
                for i in 0..h {
                    let z = xr[h + i];
                    let e1 = one_plus_erf(z);
                    er[i] = e1;
                    // gelu(z), as `gelu` computes it
                    yr[i] = xr[i] * (half * z * e1);
                }
            }
        }
    }
    #[cfg(target_arch = "x86_64")]
    if has_avx512() {
        #[target_feature(enable = "avx512f,avx2,fma")]
        fn avx512<T: Real>(x: &[T], y: &mut [T], e: &mut [T], h: usize) {
            each(x, y, e, h)
        }
        // SAFETY: the CPU has AVX-512F, AVX2 and FMA (checked).
        unsafe { avx512(x, y, e, h) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        #[target_feature(enable = "avx2,fma")]
        fn avx2<T: Real>(x: &[T], y: &mut [T], e: &mut [T], h: usize) {
            each(x, y, e, h)
        }
        // SAFETY: the CPU has AVX2 and FMA (checked).
        unsafe { avx2(x, y, e, h) };
        return;
    }
    each(x, y, e, h)
}

/// The backward from the input `x`, upstream `g` and, when the forward kept it, `1 + erf`.
fn geglu_bwd<T: Real>(x: &[T], g: &[T], e: Option<&[T]>, h: usize) -> Vec<T> {
    // every element (both halves of each row) written by `geglu_bwd_rows_best`
    let mut dx = filled_by_kernel(x.len());
    // chunks of ROWS_PER_TASK rows of x (2h), g (h), e (h) and dx (2h), read in place
    let (cx, cg) = (2 * h * ROWS_PER_TASK, h * ROWS_PER_TASK);
    let par = x.len() >= PAR_MIN && rayon::current_num_threads() > 1;
    match e {
        Some(e) => {
            let run = |(dr, (xr, (gr, er))): (&mut [T], (&[T], (&[T], &[T])))| geglu_bwd_rows_best(xr, gr, er, dr, h);
            if par {
                dx.par_chunks_mut(cx).zip(x.par_chunks(cx).zip(g.par_chunks(cg).zip(e.par_chunks(cg)))).for_each(run);
            } else {
                dx.chunks_mut(cx).zip(x.chunks(cx).zip(g.chunks(cg).zip(e.chunks(cg)))).for_each(run);
            }
        }
        None => {
            let run = |(dr, (xr, gr)): (&mut [T], (&[T], &[T]))| geglu_bwd_rows_best(xr, gr, &[], dr, h);
            if par {
                dx.par_chunks_mut(cx).zip(x.par_chunks(cx).zip(g.par_chunks(cg))).for_each(run);
            } else {
                dx.chunks_mut(cx).zip(x.chunks(cx).zip(g.chunks(cg))).for_each(run);
            }
        }
    }
    dx
}

/// [`geglu_bwd_at`] over consecutive rows (`e` empty: recompute `1 + erf`), compiled for AVX2 +
/// FMA where the CPU has them.
fn geglu_bwd_rows_best<T: Real>(x: &[T], g: &[T], e: &[T], dx: &mut [T], h: usize) {
    #[inline(always)]
    fn each<T: Real>(x: &[T], g: &[T], e: &[T], dx: &mut [T], h: usize) {
        let rows = x.chunks_exact(2 * h).zip(g.chunks_exact(h)).zip(dx.chunks_exact_mut(2 * h));
        if e.is_empty() {
            for ((xr, gr), dr) in rows {
                for i in 0..h {
                    let z = xr[h + i];
                    geglu_bwd_at(xr[i], z, one_plus_erf(z), gr[i], dr, h, i);
                }
            }
        } else {
            for (((xr, gr), dr), er) in rows.zip(e.chunks_exact(h)) {
                for i in 0..h {
                    geglu_bwd_at(xr[i], xr[h + i], er[i], gr[i], dr, h, i);
                }
            }
        }
    }
    #[cfg(target_arch = "x86_64")]
    if has_avx512() {
        #[target_feature(enable = "avx512f,avx2,fma")]
        fn avx512<T: Real>(x: &[T], g: &[T], e: &[T], dx: &mut [T], h: usize) {
            each(x, g, e, dx, h)
        }
        // SAFETY: the CPU has AVX-512F, AVX2 and FMA (checked).
        unsafe { avx512(x, g, e, dx, h) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        #[target_feature(enable = "avx2,fma")]
        fn avx2<T: Real>(x: &[T], g: &[T], e: &[T], dx: &mut [T], h: usize) {
            each(x, g, e, dx, h)
        }
        // SAFETY: the CPU has AVX2 and FMA (checked).
        unsafe { avx2(x, g, e, dx, h) };
        return;
    }
    each(x, g, e, dx, h)
}

/// One hidden unit's gradient: `d/da = g gelu(z)`, `d/dz = g a (cdf + z pdf)`, with `e1 = 1 + erf`.
#[inline(always)]
fn geglu_bwd_at<T: Real>(a: T, z: T, e1: T, g: T, dr: &mut [T], h: usize, i: usize) {
    let cdf = <T as candle_core::WithDType>::from_f64(0.5) * e1;
    let pdf = <T as candle_core::WithDType>::from_f64(INV_SQRT_2PI)
        * (<T as candle_core::WithDType>::from_f64(-0.5) * z * z).fexp();
    dr[i] = g * z * cdf;
    dr[h + i] = g * a * (cdf + z * pdf);
}

impl CustomOp1 for Geglu {
    fn name(&self) -> &'static str {
        "nbagent-geglu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let dims = l.dims();
        let two_h = dims[dims.len() - 1];
        if two_h % 2 != 0 {
            candle_core::bail!("geglu: last dimension {two_h} is odd");
        }
        let mut out_dims = dims.to_vec();
        *out_dims.last_mut().expect("rank >= 1") = two_h / 2;
        let keep = self.saved.is_some();
        let (out, e) = match s.dtype() {
            DType::F32 => {
                let (y, e) = geglu_fwd(slice::<f32>(s, l)?, two_h / 2, keep);
                (CpuStorage::F32(y), e.map(Kept::F32))
            }
            DType::F64 => {
                let (y, e) = geglu_fwd(slice::<f64>(s, l)?, two_h / 2, keep);
                (CpuStorage::F64(y), e.map(Kept::F64))
            }
            dt => candle_core::bail!("geglu: dtype {dt:?}"),
        };
        store(&self.saved, e, "geglu")?;
        Ok((out, Shape::from(out_dims)))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let h = arg.dim(candle_core::D::Minus1)? / 2;
        let (shape, dev) = (arg.shape().clone(), arg.device().clone());
        // both read in place (copies of them were ~2% of a step)
        let (arg, grad) = (arg.contiguous()?, grad.contiguous()?);
        let ((xg, xl), (gg, gl)) = (arg.storage_and_layout(), grad.storage_and_layout());
        let (xs, gs) = (cpu(&xg, "geglu bwd")?, cpu(&gg, "geglu bwd")?);
        let saved = take(&self.saved, "geglu")?;
        let dx = match (arg.dtype(), saved) {
            (DType::F32, Some(Kept::F32(e))) => {
                Tensor::from_vec(geglu_bwd::<f32>(slice(xs, xl)?, slice(gs, gl)?, Some(&e), h), shape, &dev)?
            }
            (DType::F64, Some(Kept::F64(e))) => {
                Tensor::from_vec(geglu_bwd::<f64>(slice(xs, xl)?, slice(gs, gl)?, Some(&e), h), shape, &dev)?
            }
            (DType::F32, _) => {
                Tensor::from_vec(geglu_bwd::<f32>(slice(xs, xl)?, slice(gs, gl)?, None, h), shape, &dev)?
            }
            (DType::F64, _) => {
                Tensor::from_vec(geglu_bwd::<f64>(slice(xs, xl)?, slice(gs, gl)?, None, h), shape, &dev)?
            }
            (dt, _) => candle_core::bail!("geglu bwd: dtype {dt:?}"),
        };
        Ok(Some(dx))
    }
}

/// `a * gelu(g)` of the two halves of the last dimension (erf GELU, as torch's default).
pub fn geglu(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Geglu { saved: saved_if_tracked(&[x]) })
}

// ---------------------------------------------------------------- leaky ReLU

/// `max(x, 0) + slope * min(x, 0)` in one pass, and its gradient in one more, with the bits of
/// candle-nn's `leaky_relu` composition (five ops forward, a dozen backward, each a full pass):
/// `x` where `x > 0`, `x * slope` where `x < 0`; the gradient `g`, `g * slope`, and at an exact
/// zero half of each (candle's maximum and minimum split a tie's gradient between their operands).
struct LeakyRelu {
    slope: f64,
}

fn lrelu_fwd<T: Real>(x: &[T], slope: T) -> Vec<T> {
    x.iter()
        .map(|&v| {
            if v > T::zero() {
                v
            } else if v < T::zero() {
                v * slope
            } else {
                T::zero()
            }
        })
        .collect()
}

fn lrelu_bwd<T: Real>(x: &[T], g: &[T], slope: T) -> Vec<T> {
    let two = T::one() + T::one();
    x.iter()
        .zip(g)
        .map(|(&v, &g)| {
            if v > T::zero() {
                g
            } else if v < T::zero() {
                g * slope
            } else {
                g / two + g * slope / two
            }
        })
        .collect()
}

impl CustomOp1 for LeakyRelu {
    fn name(&self) -> &'static str {
        "nbagent-leaky-relu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let out = match s.dtype() {
            DType::F32 => {
                let x = slice::<f32>(s, l)?;
                CpuStorage::F32(best(|| lrelu_fwd(x, self.slope as f32)))
            }
            DType::F64 => CpuStorage::F64(lrelu_fwd(slice::<f64>(s, l)?, self.slope)),
            dt => candle_core::bail!("leaky relu: dtype {dt:?}"),
        };
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (shape, dev) = (arg.shape().clone(), arg.device().clone());
        let (arg, grad) = (arg.contiguous()?, grad.contiguous()?);
        let ((xg, xl), (gg, gl)) = (arg.storage_and_layout(), grad.storage_and_layout());
        let (xs, gs) = (cpu(&xg, "leaky relu bwd")?, cpu(&gg, "leaky relu bwd")?);
        let dx = match arg.dtype() {
            DType::F32 => {
                let (x, g) = (slice::<f32>(xs, xl)?, slice::<f32>(gs, gl)?);
                Tensor::from_vec(best(|| lrelu_bwd(x, g, self.slope as f32)), shape, &dev)?
            }
            DType::F64 => Tensor::from_vec(lrelu_bwd::<f64>(slice(xs, xl)?, slice(gs, gl)?, self.slope), shape, &dev)?,
            dt => candle_core::bail!("leaky relu bwd: dtype {dt:?}"),
        };
        Ok(Some(dx))
    }
}

/// Leaky ReLU with negative slope `slope`, as `candle_nn::ops::leaky_relu` computes it.
pub fn leaky_relu(x: &Tensor, slope: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op1(LeakyRelu { slope })
}

// ---------------------------------------------------------------- voxel skip

/// The translation head's per-voxel skip: for row `r` (a token) and voxel `v` of its patch,
/// `out[r, v] = sum_j g[r, j] * lrelu(w[j] . x[r, v] + b[j])`, from `x [R, P, f]`,
/// `wb [k, f + 1]` (weights, then the bias) and `g [R, k]`. As candle ops this was a 10-channel
/// matmul, a leaky ReLU and a batched matmul over a [R, P, k] intermediate, several passes over
/// 8 MB each way; here nothing of size R x P x k is stored (the backward recomputes it).
struct VoxelSkip {
    slope: f64,
    /// The backward's `dx` covers the channels from this one on (the others are zero): the
    /// voxels' own channels are data, the features after them (`voxel_conv`) are trained.
    dx_from: usize,
}

/// Rows (tokens) per chunk of the backward's weight-gradient sum: partial sums per chunk are
/// added in chunk order, so the bits do not depend on the thread count.
const SKIP_ROWS: usize = 32;

struct SkipDims {
    p: usize,
    f: usize,
    k: usize,
}

/// A row-major `[rows, len / rows]` matrix transposed: the voxel skip's and the voxel
/// convolution's `[w | b]` to the feature-last layout their loops read, and their weight
/// gradients back.
pub(crate) fn transpose<T: Real>(a: &[T], rows: usize) -> Vec<T> {
    let cols = a.len() / rows;
    let mut t = vec![T::zero(); a.len()];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = a[r * cols + c];
        }
    }
    t
}

/// `[w | b]` as `[k, f + 1]` -> `wt [f + 1, k]` (row `f` the bias), so the loops over the
/// k features run over contiguous memory and vectorise.
fn skip_transpose<T: Real>(wb: &[T], d: &SkipDims) -> Vec<T> {
    transpose(wb, d.k)
}

/// Widths of the voxel skip that have a kernel (the feature loops unrolled to a constant length).
pub use crate::config::model::SKIP_WIDTHS;

/// `h = W x + b` for one voxel.
#[inline(always)]
fn skip_pre<T: Real, const K: usize>(wt: &[T], xv: &[T], f: usize) -> [T; K] {
    let mut h: [T; K] = wt[f * K..(f + 1) * K].try_into().expect("K wide");
    for (w, &xc) in wt.chunks_exact(K).zip(&xv[..f]) {
        for (hj, &wj) in h.iter_mut().zip(w) {
            *hj = *hj + wj * xc;
        }
    }
    h
}

/// Forward of consecutive tokens (`x` [rows, P, f], `g` [rows, K], `o` [rows, P]).
#[inline(always)]
fn skip_fwd_rows<T: Real, const K: usize>(x: &[T], wt: &[T], g: &[T], o: &mut [T], d: &SkipDims, slope: T) {
    let SkipDims { p, f, .. } = *d;
    for (r, orow) in o.chunks_mut(p).enumerate() {
        let gr = &g[r * K..(r + 1) * K];
        for (v, ov) in orow.iter_mut().enumerate() {
            let at = r * p + v;
            let mut h = skip_pre::<T, K>(wt, &x[at * f..(at + 1) * f], f);
            for (hj, &gj) in h.iter_mut().zip(gr) {
                let a = if *hj > T::zero() { *hj } else { slope * *hj };
                *hj = gj * a;
            }
            *ov = sum8(K, |j| h[j]);
        }
    }
}

/// Backward of consecutive tokens: their `dx` and `dg` rows, and their part of `dwt`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn skip_bwd_rows<T: Real, const K: usize>(
    x: &[T],
    wt: &[T],
    g: &[T],
    go: &[T],
    mut dx: Option<&mut [T]>,
    dg: &mut [T],
    dwt: &mut [T],
    d: &SkipDims,
    slope: T,
    dx_from: usize,
) {
    let SkipDims { p, f, .. } = *d;
    for (r, dgr) in dg.chunks_mut(K).enumerate() {
        let gr = &g[r * K..(r + 1) * K];
        for v in 0..p {
            let at = r * p + v;
            let xv = &x[at * f..(at + 1) * f];
            let gv = go[at];
            let h = skip_pre::<T, K>(wt, xv, f);
            let mut dh = [T::zero(); K];
            for (((dgj, dhj), &hj), &gj) in dgr.iter_mut().zip(dh.iter_mut()).zip(&h).zip(gr) {
                let pos = hj > T::zero();
                let a = if pos { hj } else { slope * hj };
                let da = if pos { T::one() } else { slope };
                *dgj = *dgj + gv * a;
                *dhj = gv * gj * da;
            }
            if let Some(dx) = dx.as_deref_mut() {
                let dxv = &mut dx[at * f..(at + 1) * f];
                for (dxc, w) in dxv.iter_mut().zip(wt.chunks_exact(K)).skip(dx_from) {
                    *dxc = sum8(K, |j| dh[j] * w[j]);
                }
            }
            for (dw, &xc) in dwt.chunks_exact_mut(K).zip(xv) {
                for (dwj, &dhj) in dw.iter_mut().zip(&dh) {
                    *dwj = *dwj + dhj * xc;
                }
            }
            let db = &mut dwt[f * K..(f + 1) * K];
            for (dbj, &dhj) in db.iter_mut().zip(&dh) {
                *dbj = *dbj + dhj;
            }
        }
    }
}

/// Whether the chunk can take [`skip16`]: f32, 16 features over the voxel grid's channels, and
/// a CPU with AVX-512F.
fn use_skip16<T: Real>(d: &SkipDims) -> bool {
    cfg!(target_arch = "x86_64")
        && T::DTYPE == candle_core::DType::F32
        && d.k == 16
        && (d.f == CHANNELS || d.f == CHANNELS + 16)
        && has_avx512()
}

/// `x` as f32; only for `T::DTYPE == F32`.
unsafe fn as_f32<T: Real>(x: &[T]) -> &[f32] {
    debug_assert_eq!(T::DTYPE, candle_core::DType::F32);
    unsafe { std::slice::from_raw_parts(x.as_ptr() as *const f32, x.len()) }
}

unsafe fn as_f32_mut<T: Real>(x: &mut [T]) -> &mut [f32] {
    debug_assert_eq!(T::DTYPE, candle_core::DType::F32);
    unsafe { std::slice::from_raw_parts_mut(x.as_mut_ptr() as *mut f32, x.len()) }
}

/// The shipped voxel skip (16 features over the 10 voxel channels, or over those and the 16 of
/// `voxel_conv`; f32) in AVX-512 intrinsics:
/// one register is one voxel's 16 features. The compiler's own vectorisation of
/// [`skip_fwd_rows`] / [`skip_bwd_rows`] used 4-wide registers at best. Every lane does
/// the scalar kernels' operations in their order (a multiply, then an add: no FMA), and the sum
/// over the 16 features is [`sum8`]'s order, so the bits are the scalar kernels' bits (checked by
/// `fused::tests::skip16_matches_the_scalar_kernels`).
#[cfg(target_arch = "x86_64")]
mod skip16 {
    use std::arch::x86_64::*;

    #[inline(always)]
    unsafe fn weights<const F: usize>(wt: &[f32]) -> ([__m512; F], __m512) {
        assert!(wt.len() >= (F + 1) * 16);
        let mut w = [_mm512_setzero_ps(); F];
        for (c, wc) in w.iter_mut().enumerate() {
            *wc = unsafe { _mm512_loadu_ps(wt.as_ptr().add(c * 16)) };
        }
        (w, unsafe { _mm512_loadu_ps(wt.as_ptr().add(F * 16)) })
    }

    /// `h = b + sum_c w[c] x[c]`, added in channel order.
    #[inline(always)]
    unsafe fn pre<const F: usize>(w: &[__m512; F], b: __m512, xv: &[f32]) -> __m512 {
        let mut h = b;
        for c in 0..F {
            h = _mm512_add_ps(h, _mm512_mul_ps(w[c], _mm512_set1_ps(xv[c])));
        }
        h
    }

    /// [`super::sum8`] over the 16 lanes: partial sums `(0 + v[l]) + v[8 + l]`, then
    /// `((a0 + a4) + (a1 + a5)) + ((a2 + a6) + (a3 + a7))`.
    #[inline(always)]
    unsafe fn sum16(v: __m512) -> f32 {
        let lo = _mm512_castps512_ps256(v);
        let hi = _mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(_mm512_castps_pd(v)));
        let acc = _mm256_add_ps(_mm256_add_ps(_mm256_setzero_ps(), lo), hi);
        let s = _mm_add_ps(_mm256_castps256_ps128(acc), _mm256_extractf128_ps::<1>(acc));
        // s = (a0 + a4, a1 + a5, a2 + a6, a3 + a7)
        let t = _mm_add_ps(s, _mm_shuffle_ps::<0b10_11_00_01>(s, s));
        // t[0] = (a0 + a4) + (a1 + a5), t[2] = (a2 + a6) + (a3 + a7)
        _mm_cvtss_f32(_mm_add_ss(t, _mm_movehl_ps(t, t)))
    }

    #[target_feature(enable = "avx512f,avx2,fma")]
    pub unsafe fn fwd<const F: usize>(x: &[f32], wt: &[f32], g: &[f32], o: &mut [f32], p: usize, slope: f32) {
        let (w, b) = unsafe { weights::<F>(wt) };
        let (zero, sl) = (_mm512_setzero_ps(), _mm512_set1_ps(slope));
        for ((orow, xr), gr) in o.chunks_exact_mut(p).zip(x.chunks_exact(p * F)).zip(g.chunks_exact(16)) {
            let gv = unsafe { _mm512_loadu_ps(gr.as_ptr()) };
            for (ov, xv) in orow.iter_mut().zip(xr.chunks_exact(F)) {
                let h = unsafe { pre(&w, b, xv) };
                let pos = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(h, zero);
                let a = _mm512_mask_blend_ps(pos, _mm512_mul_ps(sl, h), h);
                *ov = unsafe { sum16(_mm512_mul_ps(gv, a)) };
            }
        }
    }

    /// The backward of consecutive tokens; `dx` (the voxels' features' gradient, `[rows, P, F]`)
    /// from channel `dx_from` on when given, the channels before it left as they are.
    #[target_feature(enable = "avx512f,avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn bwd<const F: usize>(
        x: &[f32],
        wt: &[f32],
        g: &[f32],
        go: &[f32],
        mut dx: Option<(&mut [f32], usize)>,
        dg: &mut [f32],
        dwt: &mut [f32],
        p: usize,
        slope: f32,
    ) {
        let (w, b) = unsafe { weights::<F>(wt) };
        let (zero, one, sl) = (_mm512_setzero_ps(), _mm512_set1_ps(1.0), _mm512_set1_ps(slope));
        let mut aw = [_mm512_setzero_ps(); F];
        let mut ab = _mm512_setzero_ps();
        for (r, (((dgr, gr), xr), gor)) in dg
            .chunks_exact_mut(16)
            .zip(g.chunks_exact(16))
            .zip(x.chunks_exact(p * F))
            .zip(go.chunks_exact(p))
            .enumerate()
        {
            let gvec = unsafe { _mm512_loadu_ps(gr.as_ptr()) };
            let mut adg = unsafe { _mm512_loadu_ps(dgr.as_ptr()) };
            for (v, (xv, &gv)) in xr.chunks_exact(F).zip(gor).enumerate() {
                let h = unsafe { pre(&w, b, xv) };
                let pos = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(h, zero);
                let a = _mm512_mask_blend_ps(pos, _mm512_mul_ps(sl, h), h);
                let da = _mm512_mask_blend_ps(pos, sl, one);
                let gvv = _mm512_set1_ps(gv);
                adg = _mm512_add_ps(adg, _mm512_mul_ps(gvv, a));
                let dh = _mm512_mul_ps(_mm512_mul_ps(gvv, gvec), da);
                if let Some((dx, from)) = dx.as_mut() {
                    let at = (r * p + v) * F;
                    for c in *from..F {
                        dx[at + c] = unsafe { sum16(_mm512_mul_ps(dh, w[c])) };
                    }
                }
                for c in 0..F {
                    aw[c] = _mm512_add_ps(aw[c], _mm512_mul_ps(dh, _mm512_set1_ps(xv[c])));
                }
                ab = _mm512_add_ps(ab, dh);
            }
            unsafe { _mm512_storeu_ps(dgr.as_mut_ptr(), adg) };
        }
        assert!(dwt.len() >= (F + 1) * 16);
        for (c, a) in aw.iter().chain(std::iter::once(&ab)).enumerate() {
            unsafe {
                let d = dwt.as_mut_ptr().add(c * 16);
                _mm512_storeu_ps(d, _mm512_add_ps(_mm512_loadu_ps(d), *a));
            }
        }
    }
}

pub fn has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *HAS.get_or_init(|| simd_cap() >= 2 && is_x86_feature_detected!("avx512f") && has_avx2())
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// `f()` compiled for AVX2 + FMA where the CPU has them (the inlined row kernels vectorise 8-wide),
/// as [`each_row_best`] does for the row ops.
#[inline(always)]
pub(crate) fn best<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        #[target_feature(enable = "avx2,fma")]
        unsafe fn in_avx2<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        // SAFETY: the CPU has AVX2 and FMA (checked).
        return unsafe { in_avx2(f) };
    }
    f()
}

/// Calls `$f::<T, K>($args)` for the run-time width `$k` (one of [`SKIP_WIDTHS`]).
macro_rules! by_width {
    ($k:expr, $f:ident, $t:ty, $($a:expr),*) => {
        match $k {
            4 => $f::<$t, 4>($($a),*),
            8 => $f::<$t, 8>($($a),*),
            16 => $f::<$t, 16>($($a),*),
            32 => $f::<$t, 32>($($a),*),
            64 => $f::<$t, 64>($($a),*),
            k => unreachable!("voxel skip width {k} (checked in skip_dims)"),
        }
    };
}

fn skip_fwd<T: Real>(x: &[T], wb: &[T], g: &[T], d: &SkipDims, slope: T) -> Vec<T> {
    let SkipDims { p, f, k } = *d;
    let wt = skip_transpose(wb, d);
    let mut out = vec![T::zero(); x.len() / f];
    let fast = use_skip16::<T>(d);
    let chunk = |(o, (xc, gc)): (&mut [T], (&[T], &[T]))| {
        #[cfg(target_arch = "x86_64")]
        if fast {
            // SAFETY: T is f32 and the CPU has AVX-512F (`use_skip16`).
            let slope = slope.to_f32().expect("f32");
            unsafe {
                let (xc, wt, gc, o) = (as_f32(xc), as_f32(&wt), as_f32(gc), as_f32_mut(o));
                match f {
                    CHANNELS => skip16::fwd::<CHANNELS>(xc, wt, gc, o, p, slope),
                    _ => skip16::fwd::<{ CHANNELS + 16 }>(xc, wt, gc, o, p, slope),
                }
            }
            return;
        }
        best(|| by_width!(k, skip_fwd_rows, T, xc, &wt, gc, o, d, slope))
    };
    let (co, cx, cg) = (SKIP_ROWS * p, SKIP_ROWS * p * f, SKIP_ROWS * k);
    if x.len() >= PAR_MIN && rayon::current_num_threads() > 1 {
        out.par_chunks_mut(co).zip(x.par_chunks(cx).zip(g.par_chunks(cg))).for_each(chunk);
    } else {
        out.chunks_mut(co).zip(x.chunks(cx).zip(g.chunks(cg))).for_each(chunk);
    }
    out
}

/// (dx, dwb, dg) of [`skip_fwd`] for the output gradient `go [R, P]`; `dx` only `with_dx` (the
/// voxels are data in training, and dx is a third of the work).
fn skip_bwd<T: Real>(
    x: &[T],
    wb: &[T],
    g: &[T],
    go: &[T],
    d: &SkipDims,
    slope: T,
    with_dx: bool,
    dx_from: usize,
) -> (Option<Vec<T>>, Vec<T>, Vec<T>) {
    let SkipDims { p, f, k } = *d;
    let wt = skip_transpose(wb, d);
    let mut dx = if with_dx { vec![T::zero(); x.len()] } else { Vec::new() };
    let mut dg = vec![T::zero(); g.len()];
    let (co, cx, cg) = (SKIP_ROWS * p, SKIP_ROWS * p * f, SKIP_ROWS * k);
    let fast = use_skip16::<T>(d);
    // one chunk of SKIP_ROWS tokens: its dx and dg rows, and its partial dwt
    let chunk = |(i, (dxc, dgc)): (usize, (Option<&mut [T]>, &mut [T]))| -> Vec<T> {
        let mut dwt = vec![T::zero(); (f + 1) * k];
        let rows = dgc.len() / k;
        let (xc, gc) = (&x[i * cx..i * cx + rows * p * f], &g[i * cg..i * cg + rows * k]);
        let goc = &go[i * co..i * co + rows * p];
        #[cfg(target_arch = "x86_64")]
        if fast {
            let slope = slope.to_f32().expect("f32");
            // SAFETY: T is f32 and the CPU has AVX-512F (`use_skip16`).
            unsafe {
                let (xc, wt, gc, goc) = (as_f32(xc), as_f32(&wt), as_f32(gc), as_f32(goc));
                let (dgc, dw) = (as_f32_mut(dgc), as_f32_mut(&mut dwt));
                let dxc = dxc.map(|dx| (as_f32_mut(dx), dx_from));
                match f {
                    CHANNELS => skip16::bwd::<CHANNELS>(xc, wt, gc, goc, dxc, dgc, dw, p, slope),
                    _ => skip16::bwd::<{ CHANNELS + 16 }>(xc, wt, gc, goc, dxc, dgc, dw, p, slope),
                }
            };
            return dwt;
        }
        best(|| by_width!(k, skip_bwd_rows, T, xc, &wt, gc, goc, dxc, dgc, &mut dwt, d, slope, dx_from));
        dwt
    };
    let par = x.len() >= PAR_MIN && rayon::current_num_threads() > 1;
    let parts: Vec<Vec<T>> = match (with_dx, par) {
        (true, true) => {
            dx.par_chunks_mut(cx).zip(dg.par_chunks_mut(cg)).map(|(a, b)| (Some(a), b)).enumerate().map(chunk).collect()
        }
        (true, false) => {
            dx.chunks_mut(cx).zip(dg.chunks_mut(cg)).map(|(a, b)| (Some(a), b)).enumerate().map(chunk).collect()
        }
        (false, true) => dg.par_chunks_mut(cg).map(|b| (None, b)).enumerate().map(chunk).collect(),
        (false, false) => dg.chunks_mut(cg).map(|b| (None, b)).enumerate().map(chunk).collect(),
    };
    let mut dwt = vec![T::zero(); (f + 1) * k];
    for part in &parts {
        for (a, &b) in dwt.iter_mut().zip(part) {
            *a = *a + b;
        }
    }
    // back to [k, f + 1]
    (with_dx.then_some(dx), transpose(&dwt, f + 1), dg)
}

fn skip_dims(x: &Layout, wb: &Layout, g: &Layout) -> Result<SkipDims> {
    let (xd, wd, gd) = (x.dims(), wb.dims(), g.dims());
    if xd.len() != 3 || wd.len() != 2 || gd.len() != 2 || wd[1] != xd[2] + 1 || gd[0] != xd[0] || gd[1] != wd[0] {
        candle_core::bail!("voxel skip: x {xd:?}, wb {wd:?}, g {gd:?}; want [R, P, f], [k, f + 1], [R, k]");
    }
    if !SKIP_WIDTHS.contains(&wd[0]) {
        candle_core::bail!("voxel skip: width {} is not one of {SKIP_WIDTHS:?}", wd[0]);
    }
    Ok(SkipDims { p: xd[1], f: xd[2], k: wd[0] })
}

impl CustomOp3 for VoxelSkip {
    fn name(&self) -> &'static str {
        "nbagent-voxel-skip"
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
        let d = skip_dims(l1, l2, l3)?;
        let shape = Shape::from((l1.dims()[0], d.p));
        let out = match s1.dtype() {
            DType::F32 => {
                CpuStorage::F32(skip_fwd(slice::<f32>(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?, &d, self.slope as f32))
            }
            DType::F64 => {
                CpuStorage::F64(skip_fwd(slice::<f64>(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?, &d, self.slope))
            }
            dt => candle_core::bail!("voxel skip: dtype {dt:?}"),
        };
        Ok((out, shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        wb: &Tensor,
        g: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = skip_dims(x.layout(), wb.layout(), g.layout())?;
        let dev = x.device().clone();
        let grad = grad.contiguous()?;
        // the voxels are data in training: no dx unless they are tracked (the gradient checks)
        let with_dx = x.track_op();
        macro_rules! run {
            ($t:ty, $slope:expr) => {{
                // the voxels are read in place (a copy of them was 2% of a step at 64^3)
                let x = x.contiguous()?;
                let (xg, xl) = x.storage_and_layout();
                let xs = cpu(&xg, "voxel skip bwd")?;
                let (dx, dwb, dg) = skip_bwd::<$t>(
                    slice(xs, xl)?,
                    &to_vec(wb)?,
                    &to_vec(g)?,
                    &to_vec(&grad)?,
                    &d,
                    $slope,
                    with_dx,
                    self.dx_from,
                );
                (
                    dx.map(|dx| Tensor::from_vec(dx, x.shape(), &dev)).transpose()?,
                    Tensor::from_vec(dwb, wb.shape(), &dev)?,
                    Tensor::from_vec(dg, g.shape(), &dev)?,
                )
            }};
        }
        let (dx, dwb, dg) = match x.dtype() {
            DType::F32 => run!(f32, self.slope as f32),
            DType::F64 => run!(f64, self.slope),
            dt => candle_core::bail!("voxel skip bwd: dtype {dt:?}"),
        };
        Ok((dx, Some(dwb), Some(dg)))
    }
}

/// `out [R, P] = sum_j g[r, j] * leaky_relu(w[j] . x[r, v] + b[j], slope)` for `x [R, P, f]`,
/// `wb [k, f + 1]` (`[w | b]`) and `g [R, k]`, with its backward.
pub fn voxel_skip(x: &Tensor, wb: &Tensor, g: &Tensor, slope: f64) -> Result<Tensor> {
    voxel_skip_dx_from(x, wb, g, slope, 0)
}

/// [`voxel_skip`] whose backward gives `x` a gradient in its channels from `dx_from` on only (zero
/// before): `x` is the voxels' own channels (data) followed by trained features.
pub fn voxel_skip_dx_from(x: &Tensor, wb: &Tensor, g: &Tensor, slope: f64, dx_from: usize) -> Result<Tensor> {
    x.contiguous()?.apply_op3(&wb.contiguous()?, &g.contiguous()?, VoxelSkip { slope, dx_from })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn close(a: &Tensor, b: &Tensor, tol: f64) {
        let a: Vec<f64> = a.flatten_all().unwrap().to_dtype(DType::F64).unwrap().to_vec1().unwrap();
        let b: Vec<f64> = b.flatten_all().unwrap().to_dtype(DType::F64).unwrap().to_vec1().unwrap();
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < tol, "{x} vs {y}");
        }
    }

    /// The vendored candle's tiled copy of a transposed layout (a linear weight's gradient) gives
    /// what indexing the source gives, for 2-D, batched and odd-sized cases, and layouts it does
    /// not take (a transpose of leading dims, a narrowed view) still copy right.
    #[test]
    fn transposed_copies_match_indexing() {
        let dev = Device::Cpu;
        let t = |dims: &[usize]| {
            let n: usize = dims.iter().product();
            Tensor::from_vec((0..n).map(|i| i as f32 * 0.5 - 3.0).collect::<Vec<_>>(), dims, &dev).unwrap()
        };
        // [c, r] -> [r, c]
        for (c, r) in [(37, 5), (16, 16), (129, 65), (2, 300)] {
            let a = t(&[c, r]);
            let got: Vec<f32> = a.t().unwrap().contiguous().unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let src: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
            for i in 0..r {
                for j in 0..c {
                    assert_eq!(got[i * c + j], src[j * r + i], "[{c}, {r}] at ({i}, {j})");
                }
            }
        }
        // batched, a leading 1, and a transpose of leading dims (the generic path)
        for (dims, d0, d1) in
            [(vec![3, 17, 20], 1, 2), (vec![1, 4, 6], 1, 2), (vec![4, 5, 6], 0, 1), (vec![2, 3, 4, 5], 2, 3)]
        {
            let a = t(&dims);
            let x = a.transpose(d0, d1).unwrap();
            let got: Vec<f32> = x.contiguous().unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let src: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
            let (xd, xs) = (x.dims().to_vec(), x.stride().to_vec());
            for (flat, g) in got.iter().enumerate() {
                let (mut rem, mut off) = (flat, 0);
                for k in (0..xd.len()).rev() {
                    off += (rem % xd[k]) * xs[k];
                    rem /= xd[k];
                }
                assert_eq!(*g, src[off], "{dims:?} transposed ({d0}, {d1}) at {flat}");
            }
        }
        let n = t(&[6, 9]).narrow(1, 2, 5).unwrap().t().unwrap();
        let got: Vec<Vec<f32>> = n.contiguous().unwrap().to_vec2().unwrap();
        assert_eq!(got[0][0], 2.0 * 0.5 - 3.0);
        assert_eq!(got[4][5], (5 * 9 + 6) as f32 * 0.5 - 3.0);
    }

    /// The AVX-512 kernels of the shipped skip (and the compile-time-channel kernels) give the bits
    /// of the plain scalar kernels, forward and backward, including negative pre-activations (the
    /// leaky slope) and several chunks of rows.
    #[test]
    fn skip16_matches_the_scalar_kernels() {
        // the voxels' 10 channels, and those with the 16 features of `voxel_conv` (dx from 10 on)
        for (f, dx_from) in [(CHANNELS, None), (CHANNELS + 16, Some(CHANNELS)), (CHANNELS + 16, Some(0))] {
            let (rows, p, k) = (2 * SKIP_ROWS + 5, 27, 16);
            let val = |i: usize, a: f32| (i as f32 * a).sin() * 1.3;
            let x: Vec<f32> = (0..rows * p * f).map(|i| val(i, 0.37)).collect();
            let wb: Vec<f32> = (0..k * (f + 1)).map(|i| val(i, 1.91) * 0.5).collect();
            let g: Vec<f32> = (0..rows * k).map(|i| val(i, 0.53)).collect();
            let go: Vec<f32> = (0..rows * p).map(|i| val(i, 0.71)).collect();
            let d = SkipDims { p, f, k };
            let wt = skip_transpose(&wb, &d);
            let slope = 0.02f32;
            // scalar references, one chunk of rows as skip_fwd / skip_bwd take them
            let mut want_o = vec![0f32; rows * p];
            skip_fwd_rows::<f32, 16>(&x, &wt, &g, &mut want_o, &d, slope);
            let mut want_dg = vec![0f32; rows * k];
            let mut want_dw = vec![0f32; (f + 1) * k];
            let mut want_dx = vec![0f32; x.len()];
            let from = dx_from.unwrap_or(0);
            let wdx = dx_from.map(|_| want_dx.as_mut_slice());
            skip_bwd_rows::<f32, 16>(&x, &wt, &g, &go, wdx, &mut want_dg, &mut want_dw, &d, slope, from);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert!(want_o.iter().any(|&v| v < 0.0) && want_o.iter().any(|&v| v > 0.0));
            if let Some(from) = dx_from {
                assert!(want_dx.chunks(f).all(|v| v[..from].iter().all(|&e| e == 0.0)));
                assert!(want_dx.iter().any(|&e| e != 0.0));
            }
            // the AVX-512 kernels, where the CPU has them
            if !use_skip16::<f32>(&d) {
                eprintln!("no AVX-512F here: skip16 not checked");
                return;
            }
            #[cfg(target_arch = "x86_64")]
            {
                let mut o = vec![0f32; rows * p];
                let (mut dg, mut dw, mut dx) = (vec![0f32; rows * k], vec![0f32; (f + 1) * k], vec![0f32; x.len()]);
                // SAFETY: the CPU has AVX-512F (checked).
                unsafe {
                    if f == CHANNELS {
                        skip16::fwd::<CHANNELS>(&x, &wt, &g, &mut o, p, slope);
                        skip16::bwd::<CHANNELS>(&x, &wt, &g, &go, None, &mut dg, &mut dw, p, slope);
                    } else {
                        skip16::fwd::<{ CHANNELS + 16 }>(&x, &wt, &g, &mut o, p, slope);
                        let adx = dx_from.map(|from| (dx.as_mut_slice(), from));
                        skip16::bwd::<{ CHANNELS + 16 }>(&x, &wt, &g, &go, adx, &mut dg, &mut dw, p, slope);
                    }
                }
                assert_eq!(bits(&o), bits(&want_o));
                assert_eq!(bits(&dg), bits(&want_dg));
                assert_eq!(bits(&dw), bits(&want_dw));
                assert_eq!(bits(&dx), bits(&want_dx), "dx, {f} channels");
            }
        }
    }

    #[test]
    fn fused_forwards_match_candle_compositions() {
        let dev = Device::Cpu;
        // big enough to take the parallel path as well
        let x = Tensor::randn(0f32, 2.0, (4, 64, 257), &dev).unwrap();
        close(&softmax_last(&x).unwrap(), &candle_nn::ops::softmax(&x, candle_core::D::Minus1).unwrap(), 1e-6);
        let w = Tensor::randn(1f32, 0.5, 257, &dev).unwrap();
        let b = Tensor::randn(0f32, 0.5, 257, &dev).unwrap();
        let slow = candle_nn::ops::layer_norm_slow(&x, &w, &b, 1e-5).unwrap();
        close(&layer_norm(&x, &w, &b, 1e-5).unwrap(), &slow, 1e-4);
        let x = Tensor::randn(0f32, 1.0, (4, 64, 256), &dev).unwrap();
        for v in [-3.0f32, -0.7, 0.0, 0.3, 1.1, 2.5, 6.0] {
            assert!((Real::erf(v) as f64 - libm::erf(v as f64)).abs() < 3e-7, "erf({v})");
        }
        for i in -800..=800 {
            let v = i as f32 * 0.1;
            let (got, want) = (exp_f32(v) as f64, (v as f64).exp());
            assert!(((got - want) / want).abs() < 3e-7, "exp({v}): {got} vs {want}");
        }
        let a = x.narrow(2, 0, 128).unwrap();
        let g = x.narrow(2, 128, 128).unwrap();
        close(&geglu(&x).unwrap(), &a.mul(&g.gelu_erf().unwrap()).unwrap(), 1e-5);
        // the voxel skip against its composition: [R, P, f] x [k, f] -> lrelu -> [R, P, k] x [R, k, 1]
        let (r, p, f, k) = (70, 64, 10, 16);
        let x = Tensor::randn(0f32, 1.0, (r, p, f), &dev).unwrap();
        let w = Tensor::randn(0f32, 0.5, (k, f), &dev).unwrap();
        let b = Tensor::randn(0f32, 0.5, (k, 1), &dev).unwrap();
        let g = Tensor::randn(0f32, 1.0, (r, k), &dev).unwrap();
        let wb = Tensor::cat(&[&w, &b], 1).unwrap();
        let h = x.broadcast_matmul(&w.t().unwrap()).unwrap().broadcast_add(&b.squeeze(1).unwrap()).unwrap();
        let a = candle_nn::ops::leaky_relu(&h, 0.02).unwrap();
        let want = a.matmul(&g.unsqueeze(2).unwrap()).unwrap().squeeze(2).unwrap();
        close(&voxel_skip(&x, &wb, &g, 0.02).unwrap(), &want, 1e-4);
    }

    /// LayerNorm's backward from the forward's saved row statistics has the bits of the backward
    /// that recomputes them, and the forward's output does not depend on whether it keeps them.
    #[test]
    fn layer_norm_backward_from_saved_statistics_has_the_recomputed_bits() {
        let dev = candle_core::Device::Cpu;
        let (rows, d) = (2 * ROWS_PER_TASK + 3, 40);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let x: Vec<f32> = to_vec(&Tensor::randn(0.5f32, 2.0, (rows, d), &dev).unwrap()).unwrap();
        let g: Vec<f32> = to_vec(&Tensor::randn(0f32, 1.0, (rows, d), &dev).unwrap()).unwrap();
        let w: Vec<f32> = to_vec(&Tensor::randn(1f32, 0.3, d, &dev).unwrap()).unwrap();
        let b: Vec<f32> = to_vec(&Tensor::randn(0f32, 0.3, d, &dev).unwrap()).unwrap();
        let (y, st) = ln_fwd(&x, &w, &b, 1e-5, true);
        let (y2, none) = ln_fwd(&x, &w, &b, 1e-5, false);
        assert!(none.is_none());
        assert_eq!(bits(&y), bits(&y2));
        let st = st.unwrap();
        assert_eq!(st.len(), 2 * rows);
        let (a, wa, ba) = ln_bwd(&x, &w, &g, Some(&st), 1e-5);
        let (c, wc, bc) = ln_bwd(&x, &w, &g, None, 1e-5);
        assert_eq!((bits(&a), bits(&wa), bits(&ba)), (bits(&c), bits(&wc), bits(&bc)));
    }

    /// GEGLU's backward from the forward's saved `1 + erf` has the bits of the backward that
    /// recomputes it, and the saved values are the forward's own (f32, rows over several tasks).
    #[test]
    fn geglu_backward_from_the_saved_erf_has_the_recomputed_bits() {
        let dev = candle_core::Device::Cpu;
        let h = 24;
        let rows = 3 * ROWS_PER_TASK + 5;
        let x = Tensor::randn(0f32, 2.0, (rows, 2 * h), &dev).unwrap();
        let g = Tensor::randn(0f32, 1.0, (rows, h), &dev).unwrap();
        let (xv, gv): (Vec<f32>, Vec<f32>) = (to_vec(&x).unwrap(), to_vec(&g).unwrap());
        let (y, e) = geglu_fwd(&xv, h, true);
        let (y2, none) = geglu_fwd(&xv, h, false);
        assert!(none.is_none());
        assert_eq!(
            y.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            y2.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        let e = e.unwrap();
        for (r, er) in e.chunks(h).enumerate() {
            for (i, &v) in er.iter().enumerate() {
                assert_eq!(v.to_bits(), one_plus_erf(xv[r * 2 * h + h + i]).to_bits());
            }
        }
        let a = geglu_bwd(&xv, &gv, Some(&e), h);
        let b = geglu_bwd(&xv, &gv, None, h);
        assert_eq!(
            a.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            b.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        // and through autograd (the saved path) the same gradient
        let var = candle_core::Var::from_tensor(&x).unwrap();
        let grads = (geglu(var.as_tensor()).unwrap() * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let ga: Vec<f32> = to_vec(grads.get(var.as_tensor()).unwrap()).unwrap();
        assert_eq!(
            ga.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            b.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
    }

    /// The fused leaky ReLU gives candle-nn's composition's bits, forward and backward, including
    /// exact zeros (where candle's maximum and minimum split the gradient), in f32 and f64.
    #[test]
    fn leaky_relu_gives_the_candle_compositions_bits() {
        let dev = Device::Cpu;
        for dt in [DType::F32, DType::F64] {
            let mut v: Vec<f64> = (0..3001).map(|i| ((i * 7919) % 2003) as f64 / 97.0 - 10.0).collect();
            v.extend([0.0, 0.0, 1e-30, -1e-30, 5.0, -5.0]);
            let n = v.len();
            let x =
                candle_core::Var::from_tensor(&Tensor::from_vec(v, n, &dev).unwrap().to_dtype(dt).unwrap()).unwrap();
            let up = Tensor::randn(0f32, 1.0, n, &dev).unwrap().to_dtype(dt).unwrap();
            let bits = |t: &Tensor| -> Vec<u64> {
                match dt {
                    DType::F32 => t.to_vec1::<f32>().unwrap().iter().map(|v| v.to_bits() as u64).collect(),
                    _ => t.to_vec1::<f64>().unwrap().iter().map(|v| v.to_bits()).collect(),
                }
            };
            let fused = leaky_relu(x.as_tensor(), 0.02).unwrap();
            let want = candle_nn::ops::leaky_relu(x.as_tensor(), 0.02).unwrap();
            assert_eq!(bits(&fused), bits(&want), "{dt:?} forward");
            let g_fused = (&fused * &up).unwrap().sum_all().unwrap().backward().unwrap();
            let g_want = (&want * &up).unwrap().sum_all().unwrap().backward().unwrap();
            let (a, b) = (g_fused.get(x.as_tensor()).unwrap(), g_want.get(x.as_tensor()).unwrap());
            assert_eq!(bits(a), bits(b), "{dt:?} gradient");
        }
    }
}
