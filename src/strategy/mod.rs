//! Continual-learning methods behind one trait. The training loop asks a strategy what the model
//! is (SEP or not), what a batch holds (replay or not), which variables train in a stage, and for
//! any loss on top of PerAct's cross-entropy (given the frozen previous-stage teacher). Adding a
//! method today takes three places: its file here, a variant of `config::setting::Method` (with
//! its name in `Method::ALL`'s order and, if it has keys, a config table beside `[lwf]`), and
//! its arm in [`for_method`]; the report orders methods by `eval::report::method_rank`.

pub mod er;
pub mod finetune;
pub mod joint;
pub mod kd;
pub mod lwf;
pub mod nbagent;

use crate::config::setting::{Method, Setting};
use crate::model::perceiver::{Group, QOutput};
use crate::model::sep::SkillBank;
use candle_core::{Result, Tensor};

/// What a batch chunk gives a strategy's extra loss.
pub struct LossInput<'a> {
    pub student: &'a QOutput,
    /// The previous stage's frozen policy on the same inputs (stages after the first, when the
    /// strategy asks for a teacher).
    pub teacher: Option<&'a QOutput>,
    /// Per sample: drawn from the replay memory (an old skill).
    pub memory: &'a [bool],
    /// Memory samples in the whole batch (all chunks), for per-batch means.
    pub memory_in_batch: usize,
    /// Samples in the whole batch (all chunks).
    pub batch: usize,
}

pub trait Strategy: Send + Sync {
    fn name(&self) -> &'static str;
    /// Build the model with SEP's skill bank, latents and LoRA.
    fn sep(&self) -> bool {
        false
    }
    /// Draw half of every batch from the replay memory (when it holds anything).
    fn replay(&self) -> bool {
        false
    }
    /// Keep the previous stage's policy, frozen, as a teacher.
    fn teacher(&self) -> bool {
        false
    }
    /// Does a chunk with these samples (`true`: from the memory) need the teacher's outputs?
    /// Default: where it holds memory samples (the teacher's forward is skipped elsewhere).
    fn distils(&self, memory: &[bool]) -> bool {
        memory.iter().any(|&m| m)
    }
    /// Does variable `name` train in `stage`? Default: everything, except SEP slots, which train
    /// only in the stage that opened them.
    fn trainable(&self, name: &str, stage: usize, bank: Option<&SkillBank>) -> bool {
        match Group::of(name) {
            Group::Slot(h) => slot_opened_in(bank, h, stage),
            _ => true,
        }
    }
    /// A loss added to the cross-entropy of a chunk (already weighted as it enters the total).
    fn extra_loss(&self, _x: &LossInput) -> Result<Option<Tensor>> {
        Ok(None)
    }
}

/// Was SEP slot `h` opened in `stage` (so that it trains now)?
pub fn slot_opened_in(bank: Option<&SkillBank>, h: usize, stage: usize) -> bool {
    bank.is_some_and(|b| b.opened.get(h).is_some_and(|&s| s == stage))
}

pub fn for_method(setting: &Setting) -> Box<dyn Strategy> {
    match setting.method {
        Method::Joint => Box::new(joint::Joint),
        Method::Ft => Box::new(finetune::FineTuning),
        Method::Er => Box::new(er::ExperienceReplay),
        Method::Lwf => Box::new(lwf::Lwf { lambda: setting.lwf.lambda, tau: setting.lwf.tau }),
        Method::Nbagent => Box::new(nbagent::NbAgent { lambda: setting.srd.lambda, tau: setting.srd.tau }),
    }
}
