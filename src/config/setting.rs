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
];

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// One stage over every skill: the multi-task upper bound (PerAct in the paper's tables).
    Joint,
    /// Fine-Tuning: every stage trains all parameters on the current skills only.
    Ft,
    /// Experience replay: half of every batch from the replay memory of old skills.
    Er,
    /// LwF: ER's replay plus KD to the previous stage's policy on every sample (`[lwf]`).
    Lwf,
    /// NBAgent: SEP (skill bank, skill latents and LoRA) + SRD (KL to the previous stage's policy
    /// on memory samples) with replay; SSR is not in yet.
    Nbagent,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Joint => "joint",
            Method::Ft => "ft",
            Method::Er => "er",
            Method::Lwf => "lwf",
            Method::Nbagent => "nbagent",
        }
    }

    /// Every method, in the order `--help` and errors list them.
    pub const ALL: [Method; 5] = [Method::Joint, Method::Ft, Method::Er, Method::Lwf, Method::Nbagent];

    pub fn parse(s: &str) -> Option<Method> {
        Method::ALL.into_iter().find(|m| m.name() == s)
    }
}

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

/// SRD (paper Eq. 10): weight lambda_2 and temperature tau.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SrdConfig {
    #[serde(default = "default_lambda2")]
    pub lambda: f64,
    /// The paper leaves tau open; 2 is LwF's temperature.
    #[serde(default = "default_tau")]
    pub tau: f64,
}

fn default_lambda2() -> f64 {
    0.2
}
fn default_tau() -> f64 {
    2.0
}

impl Default for SrdConfig {
    fn default() -> Self {
        SrdConfig { lambda: 0.2, tau: 2.0 }
    }
}

/// LwF's distillation: weight lambda_o and temperature T (Li & Hoiem: 1 and 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LwfConfig {
    #[serde(default = "default_lambda_o")]
    pub lambda: f64,
    #[serde(default = "default_tau")]
    pub tau: f64,
}

fn default_lambda_o() -> f64 {
    1.0
}

impl Default for LwfConfig {
    fn default() -> Self {
        LwfConfig { lambda: 1.0, tau: 2.0 }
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

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Setting {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// A built-in model name (`tiny`, `cpu`, `paper`) or a TOML path.
    pub model: String,
    pub method: Method,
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
    #[serde(default)]
    pub srd: SrdConfig,
    #[serde(default)]
    pub lwf: LwfConfig,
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
        // loss weights and temperatures: finite, in a range a run can use
        for (key, v, lo_open, lo, hi) in [
            ("srd.lambda", self.srd.lambda, false, 0.0, 100.0),
            ("srd.tau", self.srd.tau, true, 0.0, 100.0),
            ("lwf.lambda", self.lwf.lambda, false, 0.0, 100.0),
            ("lwf.tau", self.lwf.tau, true, 0.0, 100.0),
        ] {
            let ok = v.is_finite() && (if lo_open { v > lo } else { v >= lo }) && v <= hi;
            if !ok {
                let range =
                    if lo_open { format!("a number in ({lo}, {hi}]") } else { format!("a number in [{lo}, {hi}]") };
                return Err(src.invalid(key, v, &range));
            }
        }
        let shortest = self.stages.iter().map(|s| s.iterations).min().unwrap_or(0);
        if self.train.warmup > shortest {
            return Err(src.invalid(
                "train.warmup",
                self.train.warmup,
                &format!("0 to the shortest stage's {shortest} iterations"),
            ));
        }
        if self.method == Method::Joint && self.stages.len() != 1 {
            return Err(src.invalid("method", "\"joint\"", "a single [[stages]] table (joint training is one stage)"));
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
        let err = Setting::from_toml(&format!("{base}\n[lwf]\ntau = 0\n"), o).unwrap_err().to_string();
        assert!(err.contains("lwf.tau"), "{err}");
        let err = Setting::from_toml(&format!("{base}\n[lwf]\nlamda = 1\n"), o).unwrap_err().to_string();
        assert!(err.contains("lamda"), "{err}");
        let lwf = Setting::from_toml(&format!("{base}\n[lwf]\nlambda = 0.5\n"), o).unwrap().lwf;
        assert_eq!((lwf.lambda, lwf.tau), (0.5, 2.0));
        assert_eq!(Method::parse("lwf"), Some(Method::Lwf));
    }
}
