//! LAMB as PerAct uses it (`helpers/optim/lamb.py`, after cybertronai's pytorch-lamb): Adam
//! moments without bias correction, weight decay added to the Adam step, and a trust ratio
//! `clamp(|w|, 0, 10) / |step|` (1 when either norm is 0). PerAct: lr 5e-4, betas (0.9, 0.999),
//! eps 1e-6, weight decay 1e-6. The adapters' low-rank factors (not PerAct's) take Adam's step
//! instead ([`layer_adapted`]). candle-nn has no LAMB, and its AdamW hides its moments, which a
//! checkpoint must hold: here they are public, in variable-name order.

use candle_core::backprop::GradStore;
use candle_core::{DType, Result, Tensor, TensorId, Var};
use candle_nn::VarMap;
use std::collections::HashSet;

/// Does variable `name` take LAMB's layer adaptation (the trust ratio)? Every variable of PerAct's
/// model does; the low-rank factors of SEP's and C-LoRA's adapters do not, and take Adam's step
/// (trust 1). A factor that starts at zero (`B`) gets trust 1 at its first step only, while the
/// warm-up's learning rate is a thousandth of the peak, and from then the ratio `|B| / |step|`
/// limits each step to `lr |B|`: `B` grows by a factor `(1 + lr)` a step and stays near zero
/// (docs/training.md "LAMB and the adapters" has the measurement). LAMB implementations commonly
/// leave biases and norms out of the adaptation the same way (`exclude_from_layer_adaptation`).
pub fn layer_adapted(name: &str) -> bool {
    !(name.starts_with("sep.lora.") || crate::model::clora::trains(name))
}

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
    /// The map's variables left out (frozen), by id.
    frozen: HashSet<TensorId>,
}

impl Lamb {
    /// Optimise the variables of `map` whose names pass `trainable` (frozen parts are left out).
    pub fn new(map: &VarMap, cfg: LambConfig, trainable: &dyn Fn(&str) -> bool) -> Result<Lamb> {
        let frozen = {
            let data = map.data().lock().map_err(|_| candle_core::Error::Msg("variable map poisoned".into()))?;
            data.values().map(|v| v.as_tensor().id()).collect()
        };
        let mut opt = Lamb { cfg, params: Vec::new(), steps: 0, threads: 1, frozen };
        opt.extend(map, trainable)?;
        Ok(opt)
    }

    /// Start optimising the variables of `map` that pass `add` and are not held yet (zero
    /// moments), e.g. the slots SEP opens in the middle of a stage. Returns how many were added.
    pub fn extend(&mut self, map: &VarMap, add: &dyn Fn(&str) -> bool) -> Result<usize> {
        let data = map.data().lock().map_err(|_| candle_core::Error::Msg("variable map poisoned".into()))?;
        let mut added = 0;
        for (name, var) in data.iter().filter(|(n, _)| add(n)) {
            // held exactly when not frozen
            if !self.frozen.remove(&var.as_tensor().id()) {
                continue;
            }
            // two tensors, not two handles of one: the fused step writes each in place
            let (m, v) = (var.as_tensor().zeros_like()?, var.as_tensor().zeros_like()?);
            self.params.push((name.clone(), var.clone(), m, v));
            added += 1;
        }
        self.params.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(added)
    }

