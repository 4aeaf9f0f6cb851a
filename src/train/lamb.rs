//! LAMB as PerAct uses it (`helpers/optim/lamb.py`, after cybertronai's pytorch-lamb): Adam
//! moments without bias correction, weight decay added to the Adam step, and a trust ratio
//! `clamp(|w|, 0, 10) / |step|` (1 when either norm is 0). PerAct: lr 5e-4, betas (0.9, 0.999),
//! eps 1e-6, weight decay 1e-6. candle-nn has no LAMB, and its AdamW hides its moments, which a
//! checkpoint must hold: here they are public, in variable-name order.

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};
use candle_nn::VarMap;

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LambConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for LambConfig {
    fn default() -> Self {
        LambConfig { lr: 5e-4, beta1: 0.9, beta2: 0.999, eps: 1e-6, weight_decay: 1e-6 }
    }
}

pub struct Lamb {
    pub cfg: LambConfig,
    /// (name, variable, first moment, second moment), sorted by name.
    pub params: Vec<(String, Var, Tensor, Tensor)>,
    pub steps: u64,
}

impl Lamb {
    /// Optimise the variables of `map` whose names pass `trainable` (frozen parts are left out).
    pub fn new(map: &VarMap, cfg: LambConfig, trainable: &dyn Fn(&str) -> bool) -> Result<Lamb> {
        let data = map.data().lock().map_err(|_| candle_core::Error::Msg("variable map poisoned".into()))?;
        let mut params = Vec::new();
        for (name, var) in data.iter().filter(|(n, _)| trainable(n)) {
            let z = var.as_tensor().zeros_like()?;
            params.push((name.clone(), var.clone(), z.clone(), z));
        }
        params.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(Lamb { cfg, params, steps: 0 })
    }

    /// Number of trainable scalars.
    pub fn trainable(&self) -> usize {
        self.params.iter().map(|p| p.1.as_tensor().elem_count()).sum()
    }

    /// One step from the gradients of `loss` at the configured learning rate, no clipping.
    pub fn backward_step(&mut self, loss: &Tensor) -> Result<()> {
        let grads = loss.backward()?;
        self.step(&grads, self.cfg.lr, 0.0).map(|_| ())
    }

    /// The gradients of the trainable variables, in `params` order.
    pub fn collect(&self, grads: &GradStore) -> Vec<Option<Tensor>> {
        self.params.iter().map(|(_, var, _, _)| grads.get(var.as_tensor()).cloned()).collect()
    }

    /// Global L2 norm of gradients in `params` order.
    pub fn grad_norm(grads: &[Option<Tensor>]) -> Result<f64> {
        let mut sq = 0f64;
        for g in grads.iter().flatten() {
            sq += g.sqr()?.sum_all()?.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?;
        }
        Ok(sq.sqrt())
    }

    /// One step at learning rate `lr`; when `clip > 0` the gradients are scaled so that their
    /// global norm is at most `clip` (torch's `clip_grad_norm_`). Returns the norm before clipping.
    pub fn step(&mut self, grads: &GradStore, lr: f64, clip: f64) -> Result<f64> {
        let g = self.collect(grads);
        self.step_with(&g, lr, clip)
    }

