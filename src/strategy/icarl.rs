//! iCaRL (Rebuffi et al., CVPR 2017) adapted to the voxel keyframe policy, as the NBAgent paper
//! runs it ("memory management to select and update stored episodes in the memory buffer"):
//! exemplar management by herding plus distillation on the old outputs, with replay.
//!
//! - Memory: before each stage after the first, the memory of every old skill is chosen anew by
//!   herding (`data::memory::HerdingSelection`) in the feature space of the previous stage's final
//!   policy: each of the skill's training episodes is represented by the mean of its
//!   observations' L2-normalised pooled features (the input of the rotation, gripper and collision
//!   heads, iCaRL's penultimate layer), and the kept episodes are those whose running mean best
//!   approximates the skill's mean. iCaRL reduces an old class's exemplar list to a prefix and never
//!   re-herds it; re-selecting as the features move is the reading of "select and update".
//! - Loss: half of each batch replayed from the memory; `L_BC + lambda KD_T(teacher || student)`
//!   on every sample, current and replayed. iCaRL's sigmoid cross-entropy with the old network's
//!   sigmoid outputs as the old classes' targets has no analogue on heads shared by every skill;
//!   its distillation is kept as the KL to the previous policy's softmax at iCaRL's temperature 1
//!   and weight 1 (`[icarl] lambda`, `tau`).
//! - Nearest-mean-of-exemplars classification does not apply to action heads: the policy acts
//!   with its heads' argmax as every method does.

use super::kd::check_weight_and_temperature;
use super::{LossInput, Method, Strategy};
use candle_core::{Result, Tensor};

pub const METHOD: Method = Method {
    name: "icarl",
    about: "iCaRL: herding memory re-selected each stage, replay and distillation to the previous policy ([icarl])",
    options: &[("icarl", super::normalise::<IcarlOptions>)],
    legacy: &[],
    variant: super::no_variant,
    check: super::no_check,
    build: |s| {
        let o: IcarlOptions = super::options_of(s, "icarl");
        Box::new(Icarl(super::lwf::Lwf { lambda: o.lambda, tau: o.tau }))
    },
};

/// `[icarl]`: the distillation's weight and temperature (iCaRL: 1 and 1).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IcarlOptions {
    pub lambda: f64,
    pub tau: f64,
}

impl Default for IcarlOptions {
    fn default() -> Self {
        IcarlOptions { lambda: 1.0, tau: 1.0 }
    }
}

impl super::Options for IcarlOptions {
    fn check(&self) -> std::result::Result<(), (String, String, String)> {
        check_weight_and_temperature(self.lambda, self.tau)
    }
}

/// LwF's distillation on every sample (at iCaRL's weight and temperature), with herding.
pub struct Icarl(pub super::lwf::Lwf);

impl Strategy for Icarl {
    fn name(&self) -> &'static str {
        "icarl"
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
    fn herding(&self) -> bool {
        true
    }
    fn distils(&self, _memory: &[bool]) -> bool {
        true
    }
    fn extra_loss(&self, x: &LossInput) -> Result<Option<Tensor>> {
        self.0.extra_loss(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::perceiver::QOutput;
    use candle_core::{DType, Device};

    /// The distillation of two samples of a batch of 2 against a hand computation: uniform
    /// teacher translation over 2 cells, student (0, ln 3), every other head equal.
    #[test]
    fn the_distillation_is_the_hand_computed_kl() {
        let dev = Device::Cpu;
        let t = |v: Vec<f32>, s: &[usize]| Tensor::from_vec(v, s, &dev).unwrap();
        let out = |z: f32| QOutput {
            translation: t(vec![0.0, z, 0.0, z], &[2, 2]),
            rotation: t(vec![0.0; 2 * 3 * 72], &[2, 3, 72]),
            gripper: t(vec![0.0; 4], &[2, 2]),
            collision: t(vec![0.0; 4], &[2, 2]),
            features: None,
        };
        let (teacher, student) = (out(0.0), out(3f32.ln()));
        let x = LossInput {
            student: &student,
            teacher: Some(&teacher),
            memory: &[false, true],
            memory_in_batch: 1,
            batch: 2,
            stage: 1,
        };
        let got = Icarl(super::super::lwf::Lwf { lambda: 1.0, tau: 1.0 }).extra_loss(&x).unwrap().unwrap();
        let got = got.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap();
        // KL((1/2, 1/2) || (1/4, 3/4)) = 1/2 ln 2 + 1/2 ln (2/3), for each of the two samples
        let want = 0.5 * 2f64.ln() + 0.5 * (2.0f64 / 3.0).ln();
        assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        assert!(Icarl(super::super::lwf::Lwf { lambda: 1.0, tau: 1.0 }).herding());
    }
}