    /// The ids of the variables of the map this optimiser was made from that it does not hold
    /// (the stage's frozen parameters), for [`candle_core::Tensor::backward_with_frozen`]:
    /// backward then computes no weight gradient that would be thrown away.
    pub fn frozen_ids(&self) -> &HashSet<TensorId> {
        &self.frozen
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
            // the fused pass reads CPU memory; on a GPU the candle-op version runs on the device
            let f32_contig = |t: &Tensor| t.dtype() == DType::F32 && t.is_contiguous() && t.device().is_cpu();
            f32_contig(var.as_tensor())
                && f32_contig(m)
                && f32_contig(v)
                && g.as_ref().is_none_or(|g| f32_contig(g) && g.shape() == var.as_tensor().shape())
        });
        let on_cpu = self.params.iter().all(|(_, var, _, _)| var.as_tensor().device().is_cpu());
        if fused {
            self.step_fused(grads, lr, clip)
        } else if on_cpu {
            self.step_ops(grads, lr, clip)
        } else {
            self.step_device(grads, lr, clip)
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
        for ((name, var, m, v), g) in self.params.iter_mut().zip(grads) {
            let Some(g) = g else { continue };
            let adapt = layer_adapted(name);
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
            let trust = if !adapt || w_norm == 0.0 || s_norm == 0.0 { 1.0 } else { w_norm / s_norm };
            var.set(&(w - (step * (lr * trust))?)?)?;
        }
        self.steps += 1;
        Ok(norm)
    }

    /// [`Lamb::step_ops`] for f32 in two passes over each variable (moments and norms, then
    /// weights: [`lamb_update_rows`]), reading and writing every tensor in place, variables side
    /// by side on `threads` workers. Every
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
        // each variable's moments and weights are updated in place (no allocation, no copy back),
        // so none of them may share memory with another or with the gradient (the in-place
        // writes would alias, and their storage locks deadlock): copy any that do
        let mut grads_own: Vec<Option<Tensor>> = grads.to_vec();
        for ((_, var, m, v), g) in self.params.iter_mut().zip(grads_own.iter_mut()) {
            let w = var.as_tensor();
            if overlaps(m, w)? {
                *m = m.copy()?;
            }
            if overlaps(v, w)? || overlaps(v, m)? {
                *v = v.copy()?;
            }
            if let Some(gt) = g {
                if overlaps(gt, w)? || overlaps(gt, m)? || overlaps(gt, v)? {
                    *g = Some(gt.copy()?);
                }
            }
        }
        let grads = &grads_own[..];
        let params = &self.params;
        let done = crate::util::parallel_map(params.len(), self.threads, &|i| -> Result<()> {
            let (name, var, m, v) = &params[i];
            let adapt = layer_adapted(name);
            let Some(g) = &grads[i] else { return Ok(()) };
            with_f32(g, |g| {
                with_f32_mut(m, |m| {
                    with_f32_mut(v, |v| with_f32_mut(var.as_tensor(), |w| lamb_update(&k, g, m, v, w, lr, adapt)))
                })
            })
        });
        for d in done {
            d?;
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
    let cpu = crate::kernels::cpu(&st, "lamb")?;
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
fn lamb_update(k: &Consts, g: &[f32], m: &mut [f32], v: &mut [f32], w: &mut [f32], lr: f64, adapt: bool) -> Result<()> {
    if m.len() != g.len() || v.len() != g.len() || w.len() != g.len() {
        candle_core::bail!("lamb: {} gradient values for {} weights", g.len(), w.len());
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked above)
        unsafe { lamb_update_avx2(k, g, m, v, w, lr, adapt) };
        return Ok(());
    }
    lamb_update_rows(k, g, m, v, w, lr, adapt, false);
    Ok(())
}

/// [`lamb_update_rows`] compiled for AVX2 so that its loops run 8 wide (the same IEEE
/// operations, so the same bits: no FMA is enabled), with candle's AVX2 summation order.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn lamb_update_avx2(k: &Consts, g: &[f32], m: &mut [f32], v: &mut [f32], w: &mut [f32], lr: f64, adapt: bool) {
    lamb_update_rows(k, g, m, v, w, lr, adapt, true)
}

