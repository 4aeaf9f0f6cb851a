//! Closed-loop evaluation: the policy drives the simulator keyframe by keyframe, as PerAct's
//! rollouts do. Per episode: build the scene of a test seed (never trained on: test seeds start
//! at 1,000,000 and episode `e` has variation `e mod variations`, as `nbagent demos --split test`),
//! then up to `max_actions` times: render the front RGB-D camera -> voxelise -> predict (argmax of
//! every head) -> execute with the keyframe executor, stopping at the first successful step or
//! at a refused action. After the last action the scene settles as in the demos. Episodes run
//! side by side on `threads` workers.

mod curves;
pub mod film;
pub mod metrics;
pub mod paired;
pub mod plots;
pub mod records;
pub mod report;
pub mod routing;
pub mod stats;

use crate::config::setting::Routing;
use crate::config::SimConfig;
use crate::lang::TextEncoder;
use crate::model::input::Observer;
use crate::model::policy::Policy;
use crate::sim::tasks::SkillSpec;
use crate::sim::{CameraRig, Frame, Renderer};
use anyhow::Result;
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
    let mut observer = Observer::for_model(&policy.cfg)?;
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
        let open = ep.world.gripper.open_amount();
        let obs = policy.observe_frame(&mut observer, &frame, &points, open, t, lang.clone())?;
        let action = policy.act(&obs, slot)?.action;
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
    use crate::train::data::TrainEpisode;

    /// Training and evaluation observe through the same `model::input::Observer`: the first pair
    /// of a recorded demonstration (its frame at step 0, read back from the episode file's depth
    /// and camera) and the evaluation's render of the same scene before its first action give the
    /// same proprio and, up to the camera pose's round trip through a 4x4 matrix, the same voxels.
    #[test]
    fn evaluation_observes_the_first_step_as_training_does() {
        let sim = SimConfig::default_preset();
        let spec = crate::sim::tasks::lookup("pick_up_cup").unwrap();
        let (ep, _) = crate::data::record::record_expert(spec, &sim, 3, 1, false).unwrap();
        let te = TrainEpisode::from_episode(&ep, std::path::Path::new("mem")).unwrap();
        let cfg = ModelConfig::tiny();
        let enc = crate::lang::tests::encoder();
        let lang = enc.encode(&te.instruction).unwrap();
        let pair = te.pairs[0];
        assert_eq!((pair.obs_step, pair.t), (0, 0));
        let o = &te.obs[0];
        assert_eq!(o.step, 0);
        let mut observer = Observer::for_model(&cfg).unwrap();
        let trained = observer.observe(&te.points(o), &o.rgb, pair.open_amount, pair.t, lang.clone()).unwrap();

        let live = spec.episode(&sim, 3, 1).unwrap();
        let rig = CameraRig::from_config(&sim.cameras);
        let mut frame = Frame::new(sim.cameras.width, sim.cameras.height);
        Renderer::new().render(&live.world, &rig.front, &mut frame);
        let points = rig.front.world_points(&frame);
        let evaluated = observer.observe(&points, &frame.rgb, live.world.gripper.open_amount(), 0, lang).unwrap();

        assert_eq!(trained.proprio, evaluated.proprio);
        let n3 = cfg.grid.pow(3);
        let occupied = |v: &[f32]| (0..n3).filter(|&i| v[9 * n3 + i] == 1.0).collect::<Vec<_>>();
        let (a, b) = (occupied(&trained.voxels), occupied(&evaluated.voxels));
        assert!(a.len() > 20, "the scene fills voxels");
        let differ = a.iter().filter(|i| !b.contains(i)).count() + b.iter().filter(|i| !a.contains(i)).count();
        assert!(differ * 100 <= a.len(), "{differ} of {} occupied voxels differ", a.len());
    }
}
