//! NBAgent = SEP + SRD + SSR (+ replay), paper Eq. 14: `L_CE + L_SSR + lambda_2 L_SRD`.
//!
//! - SEP: the model has the skill bank, skill latents and skill LoRA (`model::sep`). In the first
//!   stage everything trains; later stages train the slots their new skills are routed to
//!   (`[sep] trains`: [`SlotRule`]) and the skill-shared I/O layers (patch, language and proprio
//!   projections, positions, heads) while the latent trunk (every attention block's projections,
//!   feed-forwards and norms) and the other slots stay frozen: new skills are learned in the
//!   latent and low-rank spaces, as the paper's SEP says. The bank's threshold is `[sep] delta`.
//! - SRD (Eq. 10): `lambda_2 * 1/B_hat sum_{j in memory} KL(softmax(teacher_j / tau) ||
//!   softmax(student_j / tau))`, the KL summed over the four heads (translation over all voxels,
//!   the three rotation axes, gripper, collision), teacher = the previous stage's frozen policy.
//! - SSR (Eq. 1-8, `[ssr]`, on by default; `strategy::ssr`, `train::ssr`): a NeRF head on the
//!   policy's encoder features renders the recorded views' colour and the teacher's semantic
//!   features, with the previous stage's NeRF distilled on old skills' rays; the head trains in
//!   every stage. `[ssr] enabled = false` is the ablation without it (labelled `nbagent/no-ssr`).
//!
//! The paper's module ablations are setting keys, each with its run label: `[sep] enabled =
//! false` (Ours-w/oSEP: the plain PerAct model trained whole in every stage, as ER, with SRD and
//! SSR; `no-sep`), `[srd] lambda = 0` (Ours-w/oSRD; `no-srd`), both (Ours-w/oSEP&SRD), and
//! `[ssr] enabled = false`; other values of `lambda_2` and `lambda_1` are labelled
//! `lambda2-<v>` and `lambda1-<v>` (the paper's hyper-parameter figure).

use super::kd::{check_weight_and_temperature, kl_heads};
use super::{LossInput, Method, Strategy};
use crate::model::perceiver::{Group, ModelKind};
use crate::model::sep::SkillBank;
use candle_core::{Result, Tensor};

pub const METHOD: Method = Method {
    name: "nbagent",
    about: "NBAgent: SEP (skill bank, skill latents and LoRA), SRD ([srd]) and SSR ([ssr]) with replay",
    options: &[
        ("srd", super::normalise::<SrdOptions>),
        ("sep", super::normalise::<SepOptions>),
        ("ssr", super::normalise::<super::ssr::SsrOptions>),
    ],
    // runs stored before a table existed trained without it: SEP's old slot rule, no SSR
    legacy: &[("sep", "trains = \"opened\""), ("ssr", "enabled = false")],
    variant: |s| {
        let sep: SepOptions = super::options_of(s, "sep");
        let srd: SrdOptions = super::options_of(s, "srd");
        let mut v = Vec::new();
        if !sep.enabled {
            v.push("no-sep".to_string());
        }
        match sep.trains {
            SlotRule::Routed => {}
            SlotRule::RoutedAndMemory => v.push("routed-and-memory".to_string()),
            SlotRule::Opened => v.push("opened".to_string()),
        }
        if sep.delta != SepOptions::default().delta {
            v.push(format!("delta{}", sep.delta));
        }
        if sep.enabled && !sep.lora_first_stage {
            v.push("lora-later".to_string());
        }
        if sep.enabled && sep.latent_init == LatentInit::Shared {
            v.push("shared-latents".to_string());
        }
        if srd.lambda == 0.0 {
            v.push("no-srd".to_string());
        } else if srd.lambda != SrdOptions::default().lambda {
            v.push(format!("lambda2-{}", srd.lambda));
        }
        let ssr: super::ssr::SsrOptions = super::options_of(s, "ssr");
        if !ssr.enabled {
            v.push("no-ssr".to_string());
        } else if !ssr.has_teacher() {
            v.push("nerf-only".to_string());
        }
        if ssr.enabled && ssr.lambda1 != super::ssr::SsrOptions::default().lambda1 {
            v.push(format!("lambda1-{}", ssr.lambda1));
        }
        (!v.is_empty()).then(|| v.join("-"))
    },
    check: super::no_check,
    build: |s| {
        let srd: SrdOptions = super::options_of(s, "srd");
        let sep: SepOptions = super::options_of(s, "sep");
        let ssr: super::ssr::SsrOptions = super::options_of(s, "ssr");
        Box::new(NbAgent {
            lambda: srd.lambda,
            tau: srd.tau,
            delta: sep.delta as f32,
            slots: sep.trains,
            sep: sep.enabled,
            lora_first_stage: sep.lora_first_stage,
            latent_init: sep.latent_init,
            ssr: ssr.enabled.then_some(ssr),
        })
    },
};

/// Which SEP slots train in a stage after the first (`[sep] trains`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SlotRule {
    /// The slots the stage's new skills are routed to, whether they opened in this stage or
    /// matched an older key (Algorithm 2 updates the matched key and uses its `S[h]`, `W_r[h]`):
    /// the paper's reading.
    Routed,
    /// Those, and the slots that only the replay memory's samples reach (SRD holds them to the
    /// previous stage's policy).
    RoutedAndMemory,
    /// Only the slots opened in this stage (the rule before issue 26, kept for the ablation).
    Opened,
}

