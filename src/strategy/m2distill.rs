//! M2Distill (Roy et al., ICRA 2025) adapted to the voxel keyframe policy: keep the latent spaces
//! of vision, language and the robot's own state consistent between the previous stage's frozen
//! policy and the current one, and its action distribution too, with ER's replay:
//! `L = L_BC + lambda_v MSE(z_v, z_v') + lambda_l MSE(z_l, z_l') + lambda_p MSE(z_p, z_p') +
//! lambda_pi KL(pi' || pi)`, primes for the teacher, on every sample of the batch.
//!
//! Adaptation choices (the paper's code is not public; `../shared/reference` notes what is not
//! confirmed):
//! - The modalities' latents are the voxel patches' embeddings (the vision encoder's output; the
//!   paper has a ResNet per camera view), the projected language tokens (the paper's BERT
//!   projection) and the proprio embedding (its joint and gripper latents, `L_extra`).
//! - Each L2 term is the mean squared difference over a sample's latent entries, averaged over the
//!   batch (so that a 512-token vision latent and a 32-wide proprio latent weigh alike).
//! - The paper's policy term is a Monte-Carlo KL between GMM policies; for categorical heads the
//!   KL is exact: `KL(softmax(z') || softmax(z))` summed over the heads (`kd::kl_heads` at
//!   temperature 1).
//! - The weights are not published: every one is 1 by default (`[m2distill]` keys `vision`,
//!   `language`, `proprio`, `policy`), and half of every batch is replayed from the memory, as
//!   the NBAgent paper runs its baselines.

use super::kd::kl_heads;
use super::{LossInput, Method, Strategy};
use crate::model::perceiver::QOutput;
use candle_core::{Result, Tensor, D};

pub const METHOD: Method = Method {
    name: "m2distill",
    about: "M2Distill: replay plus L2 on the vision, language and proprio latents and KL on the actions ([m2distill])",
    options: &[("m2distill", super::normalise::<M2DistillOptions>)],
    legacy: &[],
    variant: super::no_variant,
    check: super::no_check,
    build: |s| Box::new(M2Distill(super::options_of(s, "m2distill"))),
};

/// `[m2distill]`: the weight of each term.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct M2DistillOptions {
    pub vision: f64,
    pub language: f64,
    pub proprio: f64,
    pub policy: f64,
}

impl Default for M2DistillOptions {
    fn default() -> Self {
        M2DistillOptions { vision: 1.0, language: 1.0, proprio: 1.0, policy: 1.0 }
    }
}

impl super::Options for M2DistillOptions {
    fn check(&self) -> std::result::Result<(), (String, String, String)> {
        for (k, v) in [("vision", self.vision), ("language", self.language), ("proprio", self.proprio), ("policy", self.policy)]
        {
            if !(v.is_finite() && (0.0..=100.0).contains(&v)) {
                return Err((k.into(), v.to_string(), "a number in [0, 100]".into()));
            }
        }
        Ok(())
    }
}

pub struct M2Distill(pub M2DistillOptions);

/// Per sample: the mean over its entries of `(a - b)^2`, `b` detached: `[batch]`.
pub fn mse_rows(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let n = a.dim(0)?;
    (a - b.detach())?.sqr()?.reshape((n, ()))?.mean(D::Minus1)
}

impl M2Distill {
    /// The distillation terms of a chunk, each summed over its samples and divided by the batch.
    pub fn terms(&self, student: &QOutput, teacher: &QOutput, batch: usize) -> Result<[Tensor; 4]> {
        let (s, t) = match (&student.features, &teacher.features) {
            (Some(s), Some(t)) => (s, t),
            _ => candle_core::bail!("M2Distill needs the policies' features"),
        };
        let per = |x: Tensor| -> Result<Tensor> { x.sum_all()? / batch as f64 };
        Ok([
            per(mse_rows(&s.vision, &t.vision)?)?,
            per(mse_rows(&s.language, &t.language)?)?,
            per(mse_rows(&s.proprio, &t.proprio)?)?,
            per(kl_heads(teacher, student, 1.0)?)?,
        ])
    }
}

