//! Leaky ReLU, with its backward.

use super::*;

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
    if super::composed::off_cpu(x) {
        return super::composed::leaky_relu(x, slope);
    }
    x.contiguous()?.apply_op1(LeakyRelu { slope })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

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
            let up = crate::util::randn("leaky_relu.rs:100", 0.0, 1.0, n, candle_core::DType::F32, &dev)
                .unwrap()
                .to_dtype(dt)
                .unwrap();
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
