//! A bias added along the last dimension; its gradient is the column sums.

use super::*;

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
    if super::composed::off_cpu(x) {
        return super::composed::add_bias(x, b);
    }
    x.contiguous()?.apply_op2(&b.contiguous()?, BiasAdd)
}
