//! Training: the optimiser (the loop, checkpoints and resume come with the policy).

pub mod lamb;

pub use lamb::{Lamb, LambConfig};
pub mod checkpoint;
pub mod data;
pub mod run;
