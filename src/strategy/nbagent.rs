//! NBAgent = SEP + SRD (+ replay), paper Eq. 15 without the SSR term (not in yet).
//!
//! - SEP: the model has the skill bank, skill latents and skill LoRA (`model::sep`). In the first
//!   stage everything trains; later stages train the slots they open and the skill-shared I/O
//!   layers (patch, language and proprio projections, positions, heads) while the latent trunk
//!   (every attention block's projections, feed-forwards and norms) and earlier skills' slots stay
//!   frozen: new skills are learned in the latent and low-rank spaces, as the paper's SEP says.
//! - SRD (Eq. 10): `lambda_2 * 1/B_hat sum_{j in memory} KL(softmax(teacher_j / tau) ||
//!   softmax(student_j / tau))`, the KL summed over the four heads (translation over all voxels,
//!   the three rotation axes, gripper, collision), teacher = the previous stage's frozen policy.

use super::{LossInput, Strategy};
use crate::model::perceiver::{Group, QOutput};
use crate::model::sep::SkillBank;
use candle_core::{Result, Tensor, D};

pub struct NbAgent {
    pub lambda: f64,
    pub tau: f64,
}

/// Per-sample KL(softmax(t / tau) || softmax(s / tau)) over the last dimension: `[b]`.
pub fn kl_rows(teacher: &Tensor, student: &Tensor, tau: f64) -> Result<Tensor> {
    let lt = candle_nn::ops::log_softmax(&(teacher.detach() / tau)?, D::Minus1)?;
    let ls = candle_nn::ops::log_softmax(&(student / tau)?, D::Minus1)?;
    (lt.exp()? * (&lt - ls)?)?.sum(D::Minus1)
}

/// Summed over the heads: `[b]`.
pub fn kl_heads(t: &QOutput, s: &QOutput, tau: f64) -> Result<Tensor> {
    let trans = kl_rows(&t.translation, &s.translation, tau)?;
    let rot = kl_rows(&t.rotation, &s.rotation, tau)?.sum(D::Minus1)?;
    let grip = kl_rows(&t.gripper, &s.gripper, tau)?;
    let coll = kl_rows(&t.collision, &s.collision, tau)?;
    (trans + rot)? + (grip + coll)?
}

impl Strategy for NbAgent {
    fn name(&self) -> &'static str {
        "nbagent"
    }
    fn sep(&self) -> bool {
        true
    }
    fn replay(&self) -> bool {
        true
    }
    fn teacher(&self) -> bool {
        true
    }
    fn trainable(&self, name: &str, stage: usize, bank: Option<&SkillBank>) -> bool {
        match Group::of(name) {
            Group::Slot(h) => super::slot_opened_in(bank, h, stage),
            Group::Trunk => stage == 0,
            Group::Io => true,
        }
    }
    fn extra_loss(&self, x: &LossInput) -> Result<Option<Tensor>> {
        let Some(t) = x.teacher else { return Ok(None) };
        if x.memory_in_batch == 0 || !x.memory.iter().any(|&m| m) {
            return Ok(None);
        }
        let dev = x.student.translation.device();
        let mask: Vec<f32> = x.memory.iter().map(|&m| m as u8 as f32).collect();
        let mask = Tensor::from_vec(mask, x.memory.len(), dev)?;
        let kl = kl_heads(t, x.student, self.tau)?;
        let srd = ((kl * mask)?.sum_all()? / x.memory_in_batch as f64)?;
        Ok(Some((srd * self.lambda)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn kl_is_zero_for_equal_logits_and_matches_a_hand_value() {
        let dev = Device::Cpu;
        let a = Tensor::new(&[[1.0f32, 2.0, 3.0]], &dev).unwrap();
        let z: f32 = kl_rows(&a, &a, 2.0).unwrap().sum_all().unwrap().to_scalar().unwrap();
        assert!(z.abs() < 1e-7);
        // p = softmax([0, ln 3] / 1) = (1/4, 3/4), q = (1/2, 1/2): KL = 1/4 ln(1/2) + 3/4 ln(3/2)
        let t = Tensor::new(&[[0.0f32, 3f32.ln()]], &dev).unwrap();
        let s = Tensor::new(&[[0.0f32, 0.0]], &dev).unwrap();
        let got: f32 = kl_rows(&t, &s, 1.0).unwrap().sum_all().unwrap().to_scalar().unwrap();
        let want = 0.25 * 0.5f32.ln() + 0.75 * 1.5f32.ln();
        assert!((got - want).abs() < 1e-6, "{got} vs {want}");
    }
}
