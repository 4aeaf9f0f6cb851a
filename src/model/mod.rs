//! candle modules of the policy (PerceiverIO with SEP, Q heads, NeRF head), built from layers
//! whose gradients are checked against finite differences.

pub mod attn;
pub mod init;
pub mod layers;
pub mod perceiver;
pub mod policy;
pub mod sep;
pub mod vconv;
