//! LayerNorm over the last dimension; the backward reuses the forward's per-row mean and
//! `1 / sqrt(var + eps)`.

use super::*;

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
    if super::composed::off_cpu(x) {
        return super::composed::layer_norm(x, w, b, eps);
    }
    x.contiguous()?.apply_op3(w, b, LayerNormOp { eps, saved: saved_if_tracked(&[x, w, b]) })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// LayerNorm's backward from the forward's saved row statistics has the bits of the backward
    /// that recomputes them, and the forward's output does not depend on whether it keeps them.
    #[test]
    fn layer_norm_backward_from_saved_statistics_has_the_recomputed_bits() {
        let dev = candle_core::Device::Cpu;
        let (rows, d) = (2 * ROWS_PER_TASK + 3, 40);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let x: Vec<f32> = to_vec(
            &crate::util::randn("layer_norm.rs:255", 0.5, 2.0, (rows, d), candle_core::DType::F32, &dev).unwrap(),
        )
        .unwrap();
        let g: Vec<f32> = to_vec(
            &crate::util::randn("layer_norm.rs:256", 0.0, 1.0, (rows, d), candle_core::DType::F32, &dev).unwrap(),
        )
        .unwrap();
        let w: Vec<f32> =
            to_vec(&crate::util::randn("layer_norm.rs:257", 1.0, 0.3, d, candle_core::DType::F32, &dev).unwrap())
                .unwrap();
        let b: Vec<f32> =
            to_vec(&crate::util::randn("layer_norm.rs:258", 0.0, 0.3, d, candle_core::DType::F32, &dev).unwrap())
                .unwrap();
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
}
