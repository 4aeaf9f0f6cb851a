//! Experiment settings (`configs/settings/*.toml`): which skills are learned in which stage, with
//! which method, model and training schedule.

use super::{check_range, parse_toml, ConfigError, ModelConfig, Source};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The built-in settings, by name (`--setting NAME`); a path to a TOML file also works.
pub const PRESETS: &[(&str, &str)] = &[
    ("kitchen-joint", include_str!("../../configs/settings/kitchen-joint.toml")),
    ("living-joint", include_str!("../../configs/settings/living-joint.toml")),
    ("kitchen-5-5", include_str!("../../configs/settings/kitchen-5-5.toml")),
    ("kitchen-5-1", include_str!("../../configs/settings/kitchen-5-1.toml")),
    ("living-6-3", include_str!("../../configs/settings/living-6-3.toml")),
    ("living-6-2", include_str!("../../configs/settings/living-6-2.toml")),
    ("long-5-1x12", include_str!("../../configs/settings/long-5-1x12.toml")),
];

/// The paper's setting names, each naming one built-in setting: Kitchen's 5-5 and 5-1 (10
/// skills), Living Room's 6-3 and 6-2 (12 skills), and the long run.
pub const ALIASES: &[(&str, &str)] = &[
    ("5-5", "kitchen-5-5"),
    ("5-1", "kitchen-5-1"),
    ("6-3", "living-6-3"),
    ("6-2", "living-6-2"),
    ("long", "long-5-1x12"),
];

/// The built-in setting a name or alias names, if any.
pub fn preset_name(name: &str) -> Option<&'static str> {
    let name = ALIASES.iter().find(|(a, _)| *a == name).map_or(name, |(_, n)| n);
    PRESETS.iter().find(|(n, _)| *n == name).map(|(n, _)| *n)
}

/// The built-in model sizes, by name (`model = "cpu"`); a path to a TOML file also works.
pub const MODELS: &[(&str, &str)] = &[
    ("tiny", include_str!("../../configs/model/tiny.toml")),
    ("cpu", include_str!("../../configs/model/cpu.toml")),
    ("paper", include_str!("../../configs/model/paper.toml")),
    ("cpu-lifted", include_str!("../../configs/model/cpu-lifted.toml")),
    ("cpu-rank16", include_str!("../../configs/model/cpu-rank16.toml")),
];

/// Closed-loop evaluation after each stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalConfig {
    /// Test episodes per skill (paper: 25).
    #[serde(default = "default_eval_episodes")]
    pub episodes: usize,
    /// Keyframe actions per episode at most (paper: 25).
    #[serde(default = "default_eval_episodes")]
    pub max_actions: usize,
    /// Evaluate every skill of the setting after every stage (the full matrix), not only the
    /// skills seen so far.
    #[serde(default = "default_true")]
    pub all_skills: bool,
}

fn default_eval_episodes() -> usize {
    25
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig { episodes: 25, max_actions: 25, all_skills: true }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Schedule {
    Constant,
    /// Linear warm-up, then cosine decay to 0 at the end of the stage.
    Cosine,
}

/// How SEP's skill code is found: the skill bank over the instruction (the paper), or the skill's
/// index (an oracle control, never used at evaluation unless asked for).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Routing {
    Bank,
    Oracle,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub batch: usize,
    pub lr: f64,
    #[serde(default = "default_warmup")]
    pub warmup: u64,
    #[serde(default = "default_schedule")]
    pub schedule: Schedule,
    /// Global gradient-norm clip; 0 turns it off.
    #[serde(default = "default_clip")]
    pub clip_norm: f64,
    /// SE(3) augmentation of every sample (PerAct's).
    #[serde(default = "default_true")]
    pub augment: bool,
    /// Its largest shift per axis, m (PerAct: 0.125).
    #[serde(default = "default_shift")]
    pub augment_shift: f64,
    /// Its largest yaw, degrees, a multiple of 5 (PerAct: 45).
    #[serde(default = "default_yaw")]
    pub augment_yaw: i32,
    #[serde(default = "default_log_every")]
    pub log_every: u64,
    #[serde(default = "default_checkpoint_every")]
    pub checkpoint_every: u64,
    /// Which keyframes the training pairs target: `all` (PerAct's rule, the default) or
    /// `no-rests` (without the keyframes that move nothing; docs/training.md "Keyframe rests").
    #[serde(default, skip_serializing_if = "KeyframeRule::is_default")]
    pub keyframes: KeyframeRule,
}

