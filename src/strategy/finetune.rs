//! Fine-Tuning: each stage trains every parameter on the current skills' demos only (the lower
//! bound). The optimiser's moments start afresh each stage, as in LIBERO's `Sequential`.

use super::{Method, Strategy};

pub const METHOD: Method = Method {
    name: "ft",
    about: "fine-tuning: every stage trains everything on its own skills only (the lower bound)",
    options: &[],
    legacy: &[],
    variant: super::no_variant,
    check: super::no_check,
    build: |_| Box::new(FineTuning),
};

pub struct FineTuning;

impl Strategy for FineTuning {
    fn name(&self) -> &'static str {
        "ft"
    }
    fn first_stage(&self) -> Option<String> {
        Some(super::PERACT_FIRST_STAGE.into())
    }
}