impl Strategy for M2Distill {
    fn name(&self) -> &'static str {
        "m2distill"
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
        let [v, l, p, pi] = self.terms(x.student, t, x.batch)?;
        let o = &self.0;
        let sum = (((v * o.vision)? + (l * o.language)?)? + ((p * o.proprio)? + (pi * o.policy)?)?)?;
        Ok(Some(sum))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::perceiver::Features;
    use candle_core::{DType, Device};

    fn out(k: f32) -> QOutput {
        let dev = Device::Cpu;
        let t = |v: Vec<f32>, s: &[usize]| Tensor::from_vec(v, s, &dev).unwrap();
        QOutput {
            translation: t(vec![0.0, k, 0.0, 0.0, -k, 0.0], &[2, 3]),
            rotation: t(vec![0.0; 2 * 3 * 72], &[2, 3, 72]),
            gripper: t(vec![0.0; 4], &[2, 2]),
            collision: t(vec![0.0; 4], &[2, 2]),
            features: Some(Features {
                vision: t(vec![1.0, 2.0, 3.0, 4.0, k, k, k, k], &[2, 2, 2]),
                language: t(vec![0.0, 0.0, 0.0, 0.0], &[2, 1, 2]),
                proprio: t(vec![k, 0.0, 0.0, 2.0 * k], &[2, 2]),
                latents: vec![],
                tokens: t(vec![0.0; 2], &[2, 1, 1]),
                pooled: t(vec![0.0; 2], &[2, 1]),
                voxel: None,
            }),
        }
    }

    fn f(t: &Tensor) -> f64 {
        t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
    }

    /// Each term against a hand computation: the teacher at k = 0, the student at k = 1, a batch
    /// of 4 of which these are 2 samples.
    #[test]
    fn the_terms_are_the_hand_computed_ones() {
        let m = M2Distill(M2DistillOptions::default());
        let [v, l, p, pi] = m.terms(&out(1.0), &out(0.0), 4).unwrap();
        // vision: sample 0 differs by nothing, sample 1 by 1 in each of 4 entries: (0 + 1) / 4
        assert!((f(&v) - 0.25).abs() < 1e-7);
        assert!(f(&l).abs() < 1e-9);
        // proprio: sample 0 (1, 0) vs 0 -> 1/2; sample 1 (0, 2) -> 4/2; (0.5 + 2) / 4
        assert!((f(&p) - 0.625).abs() < 1e-7);
        // policy: the teacher's translation is uniform over 3, the student's softmax(0, 1, 0) and
        // softmax(0, -1, 0); the other heads are equal
        let kl = |z: [f64; 3]| {
            let e: Vec<f64> = z.iter().map(|x| x.exp()).collect();
            let s: f64 = e.iter().sum();
            (0..3).map(|i| (1.0 / 3.0) * ((1.0 / 3.0) / (e[i] / s)).ln()).sum::<f64>()
        };
        let want = (kl([0.0, 1.0, 0.0]) + kl([0.0, -1.0, 0.0])) / 4.0;
        assert!((f(&pi) - want).abs() < 1e-6, "{} vs {want}", f(&pi));
        // the loss weighs and sums them
        let w = M2Distill(M2DistillOptions { vision: 2.0, language: 1.0, proprio: 0.0, policy: 1.0 });
        let x = LossInput {
            student: &out(1.0),
            teacher: Some(&out(0.0)),
            memory: &[false, true],
            memory_in_batch: 1,
            batch: 4,
            stage: 1,
        };
        assert!((f(&w.extra_loss(&x).unwrap().unwrap()) - (0.5 + want)).abs() < 1e-6);
        assert!(w.extra_loss(&LossInput { teacher: None, ..x }).unwrap().is_none());
    }
}
