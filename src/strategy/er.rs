//! Experience replay (Chaudhry et al. 2019): the memory keeps `memory` episodes of every old
//! skill (random by seed); half of each batch is drawn from it, balanced over the old skills,
//! half from the current skills. Every parameter trains; the loss is PerAct's over the whole batch.
//! (Chaudhry concatenates a memory batch as large as the current one; we split one batch of the
//! setting's size so that every method pays the same compute per iteration.)

use super::{Method, Strategy};

pub const METHOD: Method = Method {
    name: "er",
    about: "experience replay: half of every batch from the memory of old skills",
    options: &[],
    legacy: &[],
    variant: super::no_variant,
    check: super::no_check,
    build: |_| Box::new(ExperienceReplay),
};

pub struct ExperienceReplay;

impl Strategy for ExperienceReplay {
    fn name(&self) -> &'static str {
        "er"
    }
    fn first_stage(&self) -> Option<String> {
        Some(super::PERACT_FIRST_STAGE.into())
    }
    fn replay(&self) -> bool {
        true
    }
}
