//! The skills of the two suites, one file per skill, registered in one table (`ALL`).
//!
//! Each skill gives a scene builder `(world, rng, variation) -> Box<dyn Task>` that randomises
//! placement as RLBench does, every RLBench language template for the variation, a success
//! test on simulator state (checked after every physics step) and a scripted expert that
//! emits keyframe actions for the keyframe executor. Facts per task (objects, joints,
//! thresholds, templates) follow `reference/peract-rlbench-notes.md` section 6.

pub mod common;

pub mod close_door;
pub mod close_laptop_lid;
pub mod close_microwave;
pub mod hang_frame;
pub mod lamp_on;
pub mod meat_off_grill;
pub mod open_drawer;
pub mod open_grill;
pub mod open_window;
pub mod open_wine_bottle;
pub mod pick_up_cup;
pub mod place_wine;
pub mod push_buttons;
pub mod put_item_in_drawer;
pub mod put_knife;
pub mod put_rubbish_in_bin;
pub mod stack_wine;
pub mod sweep_to_dustpan;
pub mod take_plate;
pub mod take_usb_out;
pub mod turn_tap;
pub mod water_plants;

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
    /// The version of the skill's scene and expert, recorded in its episodes: raised when they
    /// change, so that episodes of the old scene are refused (those of other skills stay valid).
    pub scene: u32,
}

/// Every skill, in suite order and the paper's ID order.
pub const ALL: &[SkillSpec] = &[
    skill("close_microwave", Suite::Kitchen, 1, 1, 2.3, close_microwave::build),
    skill("meat_off_grill", Suite::Kitchen, 2, 2, 6.0, meat_off_grill::build),
    skill("open_grill", Suite::Kitchen, 3, 1, 4.5, open_grill::build),
    skill("open_wine_bottle", Suite::Kitchen, 4, 1, 3.3, open_wine_bottle::build),
    skill("pick_up_cup", Suite::Kitchen, 5, 20, 3.8, pick_up_cup::build),
    skill("turn_tap", Suite::Kitchen, 6, 2, 3.0, turn_tap::build),
    skill("place_wine_at_rack_location", Suite::Kitchen, 7, 3, 6.1, place_wine::build),
    skill("put_knife_on_chopping_board", Suite::Kitchen, 8, 1, 5.1, put_knife::build),
    skill("stack_wine", Suite::Kitchen, 9, 1, 7.4, stack_wine::build),
    skill("take_plate_off_colored_dish_rack", Suite::Kitchen, 10, 3, 6.3, take_plate::build),
    skill("close_door", Suite::LivingRoom, 1, 1, 4.8, close_door::build),
    skill("close_laptop_lid", Suite::LivingRoom, 2, 1, 6.0, close_laptop_lid::build),
    rescened(skill("hang_frame_on_hanger", Suite::LivingRoom, 3, 1, 5.3, hang_frame::build)),
    skill("lamp_on", Suite::LivingRoom, 4, 1, 3.5, lamp_on::build),
    skill("open_drawer", Suite::LivingRoom, 5, 3, 4.8, open_drawer::build),
    skill("open_window", Suite::LivingRoom, 6, 1, 6.0, open_window::build),
    skill("push_buttons", Suite::LivingRoom, 7, push_buttons::VARIATIONS, 4.8, push_buttons::build),
    skill("put_item_in_drawer", Suite::LivingRoom, 8, 3, 14.3, put_item_in_drawer::build),
    skill("put_rubbish_in_bin", Suite::LivingRoom, 9, 1, 5.0, put_rubbish_in_bin::build),
    skill("sweep_to_dustpan_of_size", Suite::LivingRoom, 10, 2, 6.2, sweep_to_dustpan::build),
    rescened(skill("take_usb_out_of_computer", Suite::LivingRoom, 11, 1, 3.3, take_usb_out::build)),
    rescened(skill("water_plants", Suite::LivingRoom, 12, 1, 6.3, water_plants::build)),
];

const fn skill(
    name: &'static str,
    suite: Suite,
    id: usize,
    variations: usize,
    paper_keyframes: f32,
    build: BuildTask,
) -> SkillSpec {
    SkillSpec { name, suite, id, variations, paper_keyframes, build, scene: 1 }
}

/// A skill whose scene changed since episode format 2: version 2 (docs/simulator.md).
const fn rescened(s: SkillSpec) -> SkillSpec {
    SkillSpec { scene: 2, ..s }
}

