//! Joint multi-task training (the upper bound): one stage over every skill, PerAct's loss.

use super::Strategy;

pub struct Joint;

impl Strategy for Joint {
    fn name(&self) -> &'static str {
        "joint"
    }
}
