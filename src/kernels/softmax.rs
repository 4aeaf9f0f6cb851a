//! Softmax over the last dimension, with its backward from the saved output.

use super::*;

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
    if super::composed::off_cpu(x) {
        return super::composed::softmax_last(x);
    }
    x.contiguous()?.apply_op1(Softmax)
}
