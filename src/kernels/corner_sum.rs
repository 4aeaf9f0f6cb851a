//! The weighted sum of trilinear sampling's eight corners, with its backward.

use super::*;

/// `out[p, c] = sum_k a[k, p, c] * w[k, p]` over the eight corners `k` of a point's cell, in one
/// pass, and its gradient `g[p, c] * w[k, p]` in one more, with the bits of the composition it
/// replaces (`a.broadcast_mul(w).sum(0)`: each product rounded, then added from zero in corner
/// order; its backward copies `g` and multiplies it by `w`). The weights are constants (a point's
/// position is data, not a variable). The composition wrote an 8x larger product and reduced it
/// over its leading, strided dimension, which was most of SSR's sampler.
struct CornerSum {
    /// `[8, points]`, row-major.
    weight: Vec<f32>,
    points: usize,
}

fn cs_fwd<T: Real>(a: &[T], w: &[f32], np: usize, c: usize) -> Vec<T> {
    let mut out = vec![T::zero(); np * c];
    out.par_chunks_mut(c.max(1)).enumerate().with_min_len(64).for_each(|(p, o)| {
        for k in 0..8 {
            let wk = T::from(w[k * np + p]).expect("f32 converts");
            let row = &a[(k * np + p) * c..][..c];
            for (o, &x) in o.iter_mut().zip(row) {
                *o += x * wk;
            }
        }
    });
    out
}

fn cs_bwd<T: Real>(g: &[T], w: &[f32], np: usize, c: usize) -> Vec<T> {
    let mut out = vec![T::zero(); 8 * np * c];
    out.par_chunks_mut(c.max(1)).enumerate().with_min_len(64).for_each(|(kp, o)| {
        let (k, p) = (kp / np, kp % np);
        let wk = T::from(w[k * np + p]).expect("f32 converts");
        for (o, &gv) in o.iter_mut().zip(&g[p * c..][..c]) {
            *o = gv * wk;
        }
    });
    out
}

impl CustomOp1 for CornerSum {
    fn name(&self) -> &'static str {
        "nbagent-corner-sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (k, np, c) = l.shape().dims3()?;
        if k != 8 || np != self.points {
            candle_core::bail!("corner sum: corners {:?}, want [8, {}, c]", l.shape().dims(), self.points);
        }
        let out = match s.dtype() {
            DType::F32 => CpuStorage::F32(cs_fwd(slice::<f32>(s, l)?, &self.weight, np, c)),
            DType::F64 => CpuStorage::F64(cs_fwd(slice::<f64>(s, l)?, &self.weight, np, c)),
            dt => candle_core::bail!("corner sum: dtype {dt:?}"),
        };
        Ok((out, Shape::from((np, c))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (shape, dev) = (arg.shape().clone(), arg.device().clone());
        let (np, c) = grad.dims2()?;
        let grad = grad.contiguous()?;
        let (gg, gl) = grad.storage_and_layout();
        let gs = cpu(&gg, "corner sum bwd")?;
        let da = match grad.dtype() {
            DType::F32 => Tensor::from_vec(cs_bwd(slice::<f32>(gs, gl)?, &self.weight, np, c), shape, &dev)?,
            DType::F64 => Tensor::from_vec(cs_bwd(slice::<f64>(gs, gl)?, &self.weight, np, c), shape, &dev)?,
            dt => candle_core::bail!("corner sum bwd: dtype {dt:?}"),
        };
        Ok(Some(da))
    }
}

/// `corners.broadcast_mul(weight).sum(0)` for `corners` `[8, points, c]` and constant `weight`
/// `[8, points, 1]` (f32), with that composition's bits; off the CPU, that composition.
pub fn corner_sum(corners: &Tensor, weight: &Tensor) -> Result<Tensor> {
    if super::composed::off_cpu(corners) {
        return corners.broadcast_mul(&weight.to_dtype(corners.dtype())?)?.sum(0);
    }
    let points = weight.dim(1)?;
    let weight: Vec<f32> = weight.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    corners.contiguous()?.apply_op1(CornerSum { weight, points })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// The fused sum gives the composition's bits forward and backward, in f32 and f64, on
    /// uneven weights (trilinear ones sum to 1; these need not) and a channel count that is not a
    /// multiple of any vector width.
    #[test]
    fn corner_sum_gives_the_compositions_bits() {
        let dev = Device::Cpu;
        let (np, c) = (301, 13);
        let w = crate::util::randn("corner_sum.rs:w", 0.0, 1.0, (8, np, 1), DType::F32, &dev).unwrap();
        for dt in [DType::F32, DType::F64] {
            let a = crate::util::randn("corner_sum.rs:a", 0.0, 3.0, (8, np, c), DType::F32, &dev).unwrap();
            let a = Var::from_tensor(&a.to_dtype(dt).unwrap()).unwrap();
            let up = crate::util::randn("corner_sum.rs:g", 0.0, 1.0, (np, c), DType::F32, &dev)
                .unwrap()
                .to_dtype(dt)
                .unwrap();
            let bits = |t: &Tensor| -> Vec<u64> {
                let t = t.flatten_all().unwrap();
                match dt {
                    DType::F32 => t.to_vec1::<f32>().unwrap().iter().map(|v| v.to_bits() as u64).collect(),
                    _ => t.to_vec1::<f64>().unwrap().iter().map(|v| v.to_bits()).collect(),
                }
            };
            let fused = corner_sum(a.as_tensor(), &w).unwrap();
            let composed = a.as_tensor().broadcast_mul(&w.to_dtype(dt).unwrap()).unwrap().sum(0).unwrap();
            assert_eq!(fused.dims(), &[np, c]);
            assert_eq!(bits(&fused), bits(&composed), "{dt:?} forward");
            let gf = (fused * &up).unwrap().sum_all().unwrap().backward().unwrap();
            let gc = (composed * &up).unwrap().sum_all().unwrap().backward().unwrap();
            assert_eq!(bits(gf.get(&a).unwrap()), bits(gc.get(&a).unwrap()), "{dt:?} backward");
        }
        let bad = Tensor::zeros((7, np, c), DType::F32, &dev).unwrap();
        assert!(corner_sum(&bad, &w).is_err());
    }
}
