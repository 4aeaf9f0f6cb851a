//! Closed-loop evaluation: the policy drives the simulator keyframe by keyframe, as PerAct's
//! rollouts do. Per episode: build the scene of a test seed (never trained on: test seeds start
//! at 1,000,000 and episode `e` has variation `e mod variations`, as `nbagent demos --split test`),
//! then up to `max_actions` times: render the front RGB-D camera -> voxelise -> predict (argmax of
//! every head) -> execute with the keyframe executor, stopping at the first successful step or
//! at a refused action. After the last action the scene settles as in the demos. Episodes run
//! side by side on `threads` workers.

pub mod metrics;
pub mod report;

use crate::config::setting::Routing;
use crate::config::SimConfig;
use crate::data::pairs::t_norm;
use crate::lang::TextEncoder;
use crate::model::policy::Policy;
use crate::model::sep::Codes;
use crate::sim::gripper::MAX_OPENING;
use crate::sim::tasks::SkillSpec;
use crate::sim::{CameraRig, Frame, Renderer};
use crate::voxel::{ActionBins, DiscreteAction, GridSpec, VoxelGrid, CHANNELS, ROTATION_BINS};
use anyhow::Result;
use candle_core::{Device, Tensor, D};
use serde::{Deserialize, Serialize};

/// The first seed of the test split (`nbagent demos --split test`).
pub const TEST_SEED_BASE: u64 = 1_000_000;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EpisodeOutcome {
    pub seed: u64,
    pub variation: usize,
    pub instruction: String,
    pub success: bool,
    pub actions: usize,
    /// Why the episode ended early, if an action was refused.
    pub error: Option<String>,
    /// The skill slot SEP routed the instruction to.
    pub slot: Option<usize>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SkillEval {
    pub skill: String,
    /// Percent of episodes that succeeded.
    pub success: f64,
    pub episodes: Vec<EpisodeOutcome>,
}

/// Greedy action of one observation.
pub fn act(
    policy: &Policy,
    voxels: &[f32],
    proprio: [f32; 4],
    lang: &crate::lang::Encoded,
    slot: Option<usize>,
) -> Result<DiscreteAction> {
    let cfg = &policy.cfg;
    let dev = Device::Cpu;
    let n = cfg.grid;
    let v = Tensor::from_slice(voxels, (1, CHANNELS, n, n, n), &dev)?;
    let p = Tensor::from_slice(&proprio, (1, 4), &dev)?;
    let l = Tensor::from_slice(&lang.tokens, (1, cfg.lang_len, crate::lang::DIM), &dev)?;
    let codes = slot.map(|h| Codes::new(&[h], &dev)).transpose()?;
    let out = policy.model.forward(&v, &p, &l, codes.as_ref())?;
    let flat = out.translation.argmax(D::Minus1)?.squeeze(0)?.to_scalar::<u32>()? as usize;
    let rot: Vec<u32> = out.rotation.argmax(D::Minus1)?.squeeze(0)?.to_vec1()?;
    let grip = out.gripper.argmax(D::Minus1)?.squeeze(0)?.to_scalar::<u32>()?;
    let coll = out.collision.argmax(D::Minus1)?.squeeze(0)?.to_scalar::<u32>()?;
    debug_assert!(rot.iter().all(|&r| (r as usize) < ROTATION_BINS));
    // the translation argmax names a cell of the action grid
    let n = cfg.action_grid();
    Ok(DiscreteAction {
        voxel: [flat / (n * n), flat / n % n, flat % n],
        rotation: [rot[0] as usize, rot[1] as usize, rot[2] as usize],
        gripper_open: grip == 1,
        ignore_collisions: coll == 1,
    })
}

/// The policy's proprio input before action `t`: [open, finger, finger, t_norm], as the training
/// pairs have it.
pub fn proprio_of(world: &crate::sim::world::World, t: usize) -> [f32; 4] {
    let open = world.gripper.opening / MAX_OPENING;
    let finger = (open * MAX_OPENING).clamp(0.0, MAX_OPENING);
    [(open > 0.95) as u8 as f32, finger, finger, t_norm(t)]
}

/// Where an instruction is routed: the bank (read only), or the oracle slot of the skill.
pub fn slot_for(policy: &Policy, routing: Routing, sentence: &[f32], oracle: Option<usize>) -> Option<usize> {
    let bank = policy.bank.as_ref()?;
    match routing {
        Routing::Oracle => oracle,
        Routing::Bank => bank.route(sentence).map(|r| r.code),
    }
}

/// One closed-loop episode of test episode index `e`.
#[allow(clippy::too_many_arguments)]
pub fn rollout(
    policy: &Policy,
    enc: &TextEncoder,
    sim: &SimConfig,
    spec: &'static SkillSpec,
    e: usize,
    max_actions: usize,
    routing: Routing,
    oracle: Option<usize>,
    frames: Option<&mut Vec<Vec<u8>>>,
) -> Result<EpisodeOutcome> {
    let seed = TEST_SEED_BASE + e as u64;
    let variation = e % spec.variations;
    let mut ep = spec.episode(sim, seed, variation)?;
    let lang = enc.encode(&ep.instruction)?;
    let slot = slot_for(policy, routing, &lang.sentence, oracle);
    let rig = CameraRig::from_config(&sim.cameras);
    let mut renderer = Renderer::new();
    let mut frame = Frame::new(sim.cameras.width, sim.cameras.height);
    let spec_grid = GridSpec::rlbench(policy.cfg.grid)?;
    let mut grid = VoxelGrid::new(spec_grid);
    let bins = ActionBins::new(GridSpec::rlbench(policy.cfg.action_grid())?);
    let mut frames = frames;
    let mut outcome = EpisodeOutcome {
        seed,
        variation,
        instruction: ep.instruction.clone(),
        success: false,
        actions: 0,
        error: None,
        slot,
    };
    for t in 0..max_actions {
        renderer.render(&ep.world, &rig.front, &mut frame);
        if let Some(f) = frames.as_deref_mut() {
            f.push(frame.rgb.clone());
        }
        let points = rig.front.world_points(&frame);
        let voxels = grid.voxelize(&points, &frame.rgb)?.to_vec();
        let d = act(policy, &voxels, proprio_of(&ep.world, t), &lang, slot)?;
        let action = bins.continuous(&d);
        outcome.actions = t + 1;
        match ep.step_action(&action) {
            Ok(true) => {
                outcome.success = true;
                break;
            }
            Ok(false) => {}
            Err(err) => {
                outcome.error = Some(err.to_string());
                break;
            }
        }
    }
    if !outcome.success && outcome.error.is_none() {
        outcome.success = ep.settle();
    }
    if let Some(f) = frames {
        renderer.render(&ep.world, &rig.front, &mut frame);
        f.push(frame.rgb.clone());
    }
    Ok(outcome)
}

/// `episodes` test episodes of one skill on `threads` workers.
#[allow(clippy::too_many_arguments)]
pub fn evaluate_skill(
    policy: &Policy,
    enc: &TextEncoder,
    sim: &SimConfig,
    skill: &str,
    episodes: usize,
    max_actions: usize,
    threads: usize,
    routing: Routing,
    oracle: Option<usize>,
) -> Result<SkillEval> {
    let spec = crate::sim::tasks::lookup(skill)?;
    let outs = crate::util::parallel_map(episodes, threads.max(1), &|e| {
        rollout(policy, enc, sim, spec, e, max_actions, routing, oracle, None)
    });
    let episodes: Vec<EpisodeOutcome> = outs.into_iter().collect::<Result<_>>()?;
    let ok = episodes.iter().filter(|o| o.success).count();
    Ok(SkillEval { skill: skill.to_string(), success: 100.0 * ok as f64 / episodes.len().max(1) as f64, episodes })
}
