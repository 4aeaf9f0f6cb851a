//! LAMB as PerAct uses it (`helpers/optim/lamb.py`, after cybertronai's pytorch-lamb): Adam
//! moments without bias correction, weight decay added to the Adam step, and a trust ratio
//! `clamp(|w|, 0, 10) / |step|` (1 when either norm is 0). PerAct: lr 5e-4, betas (0.9, 0.999),
//! eps 1e-6, weight decay 1e-6. candle-nn has no LAMB, and its AdamW hides its moments, which a
//! checkpoint must hold: here they are public, in variable-name order.

use candle_core::backprop::GradStore;
use candle_core::{DType, Result, Tensor, Var};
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
    /// Workers of the f32 update (variables are independent, so any count gives the same bits).
    pub threads: usize,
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
        Ok(Lamb { cfg, params, steps: 0, threads: 1 })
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
    /// f32 variables with contiguous f32 gradients take one fused pass per variable on
    /// `threads` workers ([`Lamb::step_fused`]); anything else takes the candle-op version
    /// ([`Lamb::step_ops`]). The two give the same bits (tested).
    pub fn step_with(&mut self, grads: &[Option<Tensor>], lr: f64, clip: f64) -> Result<f64> {
        if grads.len() != self.params.len() {
            candle_core::bail!("{} gradients for {} parameters", grads.len(), self.params.len());
        }
        let fused = self.params.iter().zip(grads).all(|((_, var, m, v), g)| {
            let f32_contig = |t: &Tensor| t.dtype() == DType::F32 && t.is_contiguous();
            f32_contig(var.as_tensor())
                && f32_contig(m)
                && f32_contig(v)
                && g.as_ref().is_none_or(|g| f32_contig(g) && g.shape() == var.as_tensor().shape())
        });
        if fused {
            self.step_fused(grads, lr, clip)
        } else {
            self.step_ops(grads, lr, clip)
        }
    }

    /// The update as a dozen candle ops per variable (any dtype): the reference of the fused pass.
    pub fn step_ops(&mut self, grads: &[Option<Tensor>], lr: f64, clip: f64) -> Result<f64> {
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

    /// [`Lamb::step_ops`] for f32 in one pass over each variable's moments and one over its
    /// weights, reading every tensor in place, variables side by side on `threads` workers. Every
    /// operation is the one candle's ops do, in their order and rounding: a scalar multiply is
    /// candle's affine `x * a + 0`, no FMA, and the norms' sums follow candle's `sum_all` on
    /// this machine (four 8-lane accumulators, their pairwise reduction, the tail in order). The
    /// candle-op version was a third of a 2-worker training step (33 ms at 1.5 M parameters).
    fn step_fused(&mut self, grads: &[Option<Tensor>], lr: f64, clip: f64) -> Result<f64> {
        // the global norm: per-variable f32 sums of squares, added in f64 in order
        let sq = crate::util::parallel_map(grads.len(), self.threads, &|i| -> Result<f64> {
            match &grads[i] {
                None => Ok(0.0),
                Some(g) => with_f32(g, |x| Ok(candle_sum_sq(x) as f64)),
            }
        });
        let mut total = 0f64;
        for s in sq {
            total += s?;
        }
        let norm = total.sqrt();
        let scale = if clip > 0.0 && norm > clip { clip / (norm + 1e-6) } else { 1.0 };
        let c = self.cfg;
        let k = Consts {
            scale: (scale != 1.0).then_some(scale as f32),
            b1: c.beta1 as f32,
            ob1: (1.0 - c.beta1) as f32,
            b2: c.beta2 as f32,
            ob2: (1.0 - c.beta2) as f32,
            eps: c.eps as f32,
            wd: (c.weight_decay != 0.0).then_some(c.weight_decay as f32),
        };
        let params = &self.params;
        let updated = crate::util::parallel_map(params.len(), self.threads, &|i| -> Result<Option<[Vec<f32>; 3]>> {
            let (_, var, m, v) = &params[i];
            let Some(g) = &grads[i] else { return Ok(None) };
            with_f32(g, |g| {
                with_f32(m, |m| {
                    with_f32(v, |v| with_f32(var.as_tensor(), |w| Ok(Some(lamb_update(&k, g, m, v, w, lr)))))
                })
            })
        });
        for ((_, var, m, v), u) in self.params.iter_mut().zip(updated) {
            let Some([m2, v2, w2]) = u? else { continue };
            let shape = var.as_tensor().shape().clone();
            let dev = var.as_tensor().device().clone();
            *m = Tensor::from_vec(m2, shape.clone(), &dev)?;
            *v = Tensor::from_vec(v2, shape.clone(), &dev)?;
            var.set(&Tensor::from_vec(w2, shape, &dev)?)?;
        }
        self.steps += 1;
        Ok(norm)
    }
}