/// Which keyframes training targets (`[train] keyframes`): PerAct's rule as discovered (`all`, the
/// default), or without its rests (`no-rests`, issue 28's lever: a keyframe that moves the gripper
/// under 5 mm and 2 degrees from the one before and leaves its fingers' state, `data::keyframes`).
/// Recorded episodes keep every keyframe either way.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum KeyframeRule {
    #[default]
    All,
    NoRests,
}

impl KeyframeRule {
    pub fn is_default(&self) -> bool {
        *self == KeyframeRule::All
    }
}

fn default_warmup() -> u64 {
    0
}
fn default_schedule() -> Schedule {
    Schedule::Constant
}
fn default_clip() -> f64 {
    0.0
}
fn default_true() -> bool {
    true
}
fn default_shift() -> f64 {
    MAX_SHIFT as f64
}
fn default_yaw() -> i32 {
    MAX_YAW_DEG
}

/// PerAct's augmentation: translation up to 12.5 cm per axis, yaw up to 45 degrees.
pub const MAX_SHIFT: f32 = 0.125;
pub const MAX_YAW_DEG: i32 = 45;

/// How far augmentation moves a sample: shifts up to `shift` m per axis, yaw up to `yaw_deg`
/// degrees in 5-degree steps. PerAct's is [`AugmentRange::PERACT`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AugmentRange {
    pub shift: f32,
    pub yaw_deg: i32,
}

impl AugmentRange {
    pub const PERACT: AugmentRange = AugmentRange { shift: MAX_SHIFT, yaw_deg: MAX_YAW_DEG };
}

impl TrainConfig {
    /// The augmentation range, or `None` when off.
    pub fn augmentation(&self) -> Option<AugmentRange> {
        self.augment.then_some(AugmentRange { shift: self.augment_shift as f32, yaw_deg: self.augment_yaw })
    }
}
fn default_log_every() -> u64 {
    10
}
fn default_checkpoint_every() -> u64 {
    500
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage {
    pub skills: Vec<String>,
    pub iterations: u64,
}

/// A setting's own keys (every other key must be a method's table: `strategy::check_setting`).
pub const SETTING_KEYS: [&str; 20] = [
    "name",
    "description",
    "model",
    "method",
    "seed",
    "episodes",
    "paper_iterations",
    "iteration_scale",
    "routing",
    "memory",
    "train",
    "eval",
    "stages",
    "skills",
    "base",
    "step",
    "base_iterations",
    "step_iterations",
    "orders",
    "order",
];

/// A continual-training run's plan. Keys other than its own are the methods' tables (`[srd]`,
/// `[lwf]`), kept as given in `options` and checked by `strategy::check_setting`, which knows
/// the methods (config is the bottom layer).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Setting {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// A built-in model name (`tiny`, `cpu`, `paper`) or a TOML path.
    pub model: String,
    /// A method of `strategy::METHODS` (ft, er, lwf, icarl, podnet, clora, m2distill, nbagent, joint, gnfactor).
    pub method: String,
    pub seed: u64,
    /// Train episodes used per skill (the first ones of `data/<suite>/<skill>/train`).
    pub episodes: usize,
    /// The paper's iterations and the factor ours are scaled by, written down for the reader.
    #[serde(default)]
    pub paper_iterations: Vec<u64>,
    #[serde(default)]
    pub iteration_scale: Option<f64>,
    #[serde(default = "default_routing")]
    pub routing: Routing,
    /// Replay memory: episodes kept per old skill (paper: 4), chosen at random by the seed.
    #[serde(default = "default_memory")]
    pub memory: usize,
    pub train: TrainConfig,
    #[serde(default)]
    pub eval: EvalConfig,
    /// The stages, either listed (`[[stages]]`) or made from `skills` (task order 1, the paper's
    /// IDs), `base` skills in the first stage and `step` in each later one, with
    /// `base_iterations` / `step_iterations`; `orders` holds task orders 2 and 3 (permutations of
    /// `skills`), picked with `order` (or `--order`).
    #[serde(default)]
    pub stages: Vec<Stage>,
    #[serde(default)]
    pub skills: Vec<String>,
    #[serde(default)]
    pub base: usize,
    #[serde(default)]
    pub step: usize,
    #[serde(default)]
    pub base_iterations: u64,
    #[serde(default)]
    pub step_iterations: u64,
    #[serde(default)]
    pub orders: std::collections::BTreeMap<String, Vec<String>>,
    #[serde(default = "default_order")]
    pub order: usize,
    /// Every other key: the methods' tables by name.
    #[serde(flatten)]
    pub options: std::collections::BTreeMap<String, toml::Value>,
}

