//! LAMB as PerAct uses it (`helpers/optim/lamb.py`, after cybertronai's pytorch-lamb): Adam
//! moments without bias correction, weight decay added to the Adam step, and a trust ratio
//! `clamp(|w|, 0, 10) / |step|` (1 when either norm is 0). PerAct: lr 5e-4, betas (0.9, 0.999),
//! eps 1e-6, weight decay 1e-6. candle-nn has no LAMB, and its AdamW hides its moments, which a
//! checkpoint must hold: here they are public, in variable-name order.

use crate::model::fused::Real;
use candle_core::backprop::GradStore;
use candle_core::{DType, Result, Tensor, Var};
use candle_nn::VarMap;
use rayon::prelude::*;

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
            sq += match g.dtype() {
                DType::F64 => sum_sq(&g.flatten_all()?.to_vec1::<f64>()?),
                _ => sum_sq(&g.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?),
            };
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
    ///
    /// Each variable's update is one pass over host slices ([`lamb_update`]) instead of a dozen
    /// candle ops, each with its own allocation and pass over memory (it was 7% of a step).
    pub fn step_with(&mut self, grads: &[Option<Tensor>], lr: f64, clip: f64) -> Result<f64> {
        if grads.len() != self.params.len() {
            candle_core::bail!("{} gradients for {} parameters", grads.len(), self.params.len());
        }
        let norm = Self::grad_norm(grads)?;
        let scale = if clip > 0.0 && norm > clip { clip / (norm + 1e-6) } else { 1.0 };
        let c = self.cfg;
        // variables are independent: split over rayon's threads (each update's bits do not depend
        // on which thread runs it)
        self.params.par_iter_mut().zip(grads.par_iter()).try_for_each(|((name, var, m, v), g)| -> Result<()> {
            let Some(g) = g else { return Ok(()) };
            let w = var.as_tensor();
            if g.shape() != w.shape() {
                candle_core::bail!("{name}: gradient of shape {:?} for a variable of {:?}", g.shape(), w.shape());
            }
            let (new_w, new_m, new_v) = match w.dtype() {
                DType::F32 => update_tensors::<f32>(w, g, m, v, scale, &c, lr)?,
                DType::F64 => update_tensors::<f64>(w, g, m, v, scale, &c, lr)?,
                dt => candle_core::bail!("{name}: LAMB on {dt:?}"),
            };
            *m = new_m;
            *v = new_v;
            var.set(&new_w)
        })?;
        self.steps += 1;
        Ok(norm)
    }
}

fn sum_sq<T: Real>(x: &[T]) -> f64 {
    x.iter().map(|&a| <T as candle_core::WithDType>::to_f64(a).powi(2)).sum()
}

fn update_tensors<T: Real>(
    w: &Tensor,
    g: &Tensor,
    m: &Tensor,
    v: &Tensor,
    scale: f64,
    c: &LambConfig,
    lr: f64,
) -> Result<(Tensor, Tensor, Tensor)> {
    let host = |t: &Tensor| -> Result<Vec<T>> { t.flatten_all()?.to_dtype(T::DTYPE)?.to_vec1::<T>() };
    let (wv, gv) = (host(w)?, host(g)?);
    let (mut mv, mut vv) = (host(m)?, host(v)?);
    let out = lamb_update(&wv, &gv, &mut mv, &mut vv, scale, c, lr);
    let shape = w.shape().clone();
    let dev = w.device();
    Ok((
        Tensor::from_vec(out, shape.clone(), dev)?,
        Tensor::from_vec(mv, shape.clone(), dev)?,
        Tensor::from_vec(vv, shape, dev)?,
    ))
}

struct Consts<T> {
    b1: T,
    b2: T,
    one_b1: T,
    one_b2: T,
    eps: T,
    wd: T,
    sc: T,
}

impl<T: Real> Consts<T> {
    /// One element: the moments in place, and the step.
    #[inline(always)]
    fn lane(&self, w: T, g: T, m: &mut T, v: &mut T) -> T {
        let g = g * self.sc;
        *m = *m * self.b1 + g * self.one_b1;
        *v = *v * self.b2 + g * g * self.one_b2;
        *m / (v.sqrt() + self.eps) + w * self.wd
    }
}

/// One LAMB update of a variable `w` with gradient `g` (scaled by `scale`, the clipping factor)
/// and moments `m`, `v` (updated in place): `m = b1 m + (1 - b1) g`, `v = b2 v + (1 - b2) g^2`,
/// `step = m / (sqrt(v) + eps) + wd w`, and the new `w - lr trust step` with
/// `trust = clamp(|w|, 0, 10) / |step|` (1 when either norm is 0). Arithmetic in the variable's
/// dtype, 8 lanes at a time (the squared norms in 8 partial sums of a fixed order, so the bits
/// are fixed), compiled for AVX2 where the CPU has it.
pub fn lamb_update<T: Real>(w: &[T], g: &[T], m: &mut [T], v: &mut [T], scale: f64, c: &LambConfig, lr: f64) -> Vec<T> {
    let t = |x: f64| <T as candle_core::WithDType>::from_f64(x);
    let (b1, b2, eps, wd, sc) = (t(c.beta1), t(c.beta2), t(c.eps), t(c.weight_decay), t(scale));
    let (one_b1, one_b2) = (t(1.0 - c.beta1), t(1.0 - c.beta2));
    let n = w.len();
    let mut step = vec![T::zero(); n];
    let k = Consts { b1, b2, one_b1, one_b2, eps, wd, sc };
    let (w_sq, s_sq) = crate::model::fused::best(|| {
        let mut wacc = [T::zero(); 8];
        let mut sacc = [T::zero(); 8];
        let full = n / 8 * 8;
        let (wh, wt) = w.split_at(full);
        let (gh, gt) = g.split_at(full);
        let (mh, mt) = m.split_at_mut(full);
        let (vh, vt) = v.split_at_mut(full);
        let (sh, st) = step.split_at_mut(full);
        for ((((wc, gc), mc), vc), scn) in wh
            .chunks_exact(8)
            .zip(gh.chunks_exact(8))
            .zip(mh.chunks_exact_mut(8))
            .zip(vh.chunks_exact_mut(8))
            .zip(sh.chunks_exact_mut(8))
        {
            for l in 0..8 {
                let s = k.lane(wc[l], gc[l], &mut mc[l], &mut vc[l]);
                scn[l] = s;
                wacc[l] = wacc[l] + wc[l] * wc[l];
                sacc[l] = sacc[l] + s * s;
            }
        }
        for i in 0..wt.len() {
            let s = k.lane(wt[i], gt[i], &mut mt[i], &mut vt[i]);
            st[i] = s;
            wacc[0] = wacc[0] + wt[i] * wt[i];
            sacc[0] = sacc[0] + s * s;
        }
        let total = |a: [T; 8]| ((a[0] + a[4]) + (a[1] + a[5])) + ((a[2] + a[6]) + (a[3] + a[7]));
        (<T as candle_core::WithDType>::to_f64(total(wacc)), <T as candle_core::WithDType>::to_f64(total(sacc)))
    });
    let (w_norm, s_norm) = (w_sq.sqrt().clamp(0.0, 10.0), s_sq.sqrt());
    let trust = if w_norm == 0.0 || s_norm == 0.0 { 1.0 } else { w_norm / s_norm };
    let k = t(lr * trust);
    crate::model::fused::best(|| {
        for (s, &wi) in step.iter_mut().zip(w) {
            *s = wi - *s * k;
        }
    });
    step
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