/// The scalars of one fused LAMB step, as f32 the way candle's affine casts them.
struct Consts {
    scale: Option<f32>,
    b1: f32,
    ob1: f32,
    b2: f32,
    ob2: f32,
    eps: f32,
    wd: Option<f32>,
}

/// Read a contiguous f32 tensor's values in place.
fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let (st, layout) = t.storage_and_layout();
    let cpu = crate::model::fused::cpu(&st, "lamb")?;
    let (a, b) = layout.contiguous_offsets().ok_or_else(|| candle_core::Error::Msg("lamb: a strided tensor".into()))?;
    f(&cpu.as_slice::<f32>()?[a..b])
}

#[inline(always)]
/// candle's f32 `sum_all` of `x * x` with AVX2 (`cpu::avx::vec_sum` over the squares): four
/// 8-lane accumulators over blocks of 32, reduced (0 + 1, 2 + 3, then the two, then the two
/// 128-bit halves, then two horizontal adds), then the tail added in order.
fn candle_sum_sq(x: &[f32]) -> f32 {
    // without AVX2 candle sums in order (`cpu::scalar_vec_sum`)
    #[cfg(target_arch = "x86_64")]
    let blocked = std::arch::is_x86_feature_detected!("avx2");
    #[cfg(not(target_arch = "x86_64"))]
    let blocked = false;
    if !blocked {
        return x.iter().fold(0f32, |s, &v| s + v * v);
    }
    let np = x.len() & !31;
    let mut acc = [[0f32; 8]; 4];
    for blk in x[..np].chunks_exact(32) {
        for (j, a) in acc.iter_mut().enumerate() {
            for (l, s) in a.iter_mut().enumerate() {
                let v = blk[j * 8 + l];
                *s += v * v;
            }
        }
    }
    let mut r = [0f32; 8];
    for l in 0..8 {
        r[l] = (acc[0][l] + acc[1][l]) + (acc[2][l] + acc[3][l]);
    }
    let t0 = [r[0] + r[4], r[1] + r[5], r[2] + r[6], r[3] + r[7]];
    let mut s = (t0[0] + t0[1]) + (t0[2] + t0[3]);
    for &v in &x[np..] {
        s += v * v;
    }
    s
}

/// One variable's update: the new first and second moments and weights.
fn lamb_update(k: &Consts, g: &[f32], m: &[f32], v: &[f32], w: &[f32], lr: f64) -> [Vec<f32>; 3] {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked above)
        return unsafe { lamb_update_avx2(k, g, m, v, w, lr) };
    }
    lamb_update_rows(k, g, m, v, w, lr)
}

/// [`lamb_update_rows`] compiled for AVX2 so that its loops run 8 wide (the same IEEE
/// operations, so the same bits: no FMA is enabled).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn lamb_update_avx2(k: &Consts, g: &[f32], m: &[f32], v: &[f32], w: &[f32], lr: f64) -> [Vec<f32>; 3] {
    lamb_update_rows(k, g, m, v, w, lr)
}

