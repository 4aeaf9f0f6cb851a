//! Fine-Tuning: each stage trains every parameter on the current skills' demos only (the lower
//! bound). The optimiser's moments start afresh each stage, as in LIBERO's `Sequential`.

use super::Strategy;

pub struct FineTuning;

impl Strategy for FineTuning {
    fn name(&self) -> &'static str {
        "ft"
    }
}
