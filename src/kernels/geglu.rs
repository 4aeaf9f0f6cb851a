//! GEGLU (`a * gelu(g)` over the two halves of the last dimension), exact erf GELU; the
//! backward reuses the forward's erf.

use super::*;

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
        // both read in place, not copied (docs/benchmarks.md)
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
    if super::composed::off_cpu(x) {
        return super::composed::geglu(x);
    }
    x.contiguous()?.apply_op1(Geglu { saved: saved_if_tracked(&[x]) })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// GEGLU's backward from the forward's saved `1 + erf` has the bits of the backward that
    /// recomputes it, and the saved values are the forward's own (f32, rows over several tasks).
    #[test]
    fn geglu_backward_from_the_saved_erf_has_the_recomputed_bits() {
        let dev = candle_core::Device::Cpu;
        let h = 24;
        let rows = 3 * ROWS_PER_TASK + 5;
        let x = crate::util::randn("geglu.rs:256", 0.0, 2.0, (rows, 2 * h), candle_core::DType::F32, &dev).unwrap();
        let g = crate::util::randn("geglu.rs:257", 0.0, 1.0, (rows, h), candle_core::DType::F32, &dev).unwrap();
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
}