/// The paper's memory: 4 episodes of every old skill.
pub const DEFAULT_MEMORY_PER_SKILL: usize = 4;

fn default_memory() -> usize {
    DEFAULT_MEMORY_PER_SKILL
}
fn default_order() -> usize {
    1
}

fn default_routing() -> Routing {
    Routing::Bank
}

impl Setting {
    /// `--setting NAME` (a preset) or a path to a TOML file.
    pub fn load(name_or_path: &str) -> Result<Setting, ConfigError> {
        // the built-in settings by name or by the paper's name, then a path
        if let Some(name) = preset_name(name_or_path) {
            let text = PRESETS.iter().find(|(n, _)| *n == name).map(|p| p.1).unwrap_or_default();
            return Self::from_toml(text, &PathBuf::from(format!("configs/settings/{name}.toml")));
        }
        let path = Path::new(name_or_path);
        if !path.exists() && !name_or_path.contains('/') && !name_or_path.ends_with(".toml") {
            let names: Vec<&str> = PRESETS.iter().map(|p| p.0).collect();
            let aliases: Vec<String> = ALIASES.iter().map(|(a, n)| format!("{a} = {n}")).collect();
            return Err(ConfigError::Parse {
                path: path.to_path_buf(),
                message: format!(
                    "no setting named {name_or_path:?}: built-in ones are {} (the paper's names: {}), or give a path",
                    names.join(", "),
                    aliases.join(", ")
                ),
            });
        }
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.into(), source })?;
        Self::from_toml(&text, path)
    }

    pub fn from_toml(text: &str, origin: &Path) -> Result<Setting, ConfigError> {
        let mut s: Setting = parse_toml(text, origin)?;
        s.expand(&Source(origin.to_path_buf()))?;
        s.validate(&Source(origin.to_path_buf()))?;
        Ok(s)
    }

    /// Pick task order `order` (1 = `skills`) and rebuild the stages from the plan.
    pub fn with_order(mut self, order: usize, origin: &Path) -> Result<Setting, ConfigError> {
        let src = Source(origin.to_path_buf());
        if self.skills.is_empty() {
            if order != 1 {
                return Err(src.invalid("order", order, "1: this setting lists its stages, it has no other orders"));
            }
            return Ok(self);
        }
        self.order = order;
        self.stages.clear();
        self.expand(&src)?;
        self.validate(&src)?;
        Ok(self)
    }

    fn expand(&mut self, src: &Source) -> Result<(), ConfigError> {
        if self.skills.is_empty() {
            return Ok(());
        }
        if !self.stages.is_empty() {
            return Err(src.invalid("stages", "[[stages]]", "either [[stages]] or skills/base/step, not both"));
        }
        let skills = match self.order {
            1 => self.skills.clone(),
            n => match self.orders.get(&n.to_string()) {
                Some(p) => {
                    let (mut a, mut b) = (p.clone(), self.skills.clone());
                    a.sort();
                    b.sort();
                    if a != b {
                        return Err(src.invalid(&format!("orders.{n}"), format!("{p:?}"), "a permutation of `skills`"));
                    }
                    p.clone()
                }
                None => {
                    let have: Vec<&String> = self.orders.keys().collect();
                    return Err(src.invalid("order", n, &format!("1 or one of the orders listed: {have:?}")));
                }
            },
        };
        if self.base == 0 || self.base > skills.len() {
            return Err(src.invalid("base", self.base, &format!("between 1 and the {} skills", skills.len())));
        }
        let rest = skills.len() - self.base;
        if rest > 0 && (self.step == 0 || rest % self.step != 0) {
            return Err(src.invalid(
                "step",
                self.step,
                &format!("a divisor of the {rest} skills after the base stage"),
            ));
        }
        self.stages.push(Stage { skills: skills[..self.base].to_vec(), iterations: self.base_iterations });
        for chunk in skills[self.base..].chunks(self.step.max(1)) {
            self.stages.push(Stage { skills: chunk.to_vec(), iterations: self.step_iterations });
        }
        Ok(())
    }

    /// The model config this setting names.
    pub fn model_config(&self) -> Result<ModelConfig, ConfigError> {
        load_model(&self.model)
    }

    /// Every skill of the setting, in the order of its stages.
    pub fn skills_in_order(&self) -> Vec<String> {
        self.stages.iter().flat_map(|s| s.skills.iter().cloned()).collect()
    }

    /// Every skill of the setting, in stage order.
    pub fn skills(&self) -> Vec<String> {
        self.stages.iter().flat_map(|s| s.skills.iter().cloned()).collect()
    }

    fn validate(&self, src: &Source) -> Result<(), ConfigError> {
        if self.stages.is_empty() {
            return Err(src.invalid("stages", "[]", "at least one [[stages]] table"));
        }
        let mut seen = std::collections::BTreeSet::new();
        for (i, st) in self.stages.iter().enumerate() {
            if st.skills.is_empty() {
                return Err(src.invalid(&format!("stages[{i}].skills"), "[]", "at least one skill"));
            }
            // that each name is a skill is checked where skills are known
            // (`sim::tasks::check_setting`): config is the bottom layer
            for sk in &st.skills {
                if !seen.insert(sk.clone()) {
                    return Err(src.invalid(&format!("stages[{i}].skills"), format!("{sk:?}"), "each skill once"));
                }
            }
            check_range(src, &format!("stages[{i}].iterations"), st.iterations, 1, 10_000_000)?;
        }
        check_range(src, "memory", self.memory, 0, 64)?;
        check_range(src, "eval.episodes", self.eval.episodes, 1, 10_000)?;
        check_range(src, "eval.max_actions", self.eval.max_actions, 1, 1000)?;
        // a key that is not the setting's own must be a table (a method's options)
        if let Some((k, v)) = self.options.iter().find(|(_, v)| !v.is_table()) {
            return Err(src.invalid(
                k,
                v,
                &format!("a key of a setting ({}) or a method's table", SETTING_KEYS.join(", ")),
            ));
        }
        let shortest = self.stages.iter().map(|s| s.iterations).min().unwrap_or(0);
        if self.train.warmup > shortest {
            return Err(src.invalid(
                "train.warmup",
                self.train.warmup,
                &format!("0 to the shortest stage's {shortest} iterations"),
            ));
        }
        check_range(src, "episodes", self.episodes, 1, 10_000)?;
        check_range(src, "train.batch", self.train.batch, 1, 1024)?;
        if !(self.train.lr > 0.0 && self.train.lr < 1.0) {
            return Err(src.invalid("train.lr", self.train.lr, "a value in (0, 1)"));
        }
        if !(self.train.clip_norm >= 0.0 && self.train.clip_norm.is_finite()) {
            return Err(src.invalid("train.clip_norm", self.train.clip_norm, "0 (off) or a positive number"));
        }
        if !(self.train.augment_shift >= 0.0 && self.train.augment_shift <= 0.5) {
            return Err(src.invalid("train.augment_shift", self.train.augment_shift, "metres in [0, 0.5]"));
        }
        if !(0..=180).contains(&self.train.augment_yaw) || self.train.augment_yaw % 5 != 0 {
            return Err(src.invalid(
                "train.augment_yaw",
                self.train.augment_yaw,
                "degrees in [0, 180], a multiple of 5",
            ));
        }
        check_range(src, "train.log_every", self.train.log_every, 1, 1_000_000)?;
        check_range(src, "train.checkpoint_every", self.train.checkpoint_every, 1, 10_000_000)?;
        load_model(&self.model).map_err(|e| src.invalid("model", format!("{:?}", self.model), &e.to_string()))?;
        Ok(())
    }
}

