//! Training: one step (`step`: the batch's forward and backward over threads, SEP's routing,
//! the schedule), the optimiser (`lamb`), the training data and batches (`data`) and checkpoints
//! (`checkpoint`). The stage loop that uses them is `experiment`.

pub mod checkpoint;
pub mod data;
pub mod dist;
pub mod lamb;
pub mod lamb_device;
pub mod ssr;
pub mod step;

pub use lamb::{Lamb, LambConfig};
