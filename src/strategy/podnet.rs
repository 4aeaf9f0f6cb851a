//! PODNet (Douillard et al., ECCV 2020) adapted to the voxel keyframe policy: pooled-outputs
//! distillation between the previous stage's frozen policy and the current one, with ER's replay:
//! `L = L_BC + lambda_c sqrt(n_seen / n_new) 1/L sum_l POD_spatial(h_l', h_l) +
//! lambda_f sqrt(n_seen / n_new) POD_flat(h', h)`, on every sample of the batch (PodNet's
//! default distils the current and the replayed samples).
//!
//! Adaptation choices (PODNet is 2-D; `../shared/reference/continual-methods-notes.md`):
//! - POD-spatial pools the squared activations of each intermediate feature map along each of its
//!   axes and concatenates them, L2-normalises that per sample and takes the Euclidean distance
//!   between teacher and student, averaged over the batch and over the maps. The maps are the
//!   decoded voxel tokens on their `q^3` token grid (`[C, X, Y, Z]`: sums over `(Y, Z)`, `(X, Z)`
//!   and `(X, Y)`, PODNet's width and height pooling in 3-D) and the latent array after the
//!   encoder's cross-attention and after each self-attention block (`[N, C]`: sums over the
//!   latents and over the channels).
//! - POD-flat is `1 - cos` between the pooled features the rotation, gripper and collision heads
//!   read (PODNet's final embedding), averaged over the batch.
//! - The weights are PODNet's CIFAR-100 defaults, lambda_c = 3 and lambda_f = 1 (`[podnet]` keys
//!   `spatial` and `flat`), scheduled by sqrt(skills seen so far / the stage's new skills).
//! - PODNet's local-similarity classifier (NCA, several proxies a class) and its class-balanced
//!   fine-tuning do not apply to the shared action heads, which keep PerAct's cross-entropy; its
//!   herding memory is the random one of ER here (iCaRL brings herding).

use super::{LossInput, Method, Strategy};
use crate::model::perceiver::Features;
use candle_core::{Result, Tensor, D};

pub const METHOD: Method = Method {
    name: "podnet",
    about: "PODNet: replay plus pooled-outputs distillation of the token grid, the latents and the pooled features ([podnet])",
    options: &[("podnet", super::normalise::<PodNetOptions>)],
    legacy: &[],
    variant: super::no_variant,
    check: super::no_check,
    build: |s| {
        let o: PodNetOptions = super::options_of(s, "podnet");
        let q = s.model_config().map(|c| c.grid / c.patch).unwrap_or(1);
        Box::new(PodNet { options: o, stages: s.stages.iter().map(|st| st.skills.len()).collect(), token_grid: q })
    },
};

/// `[podnet]`: the POD-spatial and POD-flat weights.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PodNetOptions {
    pub spatial: f64,
    pub flat: f64,
}

impl Default for PodNetOptions {
    fn default() -> Self {
        PodNetOptions { spatial: 3.0, flat: 1.0 }
    }
}

impl super::Options for PodNetOptions {
    fn check(&self) -> std::result::Result<(), (String, String, String)> {
        for (k, v) in [("spatial", self.spatial), ("flat", self.flat)] {
            if !(v.is_finite() && (0.0..=100.0).contains(&v)) {
                return Err((k.into(), v.to_string(), "a number in [0, 100]".into()));
            }
        }
        Ok(())
    }
}

pub struct PodNet {
    pub options: PodNetOptions,
    /// Skills of each stage, for the schedule.
    pub stages: Vec<usize>,
    /// Tokens a side of the token grid (`grid / patch`).
    pub token_grid: usize,
}

/// Added under each square root, so that its gradient stays finite where the distance or the norm
/// is 0 (at the start of every stage the student is its teacher): it moves a value by at most
/// 1e-6.
const EPS: f64 = 1e-12;

/// `x` (`[b, ...]`) as `[b, n]`, divided by each row's L2 norm.
fn normalised_rows(x: &Tensor) -> Result<Tensor> {
    let b = x.dim(0)?;
    let x = x.reshape((b, ()))?;
    let norm = (x.sqr()?.sum_keepdim(D::Minus1)? + EPS)?.sqrt()?;
    x.broadcast_div(&norm)
}

/// PODNet's distance of two pooled maps: the per-sample Euclidean distance of the normalised
/// rows, `[b]`.
fn pod_distance(student: &Tensor, teacher: &Tensor) -> Result<Tensor> {
    ((normalised_rows(student)? - normalised_rows(&teacher.detach())?)?.sqr()?.sum(D::Minus1)? + EPS)?.sqrt()
}

/// POD-spatial pooling of a token grid `[b, q^3, c]` (C order over x, y, z): the squares summed
/// over (y, z), (x, z) and (x, y), concatenated: `[b, 3 q c]`.
pub fn pool_grid(tokens: &Tensor, q: usize) -> Result<Tensor> {
    let (b, t, c) = tokens.dims3()?;
    if t != q * q * q {
        candle_core::bail!("a token grid of {t} tokens is not {q}^3");
    }
    let a = tokens.sqr()?.reshape((b, q, q, q, c))?;
    let x = a.sum(3)?.sum(2)?; // [b, q(x), c]
    let y = a.sum(3)?.sum(1)?; // [b, q(y), c]
    let z = a.sum(2)?.sum(1)?; // [b, q(z), c]
    Tensor::cat(&[x, y, z], 1)?.reshape((b, 3 * q * c))
}