#[inline(always)]
fn lamb_update_rows(k: &Consts, g: &[f32], m: &[f32], v: &[f32], w: &[f32], lr: f64) -> [Vec<f32>; 3] {
    let gs: Vec<f32>;
    let g = match k.scale {
        Some(s) => {
            gs = g.iter().map(|&x| x * s + 0.0).collect();
            &gs[..]
        }
        None => g,
    };
    let m2: Vec<f32> = m.iter().zip(g).map(|(&mi, &gi)| (mi * k.b1 + 0.0) + (gi * k.ob1 + 0.0)).collect();
    let v2: Vec<f32> = v.iter().zip(g).map(|(&vi, &gi)| (vi * k.b2 + 0.0) + ((gi * gi) * k.ob2 + 0.0)).collect();
    let st: Vec<f32> = match k.wd {
        Some(wd) => m2
            .iter()
            .zip(&v2)
            .zip(w)
            .map(|((&mi, &vi), &wi)| mi / (vi.sqrt() * 1.0 + k.eps) + (wi * wd + 0.0))
            .collect(),
        None => m2.iter().zip(&v2).map(|(&mi, &vi)| mi / (vi.sqrt() * 1.0 + k.eps)).collect(),
    };
    let w_norm = (candle_sum_sq(w).sqrt() as f64).clamp(0.0, 10.0);
    let s_norm = candle_sum_sq(&st).sqrt() as f64;
    let trust = if w_norm == 0.0 || s_norm == 0.0 { 1.0 } else { w_norm / s_norm };
    let a = (lr * trust) as f32;
    let w2 = w.iter().zip(&st).map(|(&wi, &si)| wi - (si * a + 0.0)).collect();
    [m2, v2, w2]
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

    /// The fused f32 update (one and two workers) gives the candle-op version's bits: moments,
    /// weights and the returned norm, over steps with and without clipping, weight decay on and
    /// off, sizes that are and are not multiples of the 32-float blocks of the sums, and a
    /// variable without a gradient.
    #[test]
    fn the_fused_update_gives_the_candle_ops_bits() {
        let dev = Device::Cpu;
        let make = || {
            let map = VarMap::new();
            let vb = VarBuilder::from_varmap(&map, DType::F32, &dev);
            for (name, n) in [("a", 1000usize), ("b", 37), ("c", 64), ("d", 5)] {
                vb.get_with_hints(n, name, candle_nn::Init::Const(0.0)).unwrap();
                let vals: Vec<f32> = (0..n).map(|i| ((i * 7 + name.len()) as f32 * 0.37).sin()).collect();
                map.data().lock().unwrap()[name].set(&Tensor::new(vals, &dev).unwrap()).unwrap();
            }
            map
        };
        for wd in [1e-6, 0.0] {
            let (ma, mb) = (make(), make());
            let cfg = LambConfig { weight_decay: wd, ..LambConfig::default() };
            let mut ops = Lamb::new(&ma, cfg, &|_| true).unwrap();
            let mut fused = Lamb::new(&mb, cfg, &|_| true).unwrap();
            for step in 0..6 {
                fused.threads = 1 + step % 2;
                let grads: Vec<Option<Tensor>> = ops
                    .params
                    .iter()
                    .enumerate()
                    .map(|(i, (_, v, _, _))| {
                        (i != 3 || step % 3 != 0).then(|| {
                            let n = v.as_tensor().elem_count();
                            let g: Vec<f32> = (0..n)
                                .map(|j| ((j * 13 + i * 5 + step) as f32 * 0.11).cos() * (1.0 + step as f32))
                                .collect();
                            Tensor::new(g, &dev).unwrap()
                        })
                    })
                    .collect();
                // clipping on odd steps (a norm of tens against a bound of 1), off on even ones
                let clip = if step % 2 == 1 { 1.0 } else { 0.0 };
                let n1 = ops.step_ops(&grads, 1e-3 * (step + 1) as f64, clip).unwrap();
                let n2 = fused.step_with(&grads, 1e-3 * (step + 1) as f64, clip).unwrap();
                assert_eq!(n1.to_bits(), n2.to_bits(), "norm at step {step}");
                for ((name, v1, m1, s1), (_, v2, m2, s2)) in ops.params.iter().zip(&fused.params) {
                    let bits = |t: &Tensor| -> Vec<u32> {
                        t.to_vec1::<f32>().unwrap().into_iter().map(f32::to_bits).collect()
                    };
                    assert_eq!(bits(v1.as_tensor()), bits(v2.as_tensor()), "{name} weights, step {step}, wd {wd}");
                    assert_eq!(bits(m1), bits(m2), "{name} first moment, step {step}");
                    assert_eq!(bits(s1), bits(s2), "{name} second moment, step {step}");
                }
            }
        }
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