    /// As [`Lamb::step`], with the gradients given in `params` order (`None`: no gradient).
    pub fn step_with(&mut self, grads: &[Option<Tensor>], lr: f64, clip: f64) -> Result<f64> {
        if grads.len() != self.params.len() {
            candle_core::bail!("{} gradients for {} parameters", grads.len(), self.params.len());
        }
        let norm = Self::grad_norm(grads)?;
        let scale = if clip > 0.0 && norm > clip { clip / (norm + 1e-6) } else { 1.0 };
        let c = self.cfg;
        for ((_, var, m, v), g) in self.params.iter_mut().zip(grads) {
            let Some(g) = g else { continue };
            let g = if scale != 1.0 { (g * scale)? } else { g.clone() };
            let g = &g;
            *m = ((&*m * c.beta1)? + (g * (1.0 - c.beta1))?)?;
            *v = ((&*v * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
            let w = var.as_tensor();
            let mut step = m.div(&(v.sqrt()? + c.eps)?)?;
            if c.weight_decay != 0.0 {
                step = (step + (w * c.weight_decay)?)?;
            }
            let w_norm =
                w.sqr()?.sum_all()?.sqrt()?.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?.clamp(0.0, 10.0);
            let s_norm = step.sqr()?.sum_all()?.sqrt()?.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?;
            let trust = if w_norm == 0.0 || s_norm == 0.0 { 1.0 } else { w_norm / s_norm };
            var.set(&(w - (step * (lr * trust))?)?)?;
        }
        self.steps += 1;
        Ok(norm)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarBuilder;

    #[test]
    fn one_step_matches_a_hand_computation() {
        let dev = Device::Cpu;
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F64, &dev);
        vb.get_with_hints(2, "w", candle_nn::Init::Const(0.0)).unwrap();
        map.data().lock().unwrap()["w"].set(&Tensor::new(&[3.0f64, -4.0], &dev).unwrap()).unwrap();
        let cfg = LambConfig { lr: 0.1, weight_decay: 0.01, ..LambConfig::default() };
        let mut opt = Lamb::new(&map, cfg, &|_| true).unwrap();
        // loss = sum(w^2) -> grad = 2w = (6, -8)
        let loss = map.data().lock().unwrap()["w"].as_tensor().sqr().unwrap().sum_all().unwrap();
        opt.backward_step(&loss).unwrap();
        // by hand: m = 0.1 g = (0.6, -0.8); v = 0.001 g^2 = (0.036, 0.064);
        // adam = m / (sqrt(v) + 1e-6) = (0.6/0.18973766, -0.8/0.25298321) = (3.1622610, -3.1622652)
        // step = adam + 0.01 w = (3.1922610, -3.2022652); |w| = 5; |step| = 4.5215...
        let g = [6.0f64, -8.0];
        let w0 = [3.0f64, -4.0];
        let step: Vec<f64> =
            (0..2).map(|i| (0.1 * g[i]) / ((0.001 * g[i] * g[i]).sqrt() + 1e-6) + 0.01 * w0[i]).collect();
        let s_norm = (step[0] * step[0] + step[1] * step[1]).sqrt();
        let trust = 5.0 / s_norm;
        let want: Vec<f64> = (0..2).map(|i| w0[i] - 0.1 * trust * step[i]).collect();
        let got: Vec<f64> = map.data().lock().unwrap()["w"].as_tensor().to_vec1().unwrap();
        for i in 0..2 {
            assert!((got[i] - want[i]).abs() < 1e-12, "{got:?} vs {want:?}");
        }
        assert!((want[0] - 2.6469).abs() < 1e-3, "the hand value itself: {want:?}");
        assert_eq!(opt.steps, 1);
    }

    #[test]
    fn frozen_variables_do_not_move_and_a_quadratic_is_minimised() {
        let dev = Device::Cpu;
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F32, &dev);
        let a = vb.get_with_hints(4, "a", candle_nn::Init::Const(1.0)).unwrap();
        let b = vb.get_with_hints(4, "frozen.b", candle_nn::Init::Const(1.0)).unwrap();
        let mut opt =
            Lamb::new(&map, LambConfig { lr: 0.05, ..LambConfig::default() }, &|n| !n.starts_with("frozen.")).unwrap();
        assert_eq!(opt.trainable(), 4);
        let target = Tensor::new(&[0.5f32, -0.5, 2.0, 0.0], &dev).unwrap();
        let loss_of =
            |a: &Tensor, b: &Tensor| (a - &target).unwrap().sqr().unwrap().sum_all().unwrap() + b.sum_all().unwrap();
        let first: f32 = (a.clone() - &target).unwrap().sqr().unwrap().sum_all().unwrap().to_scalar().unwrap();
        for _ in 0..400 {
            let a = map.data().lock().unwrap()["a"].as_tensor().clone();
            let loss = loss_of(&a, &b).unwrap();
            opt.backward_step(&loss).unwrap();
        }
        let a = map.data().lock().unwrap()["a"].as_tensor().clone();
        let last: f32 = (a - &target).unwrap().sqr().unwrap().sum_all().unwrap().to_scalar().unwrap();
        assert!(last < first * 0.01, "{first} -> {last}");
        let b_now: Vec<f32> = map.data().lock().unwrap()["frozen.b"].as_tensor().to_vec1().unwrap();
        assert_eq!(b_now, vec![1.0; 4]);
    }

    #[test]
    fn clipping_scales_the_gradient_to_the_bound() {
        let dev = Device::Cpu;
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F64, &dev);
        vb.get_with_hints(2, "w", candle_nn::Init::Const(0.0)).unwrap();
        map.data().lock().unwrap()["w"].set(&Tensor::new(&[3.0f64, -4.0], &dev).unwrap()).unwrap();
        let mut opt =
            Lamb::new(&map, LambConfig { lr: 0.1, weight_decay: 0.0, ..LambConfig::default() }, &|_| true).unwrap();
        // grad = 2w = (6, -8), norm 10; clipped to 1 -> (0.6, -0.8): the first moment is 0.1 of that
        let loss = map.data().lock().unwrap()["w"].as_tensor().sqr().unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let norm = opt.step(&grads, 0.1, 1.0).unwrap();
        assert!((norm - 10.0).abs() < 1e-9);
        let m: Vec<f64> = opt.params[0].2.to_vec1().unwrap();
        assert!((m[0] - 0.06).abs() < 1e-6 && (m[1] + 0.08).abs() < 1e-6, "{m:?}");
    }
}
