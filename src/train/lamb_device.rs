//! LAMB's update for a GPU (`Lamb::step_device`): [`Lamb::step_ops`] with the trust ratios kept
//! on the device, for variables that are not on the CPU (`Lamb::step_with` dispatches).

use super::lamb::{layer_adapted, Lamb};
use candle_core::{DType, Result, Tensor};

impl Lamb {
    /// [`Lamb::step_ops`] for a GPU: the trust ratios stay on the device (a `where` instead of a
    /// branch on each variable's norms read back), so a step reads back one number, the global
    /// gradient norm, instead of three per variable. Its f32 trust ratio may round differently
    /// from `step_ops`'s f64 one (tested to 1e-6).
    pub fn step_device(&mut self, grads: &[Option<Tensor>], lr: f64, clip: f64) -> Result<f64> {
        if grads.len() != self.params.len() {
            candle_core::bail!("{} gradients for {} parameters", grads.len(), self.params.len());
        }
        let sq: Vec<Tensor> =
            grads.iter().flatten().map(|g| g.sqr()?.sum_all()?.to_dtype(DType::F32)).collect::<Result<_>>()?;
        let norm = match sq.is_empty() {
            true => 0.0,
            false => Tensor::stack(&sq, 0)?.sum_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()?.sqrt(),
        };
        let scale = if clip > 0.0 && norm > clip { clip / (norm + 1e-6) } else { 1.0 };
        let c = self.cfg;
        for ((name, var, m, v), g) in self.params.iter_mut().zip(grads) {
            let Some(g) = g else { continue };
            let g = if scale != 1.0 { (g * scale)? } else { g.clone() };
            *m = ((&*m * c.beta1)? + (&g * (1.0 - c.beta1))?)?;
            *v = ((&*v * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
            let w = var.as_tensor();
            let mut step = m.div(&(v.sqrt()? + c.eps)?)?;
            if c.weight_decay != 0.0 {
                step = (step + (w * c.weight_decay)?)?;
            }
            let rate = if layer_adapted(name) {
                let w_norm = w.sqr()?.sum_all()?.sqrt()?.clamp(0f32, 10f32)?;
                let s_norm = step.sqr()?.sum_all()?.sqrt()?;
                let both = (w_norm.gt(0f64)?.to_dtype(DType::F32)? * s_norm.gt(0f64)?.to_dtype(DType::F32)?)?;
                let ratio = (w_norm / s_norm.maximum(f32::MIN_POSITIVE)?)?;
                let trust = ((&ratio * &both)? + (1.0 - &both)?)?;
                (trust * lr)?.to_dtype(w.dtype())?
            } else {
                Tensor::new(lr as f32, w.device())?.to_dtype(w.dtype())?
            };
            var.set(&(w - step.broadcast_mul(&rate)?)?)?;
        }
        self.steps += 1;
        Ok(norm)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::LambConfig;
    use candle_core::Device;
    use candle_nn::{VarBuilder, VarMap};

    /// The GPU update (run here on the CPU) follows the candle-op update to f32 rounding: a zero
    /// weight (trust 1), an adapter factor (no trust ratio), a missing gradient, clipping.
    #[test]
    fn the_device_update_follows_the_candle_op_update() {
        let dev = Device::Cpu;
        let make = || {
            let map = VarMap::new();
            let vb = VarBuilder::from_varmap(&map, DType::F32, &dev);
            for (name, n, scale) in
                [("a", 300usize, 1.0f32), ("zero", 7, 0.0), ("sep.lora.q.b", 12, 0.01), ("d", 5, 2.0)]
            {
                vb.get_with_hints(n, name, candle_nn::Init::Const(0.0)).unwrap();
                let vals: Vec<f32> = (0..n).map(|i| ((i * 3 + name.len()) as f32 * 0.41).sin() * scale).collect();
                map.data().lock().unwrap()[name].set(&Tensor::new(vals, &dev).unwrap()).unwrap();
            }
            map
        };
        let (ma, mb) = (make(), make());
        let mut ops = Lamb::new(&ma, LambConfig::default(), &|_| true).unwrap();
        let mut gpu = Lamb::new(&mb, LambConfig::default(), &|_| true).unwrap();
        for step in 0..5 {
            let grads: Vec<Option<Tensor>> = ops
                .params
                .iter()
                .enumerate()
                .map(|(i, (_, v, _, _))| {
                    (i != 3 || step % 2 == 0).then(|| {
                        let n = v.as_tensor().elem_count();
                        let g: Vec<f32> = (0..n).map(|j| ((j * 11 + i + step) as f32 * 0.13).cos()).collect();
                        Tensor::new(g, &dev).unwrap()
                    })
                })
                .collect();
            let clip = if step % 2 == 1 { 1.0 } else { 0.0 };
            let n1 = ops.step_ops(&grads, 1e-2, clip).unwrap();
            let n2 = gpu.step_device(&grads, 1e-2, clip).unwrap();
            assert!((n1 - n2).abs() < 1e-6 * n1, "norm {n1} vs {n2}");
            for ((name, v1, _, _), (_, v2, _, _)) in ops.params.iter().zip(&gpu.params) {
                let (a, b) = (v1.as_tensor().to_vec1::<f32>().unwrap(), v2.as_tensor().to_vec1::<f32>().unwrap());
                for (x, y) in a.iter().zip(&b) {
                    assert!((x - y).abs() <= 1e-6 * (1.0 + x.abs()), "{name} step {step}: {x} vs {y}");
                }
            }
        }
        // the zero weight moved (trust 1), so the comparison saw a real step there
        let z = ops.params.iter().find(|p| p.0 == "zero").unwrap().1.as_tensor().to_vec1::<f32>().unwrap();
        assert!(z.iter().any(|&v| v != 0.0));
    }
}
