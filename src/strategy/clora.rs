//! C-LoRA (Smith et al., "Continual Diffusion: Continual Customization of Text-to-Image Diffusion
//! with C-LoRA", TMLR 2024) adapted to the voxel keyframe policy: a low-rank update per stage on
//! the attention projections, `W_t = W_0 + sum_{t' <= t} B_{t'} A_{t'}`, trained with the
//! self-regularisation `L = L_BC + lambda sum_layers ||(sum_{t' < t} B_{t'} A_{t'}) (.) B_t A_t||_F^2`
//! (the model side is `model::clora`).
//!
//! Adaptation choices (C-LoRA has no official code; `../shared/reference/continual-methods-notes.md`
//! says what is not confirmed):
//! - Where: `W_q, W_k, W_v, W_o` of every attention block (encoder cross-attention, the
//!   self-attention blocks, the decoder), SEP's places, at SEP's rank `lora_rank`: the two low-rank
//!   methods have the same capacity a stage. C-LoRA's paper adapts Stable Diffusion's
//!   cross-attention K/V; our policy has no pretrained trunk, so the first stage trains the whole
//!   model (the adapters are still zero there) and C-LoRA's stages begin with the second.
//! - What trains after the first stage: the adapters and, by default, the skill-shared I/O layers
//!   (patch, language and proprio projections, positions, heads), as NBAgent's later stages do; the
//!   paper's compute table gives C-LoRA the same trainable count as NBAgent (18.1M). `io = false`
//!   trains the adapters alone (C-LoRA's own rule; its new-word embeddings have no counterpart here,
//!   the language encoder being frozen).
//! - Replay: C-LoRA is rehearsal-free, but the NBAgent paper's compute table gives it NBAgent's
//!   memory storage (4.8G against Fine-Tuning's 0.2G), so half of every batch is replayed from the
//!   memory by default, as for ER; `replay = false` is C-LoRA as published.
//! - lambda is not published in a form we could confirm; see `CLoraOptions`.

use super::{Method, Strategy};
use crate::model::clora;
use crate::model::perceiver::{Group, ModelKind};
use crate::model::sep::SkillBank;
use candle_core::{Result, Tensor};
use candle_nn::VarMap;

pub const METHOD: Method = Method {
    name: "clora",
    about: "C-LoRA: a self-regularised low-rank update per stage on the attention projections ([clora]), with replay",
    options: &[("clora", super::normalise::<CLoraOptions>)],
    legacy: &[],
    variant: |s| {
        let o: CLoraOptions = super::options_of(s, "clora");
        let mut v = Vec::new();
        if !o.io {
            v.push("adapters-only");
        }
        if !o.replay {
            v.push("no-replay");
        }
        (!v.is_empty()).then(|| v.join("-"))
    },
    check: super::no_check,
    build: |s| Box::new(CLora(super::options_of(s, "clora"))),
};

/// `[clora]`: the self-regularisation's weight, and what trains beside the adapters.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CLoraOptions {
    /// The weight of `sum ||S (.) B A||_F^2`. Not published in a form we could confirm; the
    /// default is the power of ten at which a stage's update equal to the anchor entry for entry
    /// costs about PerAct's loss at a stage's end (measured: docs/training.md "C-LoRA's lambda").
    pub lambda: f64,
    /// The I/O layers train after the first stage, beside the adapters.
    pub io: bool,
    /// Half of every batch from the replay memory.
    pub replay: bool,
}

impl Default for CLoraOptions {
    fn default() -> Self {
        CLoraOptions { lambda: LAMBDA, io: true, replay: true }
    }
}

/// C-LoRA's first-stage key ([`Strategy::first_stage`]).
pub const FIRST_STAGE: &str = "C-LoRA's first stage (the model with zero adapters)";

/// The default weight of the self-regularisation (see [`CLoraOptions::lambda`]).
pub const LAMBDA: f64 = 1.0;

impl super::Options for CLoraOptions {
    fn check(&self) -> std::result::Result<(), (String, String, String)> {
        if !(self.lambda.is_finite() && (0.0..=1e12).contains(&self.lambda)) {
            return Err(("lambda".into(), self.lambda.to_string(), "a weight in [0, 1e12]".into()));
        }
        Ok(())
    }
}

pub struct CLora(pub CLoraOptions);

impl Strategy for CLora {
    fn name(&self) -> &'static str {
        "clora"
    }
    fn model(&self) -> ModelKind {
        ModelKind::CLora
    }
    fn replay(&self) -> bool {
        self.0.replay
    }
    /// Every C-LoRA run of a setting and seed trains its first stage the same: the whole model
    /// with the adapters at zero, before any memory or anchor exists, whatever `[clora]` says
    /// (`lambda` and `replay` act from the second stage, and the I/O layers train in the first
    /// either way). Its own key, not PerAct's: the checkpoint holds the adapters too.
    fn first_stage(&self) -> Option<String> {
        Some(FIRST_STAGE.into())
    }
    /// The first stage trains the model without the adapters (they are zero, and would only be
    /// folded into the anchor); later stages the adapters (never the anchors) and, with `io`, the
    /// I/O layers.
    fn trainable(&self, name: &str, stage: usize, _bank: Option<&SkillBank>) -> bool {
        match Group::of(name) {
            Group::CLora => stage > 0 && clora::trains(name),
            Group::Trunk => stage == 0,
            Group::Io => stage == 0 || self.0.io,
            Group::Slot(_) => false,
        }
    }
    fn weight_loss(&self, vars: &VarMap, stage: usize) -> Result<Option<Tensor>> {
        if stage == 0 || self.0.lambda == 0.0 {
            return Ok(None);
        }
        clora::penalty(vars)?.map(|p| p * self.0.lambda).transpose()
    }
    fn begin_stage(&self, vars: &VarMap, seed: u64, stage: usize) -> Result<()> {
        // the first C-LoRA stage (the second stage) starts from a zero anchor: the first stage's
        // training went into W itself
        clora::start_stage(vars, seed, stage).map(|_| ())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn what_trains_in_each_stage() {
        let s = CLora(CLoraOptions::default());
        for (name, first, later) in [
            ("self_attn0.attn.to_q.weight", true, false),
            ("latents", true, false),
            ("trans.bias", true, true),
            ("clora.self_attn0.to_q.a", false, true),
            ("clora.decoder.to_out.b", false, true),
            ("clora.cross_attn.to_k.anchor", false, false),
        ] {
            assert_eq!(s.trainable(name, 0, None), first, "{name} in stage 0");
            assert_eq!(s.trainable(name, 2, None), later, "{name} in stage 2");
        }
        let only = CLora(CLoraOptions { io: false, ..CLoraOptions::default() });
        assert!(!only.trainable("trans.bias", 1, None) && only.trainable("clora.decoder.to_out.b", 1, None));
    }
}
