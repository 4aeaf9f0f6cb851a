//! The skills of the two suites, one file per skill, registered in one table (`ALL`).
//!
//! Each skill gives a scene builder `(world, rng, variation) -> Box<dyn Task>` that randomises
//! placement as RLBench does, every RLBench language template for the variation, a success
//! test on simulator state (checked after every physics step) and a scripted expert that
//! emits keyframe actions for the keyframe executor. Facts per task (objects, joints,
//! thresholds, templates) follow `reference/peract-rlbench-notes.md` section 6.

pub mod common;

pub mod close_microwave;
pub mod meat_off_grill;
pub mod open_grill;
pub mod open_wine_bottle;
pub mod pick_up_cup;
pub mod turn_tap;

use super::executor::{Control, ExecError, Executor, KeyframeAction};
use super::scene::SceneError;
use super::world::World;
use crate::config::SimConfig;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Suite {
    Kitchen,
    LivingRoom,
}

impl Suite {
    pub fn name(self) -> &'static str {
        match self {
            Suite::Kitchen => "kitchen",
            Suite::LivingRoom => "living_room",
        }
    }
    pub fn parse(s: &str) -> Option<Suite> {
        match s {
            "kitchen" => Some(Suite::Kitchen),
            "living_room" | "living-room" | "living" => Some(Suite::LivingRoom),
            _ => None,
        }
    }
}

/// One episode of a skill, as built into a world.
pub trait Task {
    /// Every language template of this variation, filled in (RLBench's `init_episode`).
    fn instructions(&self) -> Vec<String>;
    /// Per-step rules of the task (e.g. a cap that comes free past 150 degrees); runs after
    /// every physics step, before the success test.
    fn step(&mut self, _world: &mut World) {}
    /// The success test on simulator state.
    fn success(&mut self, world: &World) -> bool;
    /// The scripted expert's keyframes, computed from the scene as built.
    fn expert(&self, world: &World) -> Vec<KeyframeAction>;
}

pub type BuildTask = fn(&mut World, &mut ChaCha8Rng, usize) -> Box<dyn Task>;

pub struct SkillSpec {
    /// RLBench's task name.
    pub name: &'static str,
    pub suite: Suite,
    /// The paper's skill ID within its suite (1-based, Tab. "Skill Details").
    pub id: usize,
    pub variations: usize,
    /// The paper's average keyframe count over 20 training episodes.
    pub paper_keyframes: f32,
    pub build: BuildTask,
}

/// Every skill, in suite order and the paper's ID order.
pub const ALL: &[SkillSpec] = &[
    skill(
        "close_microwave",
        Suite::Kitchen,
        1,
        1,
        2.3,
        close_microwave::build,
    ),
    skill(
        "meat_off_grill",
        Suite::Kitchen,
        2,
        2,
        6.0,
        meat_off_grill::build,
    ),
    skill("open_grill", Suite::Kitchen, 3, 1, 4.5, open_grill::build),
    skill(
        "open_wine_bottle",
        Suite::Kitchen,
        4,
        1,
        3.3,
        open_wine_bottle::build,
    ),
    skill(
        "pick_up_cup",
        Suite::Kitchen,
        5,
        20,
        3.8,
        pick_up_cup::build,
    ),
    skill("turn_tap", Suite::Kitchen, 6, 2, 3.0, turn_tap::build),
];

const fn skill(
    name: &'static str,
    suite: Suite,
    id: usize,
    variations: usize,
    paper_keyframes: f32,
    build: BuildTask,
) -> SkillSpec {
    SkillSpec {
        name,
        suite,
        id,
        variations,
        paper_keyframes,
        build,
    }
}

pub fn lookup(name: &str) -> Result<&'static SkillSpec, SceneError> {
    ALL.iter()
        .find(|s| s.name == name)
        .ok_or_else(|| SceneError::UnknownSkill {
            name: name.to_string(),
            allowed: ALL.iter().map(|s| s.name).collect::<Vec<_>>().join(", "),
        })
}

pub fn suite(suite: Suite) -> impl Iterator<Item = &'static SkillSpec> {
    ALL.iter().filter(move |s| s.suite == suite)
}

/// Physics steps the scene settles for after it is built, before the episode starts.
pub const SETTLE_STEPS: usize = 30;
/// Physics steps after the last keyframe during which success may still arrive (objects
/// falling into a bin after release).
pub const TAIL_STEPS: usize = 60;

/// A built episode: the world, the task and the instruction it was given.
pub struct Episode {
    pub world: World,
    pub task: Box<dyn Task>,
    pub instruction: String,
    pub skill: &'static SkillSpec,
    pub variation: usize,
    pub seed: u64,
}