/// One variable's update in place, in two passes: the first writes the moments and sums the
/// squares of the weights and of the step (in candle's `sum_all` order: [`candle_sum_sq`]), the
/// second recomputes the step from the new moments (the same operations, so the same values)
/// and writes the weights. Every operation is the candle-op version's ([`Lamb::step_ops`]):
/// `x * a + 0` for its scalar multiplies, no FMA.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn lamb_update_rows(
    k: &Consts,
    g: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    w: &mut [f32],
    lr: f64,
    adapt: bool,
    blocked: bool,
) {
    let step = |mi: f32, vi: f32, wi: f32| -> f32 {
        let s = mi / (vi.sqrt() * 1.0 + k.eps);
        match k.wd {
            Some(wd) => s + (wi * wd + 0.0),
            None => s,
        }
    };
    // one element's new moments, written in place and returned
    let moments = |gi: f32, m: &mut f32, v: &mut f32| -> (f32, f32) {
        let gi = match k.scale {
            Some(s) => gi * s + 0.0,
            None => gi,
        };
        *m = (*m * k.b1 + 0.0) + (gi * k.ob1 + 0.0);
        *v = (*v * k.b2 + 0.0) + ((gi * gi) * k.ob2 + 0.0);
        (*m, *v)
    };
    let n = g.len();
    let (w_sq, s_sq) = if blocked {
        // candle's AVX2 `vec_sum`: 32 lanes over whole blocks of 32, reduced, then the tail in order
        let np = n & !31;
        let (mut aw, mut as_) = ([0f32; 32], [0f32; 32]);
        // over chunks of 32, so that no lane is bounds-checked and the block vectorises (indexing
        // the slices by element kept part of it scalar, `perf annotate`); the same operations per element
        let (gc, mc, vc, wc) = (
            g[..np].chunks_exact(32),
            m[..np].chunks_exact_mut(32),
            v[..np].chunks_exact_mut(32),
            w[..np].chunks_exact(32),
        );
        for (((gb, mb), vb), wb) in gc.zip(mc).zip(vc).zip(wc) {
            for j in 0..32 {
                let (mi, vi) = moments(gb[j], &mut mb[j], &mut vb[j]);
                let si = step(mi, vi, wb[j]);
                aw[j] += wb[j] * wb[j];
                as_[j] += si * si;
            }
        }
        let reduce = |a: &[f32; 32]| -> f32 {
            let mut r = [0f32; 8];
            for l in 0..8 {
                r[l] = (a[l] + a[8 + l]) + (a[16 + l] + a[24 + l]);
            }
            let t0 = [r[0] + r[4], r[1] + r[5], r[2] + r[6], r[3] + r[7]];
            (t0[0] + t0[1]) + (t0[2] + t0[3])
        };
        let (mut sw, mut ss) = (reduce(&aw), reduce(&as_));
        for i in np..n {
            let (mi, vi) = moments(g[i], &mut m[i], &mut v[i]);
            let si = step(mi, vi, w[i]);
            sw += w[i] * w[i];
            ss += si * si;
        }
        (sw, ss)
    } else {
        // candle's scalar `vec_sum`: in order
        let (mut sw, mut ss) = (0f32, 0f32);
        for i in 0..n {
            let (mi, vi) = moments(g[i], &mut m[i], &mut v[i]);
            let si = step(mi, vi, w[i]);
            sw += w[i] * w[i];
            ss += si * si;
        }
        (sw, ss)
    };
    let w_norm = (w_sq.sqrt() as f64).clamp(0.0, 10.0);
    let s_norm = s_sq.sqrt() as f64;
    let trust = if !adapt || w_norm == 0.0 || s_norm == 0.0 { 1.0 } else { w_norm / s_norm };
    let a = (lr * trust) as f32;
    for ((wi, &mi), &vi) in w.iter_mut().zip(&m[..n]).zip(&v[..n]) {
        let si = step(mi, vi, *wi);
        *wi -= si * a + 0.0;
    }
}

/// Whether two contiguous f32 tensors' values share memory.
fn overlaps(a: &Tensor, b: &Tensor) -> Result<bool> {
    let span = |t: &Tensor| with_f32(t, |x| Ok(x.as_ptr_range()));
    let (ra, rb) = (span(a)?, span(b)?);
    Ok(!ra.is_empty() && !rb.is_empty() && ra.start < rb.end && rb.start < ra.end)
}

