//! nbagent: never-ending behaviour cloning (the NBAgent paper) on a simulator of its own.
//!
//! Layers, top to bottom (`tests/layers.rs` checks that imports only point down): `cli` (the
//! subcommands), `experiment` (a run's stage loop), `train` (one step, LAMB, batches,
//! checkpoints) and `eval` (closed-loop rollouts, metrics, statistics, reports, figures),
//! `strategy` (one file per continual method) and `provenance`, `model` (PerceiverIO, SEP, the
//! policy), `kernels` (fused CPU ops with their backward) and `teacher` (SSR's pretrained image
//! network), `data`, `voxel` and `viz`, `sim` (the
//! rapier3d world, gripper, executor, cameras, the two suites), and the leaves `config`, `lang`
//! and `util`. The user's guide is README.md; design notes and measurements are under `docs/`.

pub mod cli;
pub mod config;
pub mod data;
pub mod device;
pub mod eval;
pub mod experiment;
pub mod kernels;
pub mod lang;
pub mod model;
pub mod provenance;
pub mod sim;
pub mod strategy;
pub mod teacher;
pub mod train;
pub mod util;
pub mod viz;
pub mod voxel;
