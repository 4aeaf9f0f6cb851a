//! Experiment settings (`configs/settings/*.toml`): which skills are learned in which stage, with
//! which method, model and training schedule.

use super::{check_range, parse_toml, ConfigError, ModelConfig, Source};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The built-in settings, by name (`--setting NAME`); a path to a TOML file also works.
pub const PRESETS: &[(&str, &str)] = &[
    ("kitchen-joint", include_str!("../../configs/settings/kitchen-joint.toml")),
    ("living-joint", include_str!("../../configs/settings/living-joint.toml")),
];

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
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Joint => "joint",
        }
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
    /// PerAct's SE(3) augmentation of every sample.
    #[serde(default = "default_true")]
    pub augment: bool,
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
    pub train: TrainConfig,
    pub stages: Vec<Stage>,
}

fn default_routing() -> Routing {
    Routing::Bank
}

impl Setting {
    /// `--setting NAME` (a preset) or a path to a TOML file.
    pub fn load(name_or_path: &str) -> Result<Setting, ConfigError> {
        if let Some((_, text)) = PRESETS.iter().find(|(n, _)| *n == name_or_path) {
            return Self::from_toml(text, &PathBuf::from(format!("configs/settings/{name_or_path}.toml")));
        }
        let path = Path::new(name_or_path);
        if !path.exists() && !name_or_path.contains('/') && !name_or_path.ends_with(".toml") {
            let names: Vec<&str> = PRESETS.iter().map(|p| p.0).collect();
            return Err(ConfigError::Parse {
                path: path.to_path_buf(),
                message: format!("no setting named {name_or_path:?}: built-in ones are {}, or give a path", names.join(", ")),
            });
        }
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.into(), source })?;
        Self::from_toml(&text, path)
    }

    pub fn from_toml(text: &str, origin: &Path) -> Result<Setting, ConfigError> {
        let s: Setting = parse_toml(text, origin)?;
        s.validate(&Source(origin.to_path_buf()))?;
        Ok(s)
    }

    /// The model config this setting names.
    pub fn model_config(&self) -> Result<ModelConfig, ConfigError> {
        load_model(&self.model)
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
            for sk in &st.skills {
                if crate::sim::tasks::lookup(sk).is_err() {
                    let names: Vec<&str> = crate::sim::tasks::ALL.iter().map(|s| s.name).collect();
                    return Err(src.invalid(
                        &format!("stages[{i}].skills"),
                        format!("{sk:?}"),
                        &format!("a skill name: {}", names.join(", ")),
                    ));
                }
                if !seen.insert(sk.clone()) {
                    return Err(src.invalid(&format!("stages[{i}].skills"), format!("{sk:?}"), "each skill once"));
                }
            }
            check_range(src, &format!("stages[{i}].iterations"), st.iterations, 1, 10_000_000)?;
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
    fn bad_settings_name_the_key() {
        let base = PRESETS[0].1;
        let o = Path::new("x.toml");
        let err = Setting::from_toml(&base.replace("seed = 0", "seed = 0\nsede = 1"), o).unwrap_err().to_string();
        assert!(err.contains("sede"), "{err}");
        let err = Setting::from_toml(&base.replace("\"close_microwave\"", "\"close_microwav\""), o).unwrap_err().to_string();
        assert!(err.contains("close_microwav") && err.contains("stages[0].skills"), "{err}");
        let err = Setting::from_toml(&base.replace("model = \"cpu\"", "model = \"huge\""), o).unwrap_err().to_string();
        assert!(err.contains("huge") && err.contains("tiny, cpu, paper"), "{err}");
        let err = Setting::load("kitchen-9-9").unwrap_err().to_string();
        assert!(err.contains("kitchen-joint"), "{err}");
    }
}