/// Run `f` on a contiguous f32 tensor's values, writable in place (through candle's in-place op,
/// which takes the storage's write lock). The optimiser's moments are its own tensors; a
/// variable's values are what `Var::set` would overwrite.
fn with_f32_mut<R>(t: &Tensor, f: impl FnOnce(&mut [f32]) -> Result<R>) -> Result<R> {
    struct InPlace<F>(std::cell::RefCell<Option<F>>);
    impl<F: FnOnce(&mut [f32]) -> Result<()>> candle_core::InplaceOp1 for InPlace<F> {
        fn name(&self) -> &'static str {
            "nbagent-lamb-in-place"
        }
        fn cpu_fwd(&self, s: &mut candle_core::CpuStorage, l: &candle_core::Layout) -> Result<()> {
            let f = self
                .0
                .borrow_mut()
                .take()
                .ok_or_else(|| candle_core::Error::Msg("lamb: in-place op run twice".into()))?;
            let (a, b) =
                l.contiguous_offsets().ok_or_else(|| candle_core::Error::Msg("lamb: a strided tensor".into()))?;
            match s {
                candle_core::CpuStorage::F32(x) => f(&mut x[a..b]),
                _ => candle_core::bail!("lamb: in place on a tensor that is not f32"),
            }
        }
    }
    let mut out = None;
    {
        let op = InPlace(std::cell::RefCell::new(Some(|x: &mut [f32]| {
            out = Some(f(x)?);
            Ok(())
        })));
        t.inplace_op1(&op)?;
    }
    out.ok_or_else(|| candle_core::Error::Msg("lamb: the in-place op did not run".into()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarBuilder;

    #[test]
    fn extend_trains_a_variable_that_was_frozen() {
        let dev = Device::Cpu;
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F32, &dev);
        let a = vb.get_with_hints(2, "a", candle_nn::Init::Const(1.0)).unwrap();
        let b = vb.get_with_hints(2, "b", candle_nn::Init::Const(1.0)).unwrap();
        let mut opt = Lamb::new(&map, LambConfig::default(), &|n| n == "a").unwrap();
        assert_eq!((opt.params.len(), opt.frozen_ids().len()), (1, 1));
        assert!(opt.frozen_ids().contains(&b.id()));
        assert_eq!(opt.extend(&map, &|n| n == "b").unwrap(), 1);
        assert_eq!(opt.extend(&map, &|n| n == "b").unwrap(), 0, "already held");
        assert!(opt.frozen_ids().is_empty());
        assert_eq!(opt.params.iter().map(|p| p.0.as_str()).collect::<Vec<_>>(), ["a", "b"]);
        let loss = (a.sum_all().unwrap() + b.sqr().unwrap().sum_all().unwrap()).unwrap();
        let before: Vec<f32> = b.to_vec1().unwrap();
        opt.backward_step(&loss).unwrap();
        let after: Vec<f32> = map.data().lock().unwrap()["b"].as_tensor().to_vec1().unwrap();
        assert!(after.iter().zip(&before).all(|(x, y)| x < y), "{before:?} -> {after:?}");
    }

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

    /// An adapter's low-rank factor takes Adam's step (trust 1) in both implementations, where a
    /// variable of PerAct's model takes the trust ratio: the same gradient, the same small weight,
    /// steps of `lr * adam` against `lr * |w| / |step| * step`.
    #[test]
    fn adapter_factors_take_adams_step() {
        assert!(!layer_adapted("sep.lora.self_attn0.to_q.3.b") && !layer_adapted("clora.decoder.to_out.a"));
        assert!(layer_adapted("sep.latents.3") && layer_adapted("clora.decoder.to_out.anchor"));
        assert!(layer_adapted("self_attn0.attn.to_q.weight"));
        for fused in [false, true] {
            let dev = Device::Cpu;
            let map = VarMap::new();
            let vb = VarBuilder::from_varmap(&map, DType::F32, &dev);
            for n in ["sep.lora.x.0.b", "w"] {
                vb.get_with_hints(2, n, candle_nn::Init::Const(0.0)).unwrap();
                map.data().lock().unwrap()[n].set(&Tensor::new(&[3e-4f32, -4e-4], &dev).unwrap()).unwrap();
            }
            let cfg = LambConfig { lr: 0.1, weight_decay: 0.0, ..LambConfig::default() };
            let mut opt = Lamb::new(&map, cfg, &|_| true).unwrap();
            let g = Tensor::new(&[1.0f32, -1.0], &dev).unwrap();
            let grads = vec![Some(g.clone()), Some(g)];
            if fused {
                opt.step_with(&grads, 0.1, 0.0).unwrap();
            } else {
                opt.step_ops(&grads, 0.1, 0.0).unwrap();
            }
            let got = |n: &str| -> Vec<f32> { map.data().lock().unwrap()[n].as_tensor().to_vec1().unwrap() };
            // adam = 0.1 g / (sqrt(0.001 g^2) + 1e-6) = +-3.16217; |w| = 5e-4, |step| = 4.47196
            let adam = 0.1f64 / (0.001f64.sqrt() + 1e-6);
            let (lora, w) = (got("sep.lora.x.0.b"), got("w"));
            assert!((lora[0] as f64 - (3e-4 - 0.1 * adam)).abs() < 1e-6, "fused {fused}: {lora:?}");
            let trust = 5e-4 / (2.0f64.sqrt() * adam);
            assert!((w[0] as f64 - (3e-4 - 0.1 * trust * adam)).abs() < 1e-8, "fused {fused}: {w:?}");
        }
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

    /// Backward with the optimiser's frozen variables (`frozen_ids`, through the vendored
    /// candle's `backward_with_frozen`): a frozen layer between two trained ones gets no gradient
    /// (nor does the input data), and every trained variable's gradient has the bits of a plain
    /// backward, through a linear chain, a shared input and a residual.
    #[test]
    fn frozen_variables_get_no_gradient_and_the_others_the_same_bits() {
        use candle_core::Module;
        let dev = Device::Cpu;
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F32, &dev);
        let l1 = crate::model::layers::linear(12, 16, vb.pp("first")).unwrap();
        let l2 = crate::model::layers::linear(16, 16, vb.pp("frozen.mid")).unwrap();
        let l3 = crate::model::layers::linear(16, 3, vb.pp("last")).unwrap();
        let x = crate::util::randn("lamb.rs:523", 0.0, 1.0, (9, 12), candle_core::DType::F32, &dev).unwrap();
        let h = l1.forward(&x).unwrap().tanh().unwrap();
        let y = (l2.forward(&h).unwrap() + &h).unwrap();
        let loss = l3.forward(&y).unwrap().sqr().unwrap().sum_all().unwrap();
        let opt = Lamb::new(&map, LambConfig::default(), &|n| !n.starts_with("frozen.")).unwrap();
        let frozen = opt.frozen_ids().clone();
        assert_eq!(frozen.len(), 2, "the frozen layer's weight and bias");
        let all = loss.backward().unwrap();
        let some = loss.backward_with_frozen(&frozen).unwrap();
        let data = map.data().lock().unwrap();
        for (name, var) in data.iter() {
            let t = var.as_tensor();
            if name.starts_with("frozen.") {
                assert!(some.get(t).is_none(), "{name} has a gradient");
                assert!(all.get(t).is_some());
            } else {
                let bits = |g: &Tensor| -> Vec<u32> {
                    g.flatten_all().unwrap().to_vec1::<f32>().unwrap().into_iter().map(f32::to_bits).collect()
                };
                assert_eq!(bits(some.get(t).unwrap()), bits(all.get(t).unwrap()), "{name}");
            }
        }
        assert!(some.get(&x).is_none() && all.get(&x).is_none(), "the input data has no gradient");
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

    /// The fused step writes moments and weights in place: moments that are one tensor (two
    /// handles of one buffer) or a gradient that is the weight itself are copied first, so the
    /// step neither deadlocks nor writes one through the other, and gives the candle ops' bits.
    #[test]
    fn the_fused_update_copies_aliased_moments_and_gradients() {
        let dev = Device::Cpu;
        let make = || {
            let map = VarMap::new();
            let vb = VarBuilder::from_varmap(&map, DType::F32, &dev);
            vb.get_with_hints(77, "w", candle_nn::Init::Const(0.0)).unwrap();
            let vals: Vec<f32> = (0..77).map(|i| (i as f32 * 0.3).sin()).collect();
            map.data().lock().unwrap()["w"].set(&Tensor::new(vals, &dev).unwrap()).unwrap();
            map
        };
        let (ma, mb) = (make(), make());
        let mut ops = Lamb::new(&ma, LambConfig::default(), &|_| true).unwrap();
        let mut fused = Lamb::new(&mb, LambConfig::default(), &|_| true).unwrap();
        let z = fused.params[0].2.clone();
        fused.params[0].3 = z;
        for step in 0..3 {
            let g_ops = vec![Some(ops.params[0].1.as_tensor().clone())];
            let g_fused = vec![Some(fused.params[0].1.as_tensor().clone())];
            ops.step_ops(&g_ops, 1e-2, 0.0).unwrap();
            fused.step_with(&g_fused, 1e-2, 0.0).unwrap();
            let bits = |t: &Tensor| -> Vec<u32> { t.to_vec1::<f32>().unwrap().into_iter().map(f32::to_bits).collect() };
            let (a, b) = (&ops.params[0], &fused.params[0]);
            assert_eq!(bits(a.1.as_tensor()), bits(b.1.as_tensor()), "weights, step {step}");
            assert_eq!(bits(&a.2), bits(&b.2), "first moment, step {step}");
            assert_eq!(bits(&a.3), bits(&b.3), "second moment, step {step}");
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
