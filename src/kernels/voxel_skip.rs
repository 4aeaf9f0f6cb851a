//! The gated voxel skip of the translation head: per token, `sum_j gate[j] * lrelu(d0_j(voxel))`
//! over its patch's voxels, with its backward; an AVX-512 path for the shipped width (`skip16`).

use super::*;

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
/// `kernels::voxel_skip::tests::skip16_matches_the_scalar_kernels`).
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
                // the voxels are read in place, not copied (docs/benchmarks.md)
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
    if super::composed::off_cpu(x) {
        return super::composed::voxel_skip(x, wb, g, slope, dx_from);
    }
    x.contiguous()?.apply_op3(&wb.contiguous()?, &g.contiguous()?, VoxelSkip { slope, dx_from })
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