/// How SEP's skill latents start (`[sep] latent_init`). The paper adds a latent array to `S` for
/// each new skill code and does not say how it starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LatentInit {
    /// Each slot its own draw from PerAct's latent initialisation (normal, std 0.02), keyed by
    /// the slot's variable name: every slot starts as different noise (the rule of every run
    /// before the key).
    #[default]
    Independent,
    /// Every slot starts from the one array PerAct's shared latents start from with the same
    /// seed: the first stage begins as PerAct exactly (with the LoRA's zero `B`), and a slot
    /// opened later starts where the trunk, frozen by then, learned to read latents, as a new
    /// slot's LoRA starts as the shared projection.
    Shared,
}

impl LatentInit {
    pub fn is_default(&self) -> bool {
        *self == LatentInit::Independent
    }
}

/// `[sep]`: the skill bank's threshold and which slots train.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SepOptions {
    /// Algorithm 2's cosine threshold (the paper: 0.8, for CLIP's text embeddings).
    pub delta: f64,
    pub trains: SlotRule,
    /// SEP at all (`false`: the ablation Ours-w/oSEP). Written only when off, so the settings
    /// of runs stored before the key read the same.
    #[serde(skip_serializing_if = "is_true")]
    pub enabled: bool,
    /// Whether the skill LoRA trains in the first stage too (the paper trains the whole model
    /// there). `false` (an ablation of ours, issue 26): a slot's LoRA stays at its zero start
    /// through the first stage, where the trunk itself trains, and learns from the second on.
    /// Written only when off.
    #[serde(skip_serializing_if = "is_true")]
    pub lora_first_stage: bool,
    /// How the skill latents start ([`LatentInit`]). Written only when not the default.
    #[serde(skip_serializing_if = "LatentInit::is_default")]
    pub latent_init: LatentInit,
}

fn is_true(b: &bool) -> bool {
    *b
}

impl Default for SepOptions {
    fn default() -> Self {
        SepOptions {
            delta: 0.8,
            trains: SlotRule::Routed,
            enabled: true,
            lora_first_stage: true,
            latent_init: LatentInit::Independent,
        }
    }
}

impl super::Options for SepOptions {
    fn check(&self) -> std::result::Result<(), (String, String, String)> {
        if !(self.delta.is_finite() && self.delta > -1.0 && self.delta < 1.0) {
            return Err(("delta".into(), self.delta.to_string(), "a cosine in (-1, 1)".into()));
        }
        Ok(())
    }
}

/// `[srd]`, paper Eq. 10: weight lambda_2 and temperature tau (the paper leaves tau open; 2 is
/// LwF's).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SrdOptions {
    pub lambda: f64,
    pub tau: f64,
}

impl Default for SrdOptions {
    fn default() -> Self {
        SrdOptions { lambda: 0.2, tau: 2.0 }
    }
}

impl super::Options for SrdOptions {
    fn check(&self) -> std::result::Result<(), (String, String, String)> {
        check_weight_and_temperature(self.lambda, self.tau)
    }
}

pub struct NbAgent {
    pub lambda: f64,
    pub tau: f64,
    pub delta: f32,
    pub slots: SlotRule,
    /// SEP on (`[sep] enabled`); off, the model is PerAct's and every stage trains all of it.
    pub sep: bool,
    /// `[sep] lora_first_stage`.
    pub lora_first_stage: bool,
    /// `[sep] latent_init`.
    pub latent_init: LatentInit,
    /// SSR's options when `[ssr] enabled`.
    pub ssr: Option<super::ssr::SsrOptions>,
}

impl Strategy for NbAgent {
    fn name(&self) -> &'static str {
        "nbagent"
    }
    fn model(&self) -> ModelKind {
        if self.sep {
            ModelKind::Sep
        } else {
            ModelKind::Plain
        }
    }
    fn delta(&self) -> f32 {
        self.delta
    }
    fn replay(&self) -> bool {
        true
    }
    fn teacher(&self) -> bool {
        true
    }
    /// SRD needs a previous stage, the memory and the slot rule the later stages (in the first
    /// every slot in use opened in it, so each rule trains the same ones): the first stage is
    /// decided by SEP's switch and delta and by SSR's options, so NBAgent's SRD, memory and
    /// slot-rule variants (`no-srd`, `lambda2-v`, `memN`, `routed-and-memory`, `opened`) share it
    /// with the shipped run of their seed.
    fn first_stage(&self) -> Option<String> {
        let lora = if self.lora_first_stage { "" } else { " lora-later" };
        let latents = if self.latent_init.is_default() { "" } else { " shared-latents" };
        Some(format!("NBAgent sep={} delta={}{lora}{latents} ssr={:?}", self.sep, self.delta, self.ssr))
    }
    fn shared_latent_init(&self) -> bool {
        self.sep && self.latent_init == LatentInit::Shared
    }
    fn ssr(&self) -> Option<super::ssr::SsrOptions> {
        self.ssr.clone()
    }
    fn trainable(&self, name: &str, stage: usize, bank: Option<&SkillBank>) -> bool {
        if !self.sep {
            return true;
        }
        if stage == 0 && !self.lora_first_stage && name.starts_with("sep.lora.") {
            return false;
        }
        match Group::of(name) {
            Group::Slot(h) => {
                super::slot_opened_in(bank, h, stage)
                    || match self.slots {
                        SlotRule::Opened => false,
                        SlotRule::Routed => bank.is_some_and(|b| b.routed_in(h, stage, false)),
                        SlotRule::RoutedAndMemory => bank.is_some_and(|b| b.routed_in(h, stage, true)),
                    }
            }
            Group::Trunk => stage == 0,
            Group::Io => true,
            Group::CLora => false,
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
