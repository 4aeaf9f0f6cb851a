//! Fused CPU kernels with their own backward, one file each: softmax over the last dimension
//! (`softmax`), LayerNorm (`layer_norm`), bias add (`bias`), GEGLU (`geglu`), leaky ReLU
//! (`leaky_relu`) and the gated voxel skip (`voxel_skip`). candle builds these from chains of
//! elementwise ops (a LayerNorm is ~9 ops forward and ~20 backward, each a pass over memory and
//! an allocation), which made them most of a training step; candle's own fused softmax and
//! LayerNorm have no backward at all (stack-notes). Each kernel works row by row, rows split over
//! rayon's threads: a row's arithmetic does not depend on the thread count, so the bits do not
//! either. This file holds what they share: the `Real` element type, ordered sums, the row loop,
//! the SIMD level (`NBAGENT_SIMD`, AVX2, AVX-512) and the values a forward keeps for its
//! backward. Gradients are checked against finite differences in `model/layers.rs`.

pub mod bias;
pub mod composed;
pub mod corner_sum;
pub mod geglu;
pub mod layer_norm;
pub mod leaky_relu;
pub mod softmax;
pub mod voxel_skip;

pub use bias::add_bias;
pub use corner_sum::corner_sum;
pub use geglu::geglu;
pub use layer_norm::layer_norm;
pub use leaky_relu::leaky_relu;
pub use softmax::softmax_last;
pub(crate) use voxel_skip::transpose;
pub use voxel_skip::{voxel_skip, voxel_skip_dx_from, SKIP_WIDTHS};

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
/// it, without the memset of `vec![0; n]` (docs/benchmarks.md: what the memsets cost a step).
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
pub(crate) const ROWS_PER_TASK: usize = 64;

#[inline(always)]
pub(crate) fn each_row<T: Real>(
    input: &[T],
    d_in: usize,
    out: &mut [T],
    d_out: usize,
    f: &(impl Fn(&[T], &mut [T]) + Sync),
) {
    out.chunks_mut(d_out).zip(input.chunks(d_in)).for_each(|(o, i)| f(i, o));
}

/// The same loop compiled for AVX2 + FMA, so that the row kernels (inlined into it) vectorise
/// 8-wide; chosen at run time, like gemm's kernels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn each_row_avx2<T: Real>(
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

pub(crate) fn each_row_best<T: Real>(
    input: &[T],
    d_in: usize,
    out: &mut [T],
    d_out: usize,
    f: &(impl Fn(&[T], &mut [T]) + Sync),
) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: the CPU has AVX2 and FMA (checked above).
        unsafe { each_row_avx2(input, d_in, out, d_out, f) };
        return;
    }
    each_row(input, d_in, out, d_out, f)
}

/// Run `f(row_in, row_out)` over rows of `d_in` / `d_out` elements, in parallel for big inputs.
pub(crate) fn rows<T: Real>(input: &[T], d_in: usize, out: &mut [T], d_out: usize, f: impl Fn(&[T], &mut [T]) + Sync) {
    if input.len() >= PAR_MIN && rayon::current_num_threads() > 1 {
        out.par_chunks_mut(d_out * ROWS_PER_TASK)
            .zip(input.par_chunks(d_in * ROWS_PER_TASK))
            .for_each(|(o, i)| each_row_best(i, d_in, o, d_out, &f));
    } else {
        each_row_best(input, d_in, out, d_out, &f);
    }
}

pub(crate) fn to_vec<T: Real>(t: &Tensor) -> Result<Vec<T>> {
    t.flatten_all()?.to_vec1::<T>()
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

// ---------------------------------------------------------------- values kept for a backward

/// Values a fused op's forward computes and its backward reuses (the same values, so the same bits).
#[derive(Debug)]
pub(crate) enum Kept {
    F32(Vec<f32>),
    F64(Vec<f64>),
}

/// Where a forward leaves its [`Kept`] values for the backward, which takes them.
pub(crate) type Saved = std::sync::Arc<std::sync::Mutex<Option<Kept>>>;

/// A slot for an op whose output will be differentiated (any of `inputs` tracks a gradient), else
/// none: inference keeps nothing.
pub(crate) fn saved_if_tracked(inputs: &[&Tensor]) -> Option<Saved> {
    inputs.iter().any(|t| t.track_op()).then(|| std::sync::Arc::new(std::sync::Mutex::new(None)))
}

pub(crate) fn store(saved: &Option<Saved>, kept: Option<Kept>, op: &str) -> Result<()> {
    if let Some(s) = saved {
        *s.lock().map_err(|_| candle_core::Error::Msg(format!("{op}: a poisoned lock")))? = kept;
    }
    Ok(())
}

pub(crate) fn take(saved: &Option<Saved>, op: &str) -> Result<Option<Kept>> {
    match saved {
        Some(s) => Ok(s.lock().map_err(|_| candle_core::Error::Msg(format!("{op}: a poisoned lock")))?.take()),
        None => Ok(None),
    }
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

    #[test]
    fn fused_forwards_match_candle_compositions() {
        let dev = Device::Cpu;
        // big enough to take the parallel path as well
        let x = crate::util::randn("mod.rs:379", 0.0, 2.0, (4, 64, 257), candle_core::DType::F32, &dev).unwrap();
        close(&softmax_last(&x).unwrap(), &candle_nn::ops::softmax(&x, candle_core::D::Minus1).unwrap(), 1e-6);
        let w = crate::util::randn("mod.rs:381", 1.0, 0.5, 257, candle_core::DType::F32, &dev).unwrap();
        let b = crate::util::randn("mod.rs:382", 0.0, 0.5, 257, candle_core::DType::F32, &dev).unwrap();
        let slow = candle_nn::ops::layer_norm_slow(&x, &w, &b, 1e-5).unwrap();
        close(&layer_norm(&x, &w, &b, 1e-5).unwrap(), &slow, 1e-4);
        let x = crate::util::randn("mod.rs:385", 0.0, 1.0, (4, 64, 256), candle_core::DType::F32, &dev).unwrap();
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
        let x = crate::util::randn("mod.rs:399", 0.0, 1.0, (r, p, f), candle_core::DType::F32, &dev).unwrap();
        let w = crate::util::randn("mod.rs:400", 0.0, 0.5, (k, f), candle_core::DType::F32, &dev).unwrap();
        let b = crate::util::randn("mod.rs:401", 0.0, 0.5, (k, 1), candle_core::DType::F32, &dev).unwrap();
        let g = crate::util::randn("mod.rs:402", 0.0, 1.0, (r, k), candle_core::DType::F32, &dev).unwrap();
        let wb = Tensor::cat(&[&w, &b], 1).unwrap();
        let h = x.broadcast_matmul(&w.t().unwrap()).unwrap().broadcast_add(&b.squeeze(1).unwrap()).unwrap();
        let a = candle_nn::ops::leaky_relu(&h, 0.02).unwrap();
        let want = a.matmul(&g.unsqueeze(2).unwrap()).unwrap().squeeze(2).unwrap();
        close(&voxel_skip(&x, &wb, &g, 0.02).unwrap(), &want, 1e-4);
    }
}
