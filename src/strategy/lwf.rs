//! LwF (Li & Hoiem 2017) as the NBAgent paper runs it: "knowledge distillation between current and
//! old models using replayed samples". Every parameter trains; half of each batch is replayed from
//! the memory (as in ER), and on every sample of the batch, current and replayed, the student is
//! distilled towards the previous stage's frozen policy:
//! `L = L_BC + lambda_o * 1/B sum_j KD_T(student_j || teacher_j)`, with LwF's `lambda_o = 1` and
//! `T = 2` by default (`[lwf]` in a setting). KD is summed over all four heads (`kd::kl_heads`):
//! the heads are shared by every skill, so there are no "old units" to restrict it to. LwF's
//! warm-up step that trains only a new head first does not apply (no head is added per skill).
//! Distilling the current skill's samples is what sets LwF apart from NBAgent's SRD, which
//! distils only the memory samples.

use super::kd::{check_weight_and_temperature, kl_heads};
use super::{LossInput, Method, Strategy};
use candle_core::{Result, Tensor};

pub const METHOD: Method = Method {
    name: "lwf",
    about: "LwF: replay plus distillation to the previous stage's policy on every sample ([lwf])",
    options: &[("lwf", super::normalise::<LwfOptions>)],
    legacy: &[],
    variant: super::no_variant,
    check: super::no_check,
    build: |s| {
        let o: LwfOptions = super::options_of(s, "lwf");
        Box::new(Lwf { lambda: o.lambda, tau: o.tau })
    },
};

/// `[lwf]`: weight lambda_o and temperature T (Li & Hoiem: 1 and 2).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LwfOptions {
    pub lambda: f64,
    pub tau: f64,
}

impl Default for LwfOptions {
    fn default() -> Self {
        LwfOptions { lambda: 1.0, tau: 2.0 }
    }
}

impl super::Options for LwfOptions {
    fn check(&self) -> std::result::Result<(), (String, String, String)> {
        check_weight_and_temperature(self.lambda, self.tau)
    }
}

pub struct Lwf {
    pub lambda: f64,
    pub tau: f64,
}

impl Strategy for Lwf {
    fn name(&self) -> &'static str {
        "lwf"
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
        let kd = (kl_heads(t, x.student, self.tau)?.sum_all()? / x.batch as f64)?;
        Ok(Some((kd * self.lambda)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::perceiver::QOutput;
    use crate::strategy::nbagent::NbAgent;
    use candle_core::{DType, Device};

    fn heads(seed: u64) -> QOutput {
        let dev = Device::Cpu;
        let r = |shape: &[usize], k: u64| {
            let n: usize = shape.iter().product();
            let v: Vec<f32> = (0..n).map(|i| (((i as u64 + 1) * (seed * 7 + k + 3)) % 11) as f32 * 0.3 - 1.5).collect();
            Tensor::from_vec(v, shape, &dev).unwrap()
        };
        QOutput {
            translation: r(&[2, 27], 1),
            rotation: r(&[2, 3, 72], 2),
            gripper: r(&[2, 2], 3),
            collision: r(&[2, 2], 4),
            features: None,
        }
    }

    fn scalar(t: Option<Tensor>) -> f64 {
        t.unwrap().to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
    }

    #[test]
    fn lwf_distils_every_sample_and_srd_only_the_memory() {
        let (t, s) = (heads(0), heads(1));
        let lwf = Lwf { lambda: 1.0, tau: 2.0 };
        let srd =
            NbAgent { lambda: 0.2, tau: 2.0, delta: 0.8, slots: crate::strategy::nbagent::SlotRule::Routed, sep: true, lora_first_stage: true, latent_init: Default::default(), ssr: None };
        // no memory samples in the chunk: LwF still distils the current skill's samples
        let memory = [false, false];
        assert!(lwf.distils(&memory) && !srd.distils(&memory));
        let x = LossInput { student: &s, teacher: Some(&t), memory: &memory, memory_in_batch: 0, batch: 4, stage: 1 };
        let per: Vec<f32> = kl_heads(&t, &s, 2.0).unwrap().to_vec1().unwrap();
        assert!(per.iter().all(|&k| k > 0.0), "{per:?}");
        // the chunk's share of the per-batch mean (2 of the batch's 4 samples here)
        let want = (per[0] + per[1]) as f64 / 4.0;
        let got = scalar(lwf.extra_loss(&x).unwrap());
        assert!((got - want).abs() < 1e-6 * want.max(1.0), "{got} vs {want}");
        assert!(srd.extra_loss(&x).unwrap().is_none());
        // equal heads: nothing to distil
        let same = LossInput { student: &t, ..x };
        assert!(scalar(lwf.extra_loss(&same).unwrap()).abs() < 1e-6);
        // no teacher (the first stage): no loss
        assert!(lwf.extra_loss(&LossInput { teacher: None, ..x }).unwrap().is_none());
        // lambda_o scales it
        let half = Lwf { lambda: 0.5, tau: 2.0 };
        assert!((scalar(half.extra_loss(&x).unwrap()) - 0.5 * got).abs() < 1e-6 * got.max(1.0));
    }
}
