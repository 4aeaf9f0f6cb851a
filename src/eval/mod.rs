//! Closed-loop evaluation: the policy drives the simulator keyframe by keyframe, as PerAct's
//! rollouts do. Per episode: build the scene of a test seed (never trained on: test seeds start
//! at 1,000,000 and episode `e` has variation `e mod variations`, as `nbagent demos --split test`),
//! then up to `max_actions` times: render the front RGB-D camera -> voxelise -> predict (argmax of
//! every head) -> execute with the keyframe executor, stopping at the first successful step or
//! at a refused action. After the last action the scene settles as in the demos. Episodes run
//! side by side on `threads` workers.

pub mod film;
pub mod metrics;
pub mod plots;
pub mod report;
pub mod stats;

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

/// Greedy action of one observation (the first pass of a coarse-to-fine policy).
pub fn act(
    policy: &Policy,
    voxels: &[f32],
    proprio: [f32; 4],
    lang: &crate::lang::Encoded,
    slot: Option<usize>,
) -> Result<DiscreteAction> {
    act_level(policy, voxels, proprio, lang, slot, 0)
}

/// The voxelisers a policy's passes read: the workspace grid and, with coarse-to-fine, the crop.
pub struct Voxelisers {
    pub coarse: VoxelGrid,
    fine: Option<VoxelGrid>,
}

impl Voxelisers {
    pub fn for_policy(cfg: &crate::config::ModelConfig) -> Result<Voxelisers> {
        let spec = GridSpec::rlbench(cfg.grid)?;
        Ok(Voxelisers { coarse: VoxelGrid::new(spec), fine: (cfg.levels() > 1).then(|| VoxelGrid::new(spec)) })
    }
}

/// What the policy does with one observation.
#[derive(Debug, Clone, Copy)]
pub struct Acted {
    /// The keyframe action to execute.
    pub action: crate::sim::KeyframeAction,
    /// The last pass's discrete output (on the crop's action grid with coarse-to-fine).
    pub last: DiscreteAction,
    /// Coarse-to-fine: the first pass's translation cell (workspace action grid) and the crop.
    pub coarse: Option<([usize; 3], GridSpec)>,
}

/// The greedy keyframe action for a world-frame point cloud: voxelise, predict, and with
/// coarse-to-fine crop around the first pass's translation cell and predict again; the
/// translation is the last pass's cell centre, the rotation and flags the last pass's.
pub fn act_points(
    policy: &Policy,
    vox: &mut Voxelisers,
    points: &[[f32; 3]],
    rgb: &[u8],
    proprio: [f32; 4],
    lang: &crate::lang::Encoded,
    slot: Option<usize>,
) -> Result<Acted> {
    let cfg = &policy.cfg;
    let bins = ActionBins::new(GridSpec::rlbench(cfg.action_grid())?);
    let d = act_level(policy, vox.coarse.voxelize(points, rgb)?, proprio, lang, slot, 0)?;
    let Some(fine) = vox.fine.as_mut() else {
        return Ok(Acted { action: bins.continuous(&d), last: d, coarse: None });
    };
    let c = bins.voxel_centre(d.voxel);
    let crop = GridSpec::around([c[0], c[1], c[2]], cfg.c2f_extent as f32, cfg.grid)?;
    let d1 = act_level(policy, fine.voxelize_crop(crop, points, rgb)?, proprio, lang, slot, 1)?;
    let fine_bins = ActionBins::new(GridSpec::new(crop.bounds, cfg.action_grid())?);
    Ok(Acted { action: fine_bins.continuous(&d1), last: d1, coarse: Some((d.voxel, crop)) })
}