impl SkillSpec {
    /// Build an episode from a seed (scene placement and instruction both follow the seed).
    pub fn episode(
        &'static self,
        cfg: &SimConfig,
        seed: u64,
        variation: usize,
    ) -> Result<Episode, SceneError> {
        if variation >= self.variations {
            return Err(SceneError::BadVariation {
                skill: self.name.to_string(),
                variation,
                count: self.variations,
            });
        }
        let mut world = World::new(cfg);
        let mut rng = crate::util::rng_for(seed, &format!("scene/{}/{variation}", self.name));
        let mut task = (self.build)(&mut world, &mut rng, variation);
        for _ in 0..SETTLE_STEPS {
            world.step();
            task.step(&mut world);
        }
        let all = task.instructions();
        let instruction = all[rng.random_range(0..all.len())].clone();
        Ok(Episode {
            world,
            task,
            instruction,
            skill: self,
            variation,
            seed,
        })
    }
}

/// How an episode ended.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeResult {
    pub success: bool,
    /// Keyframe actions executed (the one that reached success included).
    pub keyframes: usize,
    pub steps: u64,
    /// The executor's refusal, if an action was refused.
    pub error: Option<ExecError>,
}

impl Episode {
    /// Run keyframe actions, checking success after every step; `record` sees every step.
    /// With `stop_on_success` the episode ends at the first successful step (closed-loop
    /// evaluation, as PerAct's rollouts); without it every action runs and success is judged
    /// at the end (RLBench's `get_demo`, which is how the experts' demonstrations are made).
    pub fn run_actions(
        &mut self,
        actions: &[KeyframeAction],
        stop_on_success: bool,
        record: &mut dyn FnMut(&World, &KeyframeAction),
    ) -> EpisodeResult {
        let start = self.world.steps;
        let task = &mut self.task;
        let mut done = false;
        let mut executed = 0;
        for a in actions {
            executed += 1;
            let r = Executor::execute(&mut self.world, a, &mut |w| {
                task.step(w);
                record(w, a);
                let ok = task.success(w);
                if ok && stop_on_success {
                    done = true;
                    Control::Stop
                } else {
                    Control::Continue
                }
            });
            if let Err(e) = r {
                return EpisodeResult {
                    success: false,
                    keyframes: executed,
                    steps: self.world.steps - start,
                    error: Some(e),
                };
            }
            if done {
                break;
            }
        }
        if !done {
            if task.success(&self.world) {
                done = true;
            }
        }
        if !done {
            for _ in 0..TAIL_STEPS {
                self.world.step();
                task.step(&mut self.world);
                if task.success(&self.world) {
                    done = true;
                    break;
                }
            }
        }
        EpisodeResult {
            success: done,
            keyframes: executed,
            steps: self.world.steps - start,
            error: None,
        }
    }

    /// Run the scripted expert to its last keyframe (a demonstration).
    pub fn run_expert(&mut self, record: &mut dyn FnMut(&World, &KeyframeAction)) -> EpisodeResult {
        let actions = self.task.expert(&self.world);
        self.run_actions(&actions, false, record)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Expert success, mean keyframes and do-nothing success over `seeds` seeds of every variation.
    pub(crate) fn check_skill(name: &str, seeds: std::ops::Range<u64>) {
        let cfg = SimConfig::default_preset();
        let spec = lookup(name).unwrap();
        for v in 0..spec.variations {
            let mut ok = 0;
            let mut kf = 0;
            let mut fails = Vec::new();
            for seed in seeds.clone() {
                let mut ep = spec.episode(&cfg, seed, v).unwrap();
                let r = ep.run_expert(&mut |_, _| {});
                if r.success {
                    ok += 1;
                } else {
                    fails.push((seed, r.error.map(|e| e.to_string())));
                }
                kf += r.keyframes;
                let mut idle = spec.episode(&cfg, seed, v).unwrap();
                assert!(
                    !idle.run_actions(&[], true, &mut |_, _| {}).success,
                    "{name} v{v} seed {seed}: succeeds doing nothing"
                );
            }
            let n = seeds.end - seeds.start;
            eprintln!(
                "{name} v{v}: expert {ok}/{n}, mean keyframes {:.2}",
                kf as f32 / n as f32
            );
            assert_eq!(ok, n as usize, "{name} v{v}: expert failed on {fails:?}");
        }
    }

    #[test]
    fn close_microwave_expert_and_idle() {
        check_skill("close_microwave", 0..3);
    }

    #[test]
    fn meat_off_grill_expert_and_idle() {
        check_skill("meat_off_grill", 0..3);
    }

    #[test]
    fn open_grill_expert_and_idle() {
        check_skill("open_grill", 0..3);
    }

    #[test]
    fn open_wine_bottle_expert_and_idle() {
        check_skill("open_wine_bottle", 0..3);
    }

    #[test]
    fn pick_up_cup_expert_and_idle() {
        check_skill("pick_up_cup", 0..1);
    }

    #[test]
    fn turn_tap_expert_and_idle() {
        check_skill("turn_tap", 0..3);
    }
}
