//! nbagent: never-ending behaviour cloning (the NBAgent paper) on a simulator of its own.
//!
//! Modules follow `DESIGN.md`: `config` (TOML settings), `sim` (rapier3d world, floating
//! gripper, keyframe executor, cameras), `cli` (the thin clap layer used by the binary).

pub mod cli;
pub mod config;
pub mod data;
pub mod eval;
pub mod experiment;
pub mod kernels;
pub mod lang;
pub mod model;
pub mod provenance;
pub mod sim;
pub mod strategy;
pub mod train;
pub mod util;
pub mod viz;
pub mod voxel;
