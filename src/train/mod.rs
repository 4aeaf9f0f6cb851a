//! Training: the optimiser (the loop, checkpoints and resume come with the policy).

pub mod lamb;

pub use lamb::{Lamb, LambConfig};
pub mod data;
pub mod checkpoint;
pub mod run;