pub fn lookup(name: &str) -> Result<&'static SkillSpec, SceneError> {
    ALL.iter().find(|s| s.name == name).ok_or_else(|| SceneError::UnknownSkill {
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
    pub fn episode(&'static self, cfg: &SimConfig, seed: u64, variation: usize) -> Result<Episode, SceneError> {
        if variation >= self.variations {
            return Err(SceneError::BadVariation { skill: self.name.to_string(), variation, count: self.variations });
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
        Ok(Episode { world, task, instruction, skill: self, variation, seed })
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
        if !done && task.success(&self.world) {
            done = true;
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
        EpisodeResult { success: done, keyframes: executed, steps: self.world.steps - start, error: None }
    }

    /// Closed loop, one action at a time: run `a`, stopping at the first successful step.
    /// `Ok(true)` on success; an executor refusal is returned as the error (the episode ends).
    pub fn step_action(&mut self, a: &KeyframeAction) -> Result<bool, ExecError> {
        self.step_action_watched(a, &mut |_| {})
    }

    /// `step_action`, calling `watch` after every physics step (e.g. to film the motion between
    /// keyframes); watching changes nothing in the world.
    pub fn step_action_watched(
        &mut self,
        a: &KeyframeAction,
        watch: &mut dyn FnMut(&World),
    ) -> Result<bool, ExecError> {
        let task = &mut self.task;
        let mut done = false;
        Executor::execute(&mut self.world, a, &mut |w| {
            task.step(w);
            watch(w);
            if task.success(w) {
                done = true;
                Control::Stop
            } else {
                Control::Continue
            }
        })?;
        Ok(done || task.success(&self.world))
    }

    /// After the last closed-loop action: let the scene settle for `TAIL_STEPS`, checking success.
    pub fn settle(&mut self) -> bool {
        self.settle_watched(&mut |_| {})
    }

    /// `settle`, calling `watch` after every physics step.
    pub fn settle_watched(&mut self, watch: &mut dyn FnMut(&World)) -> bool {
        for _ in 0..TAIL_STEPS {
            self.world.step();
            self.task.step(&mut self.world);
            watch(&self.world);
            if self.task.success(&self.world) {
                return true;
            }
        }
        false
    }

    /// A random policy: `n` keyframes uniform over the workspace, random rotations, gripper
    /// and collision flags (the control that the success tests are not trivially true).
    pub fn random_actions(rng: &mut ChaCha8Rng, n: usize) -> Vec<KeyframeAction> {
        use super::{Rotation, Vector, WORKSPACE_MAX, WORKSPACE_MIN};
        (0..n)
            .map(|_| {
                let p = Vector::new(
                    rng.random_range(WORKSPACE_MIN[0]..WORKSPACE_MAX[0]),
                    rng.random_range(WORKSPACE_MIN[1]..WORKSPACE_MAX[1]),
                    rng.random_range(WORKSPACE_MIN[2]..WORKSPACE_MAX[2]),
                );
                let q = Rotation::from_xyzw(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                );
                KeyframeAction::new(p, q.normalize(), rng.random_bool(0.5), rng.random_bool(0.5))
            })
            .collect()
    }

    /// The scripted expert's keyframe actions from the current scene (without running them).
    pub fn expert_actions(&self) -> Vec<KeyframeAction> {
        self.task.expert(&self.world)
    }

    /// Run the scripted expert to its last keyframe (a demonstration).
    pub fn run_expert(&mut self, record: &mut dyn FnMut(&World, &KeyframeAction)) -> EpisodeResult {
        let actions = self.task.expert(&self.world);
        self.run_actions(&actions, false, record)
    }
}

/// Every skill `setting` names is one of [`ALL`] (the config layer knows no skills).
pub fn check_setting(setting: &crate::config::Setting) -> Result<(), crate::config::ConfigError> {
    let src = crate::config::Source(std::path::PathBuf::from(format!("setting {}", setting.name)));
    for (i, st) in setting.stages.iter().enumerate() {
        for sk in &st.skills {
            if lookup(sk).is_err() {
                let names: Vec<&str> = ALL.iter().map(|s| s.name).collect();
                return Err(src.invalid(
                    &format!("stages[{i}].skills"),
                    format!("{sk:?}"),
                    &format!("a skill name: {}", names.join(", ")),
                ));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Expert success, mean keyframes and do-nothing success over `seeds` seeds of every variation.
    fn check_skill(spec: &'static SkillSpec, seeds: std::ops::Range<u64>) {
        let cfg = SimConfig::default_preset();
        for v in 0..spec.variations {
            let mut fails = Vec::new();
            for seed in seeds.clone() {
                let mut ep = spec.episode(&cfg, seed, v).unwrap();
                let r = ep.run_expert(&mut |_, _| {});
                if !r.success {
                    fails.push((seed, r.error.map(|e| e.to_string())));
                }
                let mut idle = spec.episode(&cfg, seed, v).unwrap();
                assert!(
                    !idle.run_actions(&[], true, &mut |_, _| {}).success,
                    "{} v{v} seed {seed}: succeeds doing nothing",
                    spec.name
                );
            }
            assert!(fails.is_empty(), "{} v{v}: expert failed on {fails:?}", spec.name);
        }
    }

    #[test]
    fn every_skill_expert_succeeds_and_idle_fails() {
        for spec in ALL {
            let seeds = if spec.variations > 3 { 0..1 } else { 0..3 };
            check_skill(spec, seeds);
        }
    }

    #[test]
    fn random_policy_almost_never_succeeds() {
        let cfg = SimConfig::default_preset();
        let (mut ok, mut n) = (0, 0);
        for spec in ALL {
            for seed in 0..3u64 {
                let v = seed as usize % spec.variations;
                let mut ep = spec.episode(&cfg, seed, v).unwrap();
                let mut rng = crate::util::rng_for(seed, "test-random-policy");
                let acts = Episode::random_actions(&mut rng, 25);
                ok += usize::from(ep.run_actions(&acts, true, &mut |_, _| {}).success);
                n += 1;
            }
        }
        assert!(ok * 10 <= n, "random policy succeeded in {ok}/{n} episodes");
    }

    #[test]
    fn table_is_complete_and_consistent() {
        let kitchen: Vec<_> = suite(Suite::Kitchen).collect();
        assert_eq!(kitchen.len(), 10);
        for (i, s) in kitchen.iter().enumerate() {
            assert_eq!(s.id, i + 1, "{} out of the paper's order", s.name);
        }
        let variations: usize = kitchen.iter().map(|s| s.variations).sum();
        assert_eq!(variations, 1 + 2 + 1 + 1 + 20 + 2 + 3 + 1 + 1 + 3);
        let living: Vec<_> = suite(Suite::LivingRoom).collect();
        assert_eq!(living.len(), 12);
        for (i, s) in living.iter().enumerate() {
            assert_eq!(s.id, i + 1, "{} out of the paper's order", s.name);
        }
        // the paper's 69 variations over the two suites
        assert_eq!(ALL.iter().map(|s| s.variations).sum::<usize>(), 69);
        let cfg = SimConfig::default_preset();
        for s in ALL {
            let ep = s.episode(&cfg, 0, 0).unwrap();
            let all = ep.task.instructions();
            assert!(all.contains(&ep.instruction));
            assert!(all.iter().all(|t| !t.contains("%s")), "{}: unfilled template", s.name);
        }
    }

    /// A demonstration must follow from what the camera sees: the round cup and cap get one
    /// grasp yaw in every scene (the cup's on its camera side, +x), and the half-turn-symmetric
    /// knife block a yaw taken modulo half a turn (format `nbagent-episode-2`).
    #[test]
    fn experts_choose_what_the_scene_shows() {
        let cfg = SimConfig::default_preset();
        let first = |name: &str, seed: u64| {
            let spec = lookup(name).unwrap();
            let ep = spec.episode(&cfg, seed, seed as usize % spec.variations).unwrap();
            (ep.task.expert(&ep.world)[0], ep)
        };
        for name in ["pick_up_cup", "open_wine_bottle"] {
            let yaws: Vec<f32> = (0..6).map(|s| common::yaw_of(first(name, s).0.rotation)).collect();
            assert!(yaws.iter().all(|y| (y - yaws[0]).abs() < 1e-5), "{name}: grasp yaws {yaws:?}");
        }
        for seed in 0..6 {
            let (a, ep) = first("pick_up_cup", seed);
            let cup = ep.world.body_pose(ep.world.graspable[0]).translation;
            assert!(a.position.x > cup.x + 0.02, "seed {seed}: the grasp is not on the camera side of the cup");
        }
        // top_down(y) has yaw_of = y + pi, and the grasp is top_down(knife yaw + pi / 2): the
        // knife yaw it was taken for must lie in [-pi/2, pi/2), where half the seeds' blocks
        // (drawn in +-pi) do not
        let pi = std::f32::consts::PI;
        let knife_yaws: Vec<f32> = (0..16)
            .map(|s| {
                let g = common::yaw_of(first("put_knife_on_chopping_board", s).0.rotation) - 1.5 * pi;
                (g + pi).rem_euclid(2.0 * pi) - pi
            })
            .collect();
        assert!(knife_yaws.iter().all(|y| y.abs() <= pi / 2.0 + 1e-4), "knife yaws {knife_yaws:?}");
        assert!(knife_yaws.iter().any(|y| y.abs() > 0.3), "the block's yaw varies: {knife_yaws:?}");
        let h = put_knife::half_turn_yaw;
        for y in [-3.0f32, -1.6, -0.4, 0.0, 1.2, 1.5, 2.9] {
            assert!((-std::f32::consts::FRAC_PI_2..std::f32::consts::FRAC_PI_2).contains(&h(y)), "{y}");
            assert!((h(y) - h(y + std::f32::consts::PI)).abs() < 1e-5, "{y} and half a turn on");
        }
    }

    #[test]
    fn episodes_follow_the_seed() {
        let cfg = SimConfig::default_preset();
        let spec = lookup("pick_up_cup").unwrap();
        let a = spec.episode(&cfg, 5, 3).unwrap();
        let b = spec.episode(&cfg, 5, 3).unwrap();
        let c = spec.episode(&cfg, 6, 3).unwrap();
        assert_eq!(a.world.state_bits(), b.world.state_bits());
        assert_eq!(a.instruction, b.instruction);
        assert_ne!(a.world.state_bits(), c.world.state_bits());
        // variation 3 is RLBench's fourth colour
        assert!(a.instruction.contains(common::COLORS[3].0), "{}", a.instruction);
    }
}