/// A built-in model name or a TOML path.
pub fn load_model(name_or_path: &str) -> Result<ModelConfig, ConfigError> {
    if let Some((n, text)) = MODELS.iter().find(|(n, _)| *n == name_or_path) {
        return ModelConfig::from_toml(text, &PathBuf::from(format!("configs/model/{n}.toml")));
    }
    let path = Path::new(name_or_path);
    if !path.exists() && !name_or_path.ends_with(".toml") {
        let names: Vec<&str> = MODELS.iter().map(|p| p.0).collect();
        return Err(ConfigError::Parse {
            path: path.to_path_buf(),
            message: format!("no model named {name_or_path:?}: built-in ones are {}, or give a path", names.join(", ")),
        });
    }
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.into(), source })?;
    ModelConfig::from_toml(&text, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_parse_and_name_their_skills() {
        for (name, _) in PRESETS {
            let s = Setting::load(name).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(&s.name, name);
            assert!(!s.skills().is_empty());
        }
        for (name, _) in MODELS {
            load_model(name).unwrap_or_else(|e| panic!("{name}: {e}"));
        }
    }

    #[test]
    fn plans_expand_into_the_paper_stages_and_orders_permute() {
        let s = Setting::load("kitchen-5-1").unwrap();
        assert_eq!(s.stages.len(), 6);
        assert_eq!(s.stages[0].skills.len(), 5);
        assert_eq!(s.stages[0].iterations, s.base_iterations);
        assert!(s.stages[1..].iter().all(|st| st.skills.len() == 1 && st.iterations == s.step_iterations));
        assert_eq!(Setting::load("kitchen-5-5").unwrap().stages.len(), 2);
        assert_eq!(Setting::load("living-6-3").unwrap().stages.len(), 3);
        assert_eq!(Setting::load("living-6-2").unwrap().stages.len(), 4);
        let long = Setting::load("long-5-1x12").unwrap();
        assert_eq!((long.stages.len(), long.skills_in_order().len()), (12, 16));
        let o2 = s.clone().with_order(2, Path::new("kitchen-5-1")).unwrap();
        let (mut a, mut b) = (o2.skills_in_order(), s.skills_in_order());
        assert_ne!(a, b);
        a.sort();
        b.sort();
        assert_eq!(a, b);
        let err = s.with_order(4, Path::new("kitchen-5-1")).unwrap_err().to_string();
        assert!(err.contains("order"), "{err}");
    }

    #[test]
    fn bad_settings_name_the_key() {
        let base = PRESETS[0].1;
        let o = Path::new("x.toml");
        let err = Setting::from_toml(&base.replace("seed = 0", "seed = 0\nsede = 1"), o).unwrap_err().to_string();
        assert!(err.contains("sede"), "{err}");
        // skill names are checked where skills are known (`sim::tasks::check_setting`): a
        // setting with a misspelt one parses, and is refused there
        let misspelt = Setting::from_toml(&base.replace("\"close_microwave\"", "\"close_microwav\""), o).unwrap();
        let err = crate::sim::tasks::check_setting(&misspelt).unwrap_err().to_string();
        assert!(err.contains("close_microwav") && err.contains("stages[0].skills"), "{err}");
        let err = Setting::from_toml(&base.replace("model = \"cpu\"", "model = \"huge\""), o).unwrap_err().to_string();
        assert!(err.contains("huge") && err.contains("tiny, cpu, paper"), "{err}");
        // the paper's names name one setting each
        for (alias, name) in ALIASES {
            assert_eq!(Setting::load(alias).unwrap().name, *name);
        }
        assert_eq!(Setting::load("5-1").unwrap(), Setting::load("kitchen-5-1").unwrap());
        let err = Setting::load("kitchen-9-9").unwrap_err().to_string();
        assert!(err.contains("kitchen-joint"), "{err}");
        // a key beside the setting's own that is not a table is refused here; tables are the
        // methods' (`strategy::check_setting`)
        let err = Setting::from_toml(&base.replace("seed = 0", "seed = 0\nmemroy = 4"), o).unwrap_err().to_string();
        assert!(err.contains("memroy") && err.contains("a key of a setting"), "{err}");
    }

    /// `SETTING_KEYS` lists exactly the keys a setting writes besides the methods' tables.
    #[test]
    fn setting_keys_are_the_struct_fields() {
        let s = Setting::load("kitchen-5-1").unwrap();
        assert!(s.options.is_empty() || s.options.keys().all(|k| !SETTING_KEYS.contains(&k.as_str())));
        let mut bare = s.clone();
        bare.options.clear();
        let json = serde_json::to_value(&bare).unwrap();
        let mut keys: Vec<&str> = json.as_object().unwrap().keys().map(|k| k.as_str()).collect();
        let mut want = SETTING_KEYS.to_vec();
        keys.sort();
        want.sort();
        assert_eq!(keys, want);
    }
}