/// Greedy action of pass `level` on its grid.
pub fn act_level(
    policy: &Policy,
    voxels: &[f32],
    proprio: [f32; 4],
    lang: &crate::lang::Encoded,
    slot: Option<usize>,
    level: usize,
) -> Result<DiscreteAction> {
    let cfg = &policy.cfg;
    let dev = Device::Cpu;
    let n = cfg.grid;
    let v = Tensor::from_slice(voxels, (1, CHANNELS, n, n, n), &dev)?;
    let p = Tensor::from_slice(&proprio, (1, 4), &dev)?;
    let l = Tensor::from_slice(&lang.tokens, (1, cfg.lang_len, crate::lang::DIM), &dev)?;
    let codes = slot.map(|h| Codes::new(&[h], &dev)).transpose()?;
    let out = policy.model.forward_level(&v, &p, &l, codes.as_ref(), None, level)?;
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
    film: Option<&mut film::Film>,
) -> Result<EpisodeOutcome> {
    let seed = TEST_SEED_BASE + e as u64;
    let variation = e % spec.variations;
    let mut ep = spec.episode(sim, seed, variation)?;
    let lang = enc.encode(&ep.instruction)?;
    let slot = slot_for(policy, routing, &lang.sentence, oracle);
    let rig = CameraRig::from_config(&sim.cameras);
    let mut renderer = Renderer::new();
    let mut frame = Frame::new(sim.cameras.width, sim.cameras.height);
    let mut vox = Voxelisers::for_policy(&policy.cfg)?;
    let mut film = film;
    let mut outcome = EpisodeOutcome {
        seed,
        variation,
        instruction: ep.instruction.clone(),
        success: false,
        actions: 0,
        error: None,
        slot,
    };
    let top = ep.instruction.clone();
    let white = [255, 255, 255];
    for t in 0..max_actions {
        renderer.render(&ep.world, &rig.front, &mut frame);
        let points = rig.front.world_points(&frame);
        let action = act_points(policy, &mut vox, &points, &frame.rgb, proprio_of(&ep.world, t), &lang, slot)?.action;
        outcome.actions = t + 1;
        let stepped = match film.as_deref_mut() {
            Some(f) => {
                let bottom = format!("action {} of at most {max_actions}", t + 1);
                f.shoot(&ep.world, &top, &bottom, white)?;
                let mut filmed = Ok(());
                let r = ep.step_action_watched(&action, &mut |w| {
                    if filmed.is_ok() {
                        filmed = f.watch(w, &top, &bottom);
                    }
                });
                filmed?;
                r
            }
            None => ep.step_action(&action),
        };
        match stepped {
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
        outcome.success = match film.as_deref_mut() {
            Some(f) => {
                let bottom = format!("settling after {} actions", outcome.actions);
                let mut filmed = Ok(());
                let ok = ep.settle_watched(&mut |w| {
                    if filmed.is_ok() {
                        filmed = f.watch(w, &top, &bottom);
                    }
                });
                filmed?;
                ok
            }
            None => ep.settle(),
        };
    }
    if let Some(f) = film {
        let (text, ink) = match (&outcome.error, outcome.success) {
            (_, true) => (format!("success after {} actions", outcome.actions), [90, 230, 90]),
            (Some(e), false) => (format!("failed at action {}: {e}", outcome.actions), [255, 110, 90]),
            (None, false) => (format!("failed: not done after {} actions", outcome.actions), [255, 110, 90]),
        };
        f.shoot(&ep.world, &top, &text, ink)?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;
    use crate::train::data::{to_batch, Batcher, SkillData, TrainEpisode};

    /// Coarse-to-fine on recorded data: a training sample's crop lies within `extent / 4` of its
    /// target along each axis, holds the target's cell on its own action grid and the observed
    /// points around it (xyz relative to its centre), batches into a second grid; at inference the
    /// crop is centred on the first pass's cell and the action lies inside it.
    #[test]
    fn c2f_crops_hold_their_targets_and_the_second_pass_acts_inside_its_crop() {
        let sim = SimConfig::default_preset();
        let spec = crate::sim::tasks::lookup("pick_up_cup").unwrap();
        let (ep, _) = crate::data::record::record_expert(spec, &sim, 3, 1, false).unwrap();
        let te = TrainEpisode::from_episode(&ep, std::path::Path::new("mem")).unwrap();
        let data = SkillData { skill: "pick_up_cup".into(), episodes: vec![te] };
        let cfg = ModelConfig { c2f_extent: 0.32, ..ModelConfig::tiny() };
        let enc = crate::lang::tests::encoder();
        let mut batcher = Batcher::new(cfg.grid, cfg.action_grid()).unwrap().with_crops(cfg.c2f_extent);
        let mut rng = crate::util::rng_for(5, "c2f-test");
        let n = cfg.grid;
        let nn = n * n * n;
        let mut samples = Vec::new();
        for _ in 0..6 {
            let s = batcher.sample(&mut rng, &data, 0, None, enc).unwrap();
            let f = s.fine.as_ref().expect("a crop per sample");
            let res = f.crop.resolution();
            assert!((res - 0.02).abs() < 1e-6, "16 voxels over 0.32 m");
            let fine_bins = ActionBins::new(f.crop);
            let want = ActionBins::new(batcher.action).continuous(&s.target).position;
            let got = fine_bins.continuous(&f.target).position;
            let centre: Vec<f32> = (0..3).map(|i| f.crop.bounds[i] + 0.16).collect();
            for i in 0..3 {
                // the coarse target is a 6.25 cm cell's centre, the fine one a 2 cm cell's
                assert!((got[i] - want[i]).abs() <= 0.0625 / 2.0 + 0.01 + 1e-4, "axis {i}: {got:?} vs {want:?}");
                assert!((got[i] - centre[i]).abs() <= 0.08 + 0.01 + 1e-4, "axis {i}: target beyond the jitter");
            }
            let occupied = (0..nn).filter(|&v| f.voxels[9 * nn + v] == 1.0).count();
            assert!(occupied > 0, "the crop around a target sees the scene");
            for v in (0..nn).filter(|&v| f.voxels[9 * nn + v] == 1.0) {
                for c in 0..3 {
                    assert!(f.voxels[c * nn + v].abs() <= 0.16 + 1e-5, "xyz relative to the crop's centre");
                }
            }
            samples.push(s);
        }
        let batch = to_batch(samples, n, cfg.action_grid(), cfg.lang_len, &Device::Cpu).unwrap();
        let (fv, ft) = batch.fine.as_ref().expect("a batch of crops");
        assert_eq!(fv.dims(), &[6, CHANNELS, n, n, n]);
        assert_eq!(ft.voxel.dims(), &[6]);

        // acting: the crop is centred on the first pass's cell, the action inside the crop
        let policy = Policy::new(&cfg, false, 2).unwrap();
        let mut vox = Voxelisers::for_policy(&cfg).unwrap();
        let o = &data.episodes[0].obs[0];
        let pts = data.episodes[0].points(o);
        let lang = enc.encode(&data.episodes[0].instruction).unwrap();
        let acted = act_points(&policy, &mut vox, &pts, &o.rgb, [1.0, 0.04, 0.04, 0.0], &lang, None).unwrap();
        let (cell, crop) = acted.coarse.expect("two passes");
        let c = ActionBins::new(GridSpec::rlbench(cfg.action_grid()).unwrap()).voxel_centre(cell);
        for i in 0..3 {
            assert!((crop.bounds[i] + 0.16 - c[i]).abs() < 1e-5, "the crop is centred on the first pass's cell");
            let x = acted.action.position[i];
            assert!(x > crop.bounds[i] && x < crop.bounds[3 + i], "the action lies in the crop");
        }
        assert_eq!(act(&policy, vox.coarse.grid(), [1.0, 0.04, 0.04, 0.0], &lang, None).unwrap().voxel, cell);
        // a one-pass policy acts with its first pass alone
        let one = Policy::new(&ModelConfig::tiny(), false, 2).unwrap();
        let mut vox1 = Voxelisers::for_policy(&one.cfg).unwrap();
        let a1 = act_points(&one, &mut vox1, &pts, &o.rgb, [1.0, 0.04, 0.04, 0.0], &lang, None).unwrap();
        assert!(a1.coarse.is_none());
        assert_eq!(a1.last, act(&one, vox1.coarse.grid(), [1.0, 0.04, 0.04, 0.0], &lang, None).unwrap());
    }
}