/// POD-spatial pooling of a latent array `[b, n, c]`: the squares summed over the latents and
/// over the channels, concatenated: `[b, c + n]`.
pub fn pool_latents(latents: &Tensor) -> Result<Tensor> {
    let a = latents.sqr()?;
    Tensor::cat(&[a.sum(1)?, a.sum(2)?], 1)
}

impl PodNet {
    /// sqrt(skills seen up to `stage` / skills new in it).
    pub fn schedule(&self, stage: usize) -> f64 {
        let seen: usize = self.stages.iter().take(stage + 1).sum();
        let new = self.stages.get(stage).copied().unwrap_or(1).max(1);
        (seen as f64 / new as f64).sqrt()
    }

    /// POD-spatial (mean over the maps) and POD-flat of a chunk, each summed over its samples and
    /// divided by the batch.
    pub fn terms(&self, s: &Features, t: &Features, batch: usize) -> Result<(Tensor, Tensor)> {
        let q = self.token_grid;
        let mut maps = vec![pod_distance(&pool_grid(&s.tokens, q)?, &pool_grid(&t.tokens, q)?)?];
        if s.latents.len() != t.latents.len() {
            candle_core::bail!("{} latent maps against the teacher's {}", s.latents.len(), t.latents.len());
        }
        for (a, b) in s.latents.iter().zip(&t.latents) {
            maps.push(pod_distance(&pool_latents(a)?, &pool_latents(b)?)?);
        }
        let n = maps.len() as f64;
        let spatial = (Tensor::stack(&maps, 0)?.sum_all()? / (n * batch as f64))?;
        let (ps, pt) = (normalised_rows(&s.pooled)?, normalised_rows(&t.pooled.detach())?);
        let cos = (ps * pt)?.sum(D::Minus1)?;
        let flat = ((cos.ones_like()? - cos)?.sum_all()? / batch as f64)?;
        Ok((spatial, flat))
    }
}

impl Strategy for PodNet {
    fn name(&self) -> &'static str {
        "podnet"
    }
    fn first_stage(&self) -> Option<String> {
        Some(super::PERACT_FIRST_STAGE.into())
    }
    fn replay(&self) -> bool {
        true
    }
    fn teacher(&self) -> bool {
        true
    }
    fn distils(&self, _memory: &[bool]) -> bool {
        true
    }
    fn extra_loss(&self, x: &LossInput) -> Result<Option<Tensor>> {
        let Some(t) = x.teacher else { return Ok(None) };
        let (Some(sf), Some(tf)) = (&x.student.features, &t.features) else {
            candle_core::bail!("PODNet needs the policies' features");
        };
        let (spatial, flat) = self.terms(sf, tf, x.batch)?;
        let w = self.schedule(x.stage);
        Ok(Some(((spatial * (self.options.spatial * w))? + (flat * (self.options.flat * w))?)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    fn f(t: &Tensor) -> f64 {
        t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
    }

    fn t(v: Vec<f64>, s: &[usize]) -> Tensor {
        Tensor::from_vec(v, s, &Device::Cpu).unwrap()
    }

    /// The pooling of a 2^3 token grid of one channel and of a latent array, by hand.
    #[test]
    fn pooling_sums_the_squares_along_each_axis() {
        // token (x, y, z) holds x + 2y + 4z + 1 (its C-order index + 1)
        let grid = t((1..=8).map(|v| v as f64).collect(), &[1, 8, 1]);
        let p: Vec<f64> = pool_grid(&grid, 2).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        // C order: index = 4x + 2y + z; x = 0 holds 1, 2, 3, 4: 1 + 4 + 9 + 16 = 30; x = 1: 25 + 36 + 49 + 64
        let sq = |i: &[usize]| i.iter().map(|&k| ((k + 1) * (k + 1)) as f64).sum::<f64>();
        let want = [
            sq(&[0, 1, 2, 3]),
            sq(&[4, 5, 6, 7]),
            sq(&[0, 1, 4, 5]),
            sq(&[2, 3, 6, 7]),
            sq(&[0, 2, 4, 6]),
            sq(&[1, 3, 5, 7]),
        ];
        assert_eq!(p, want);
        let lat = t(vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0], &[1, 2, 3]);
        let p: Vec<f64> = pool_latents(&lat).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(p, vec![1.0 + 16.0, 4.0 + 25.0, 9.0 + 36.0, 1.0 + 4.0 + 9.0, 16.0 + 25.0 + 36.0]);
        assert!(pool_grid(&grid, 3).is_err());
    }

    /// POD-spatial and POD-flat against a hand computation, and the schedule.
    #[test]
    fn pod_terms_are_the_hand_computed_ones() {
        let feats = |g: Vec<f64>, pooled: Vec<f64>| Features {
            vision: t(vec![0.0], &[1, 1]),
            language: t(vec![0.0], &[1, 1]),
            proprio: t(vec![0.0], &[1, 1]),
            latents: vec![t(vec![1.0, 0.0], &[1, 1, 2])],
            tokens: t(g, &[1, 8, 1]),
            pooled: t(pooled, &[1, 2]),
            voxel: None,
        };
        let s = feats(vec![1.0; 8], vec![1.0, 0.0]);
        let te = feats(vec![1.0; 8], vec![0.0, 1.0]);
        let pod = PodNet { options: PodNetOptions::default(), stages: vec![5, 1, 1], token_grid: 2 };
        let (spatial, flat) = pod.terms(&s, &te, 2).unwrap();
        // equal maps: no spatial distance; orthogonal pooled features: 1 - cos = 1, over a batch of 2
        assert!(f(&spatial).abs() < 2e-6);
        assert!((f(&flat) - 0.5).abs() < 1e-9);
        // one token grid that differs: all the mass on token 0 against spread evenly
        let mut g = vec![0.0; 8];
        g[0] = 1.0;
        let s2 = feats(g, vec![1.0, 0.0]);
        let (spatial, _) = pod.terms(&s2, &te, 1).unwrap();
        // student pooled: (1, 0, 1, 0, 1, 0) / sqrt 3; teacher: all 4 / sqrt(6 * 16) = 1 / sqrt 6
        let a = 1.0 / 3f64.sqrt();
        let b = 1.0 / 6f64.sqrt();
        let d = (3.0 * (a - b).powi(2) + 3.0 * b * b).sqrt();
        // the mean over the two maps (the latents are equal)
        assert!((f(&spatial) - d / 2.0).abs() < 2e-6, "{} vs {}", f(&spatial), d / 2.0);
        assert!((pod.schedule(0) - 1.0).abs() < 1e-12);
        assert!((pod.schedule(1) - 6f64.sqrt()).abs() < 1e-12);
        assert!((pod.schedule(2) - 7f64.sqrt()).abs() < 1e-12);
    }
}

#[cfg(test)]
mod gradient {
    use super::*;
    use candle_core::{DType, Device, Var};

    /// The gradient of PODNet's terms where the student is its teacher (every stage's first step)
    /// is finite, and the f64 central differences agree with autograd away from it.
    #[test]
    fn pod_gradients_are_finite_at_equality_and_right_elsewhere() {
        let dev = Device::Cpu;
        let pod = PodNet { options: PodNetOptions::default(), stages: vec![2, 1], token_grid: 2 };
        let base: Vec<f64> = (0..16).map(|i| ((i * 7 % 5) as f64 - 2.0) * 0.3 + 0.1).collect();
        let feats = |tok: &Tensor, pooled: &Tensor| Features {
            vision: tok.clone(),
            language: tok.clone(),
            proprio: pooled.clone(),
            latents: vec![tok.reshape((1, 4, 4)).unwrap()],
            tokens: tok.reshape((1, 8, 2)).unwrap(),
            pooled: pooled.clone(),
            voxel: None,
        };
        let teacher_tok = Tensor::from_vec(base.clone(), (1, 16), &dev).unwrap();
        let teacher_pool = Tensor::from_vec(vec![0.5, -0.2, 0.9], (1, 3), &dev).unwrap();
        let t = feats(&teacher_tok, &teacher_pool);
        let loss = |x: &Tensor, p: &Tensor| {
            let (s, f) = pod.terms(&feats(x, p), &t, 1).unwrap();
            (s + f).unwrap()
        };
        // at equality
        let x = Var::from_tensor(&teacher_tok).unwrap();
        let p = Var::from_tensor(&teacher_pool).unwrap();
        let g = loss(x.as_tensor(), p.as_tensor()).backward().unwrap();
        for v in [&x, &p] {
            let gv: Vec<f64> = g.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            assert!(gv.iter().all(|a| a.is_finite()), "{gv:?}");
        }
        // away from it: central differences
        let moved: Vec<f64> = base.iter().enumerate().map(|(i, v)| v + 0.05 * ((i % 3) as f64 - 1.0)).collect();
        let x = Var::from_tensor(&Tensor::from_vec(moved.clone(), (1, 16), &dev).unwrap()).unwrap();
        let p0 = Tensor::from_vec(vec![0.1, 0.4, 0.7], (1, 3), &dev).unwrap();
        let g = loss(x.as_tensor(), &p0).backward().unwrap();
        let gx: Vec<f64> = g.get(x.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let h = 1e-6;
        for i in 0..16 {
            let at = |d: f64| {
                let mut m = moved.clone();
                m[i] += d;
                let t = Tensor::from_vec(m, (1, 16), &dev).unwrap();
                loss(&t, &p0).to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
            };
            let num = (at(h) - at(-h)) / (2.0 * h);
            assert!((num - gx[i]).abs() < 1e-6 * (1.0 + num.abs()), "{i}: {} vs {num}", gx[i]);
        }
    }
}
