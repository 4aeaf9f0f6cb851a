//! Continual-learning methods behind one trait. The training loop asks a strategy what the model
//! is (SEP or not), what a batch holds (replay or not), which variables train in a stage, and for
//! any loss on top of PerAct's cross-entropy (given the frozen previous-stage teacher).
//!
//! Adding a method is one file here and one word in the `methods!` line below: the file holds its
//! [`Strategy`], its options (a setting's table such as `[lwf]`, if it has any) and a
//! `pub const METHOD: Method` naming it; `--method`, the setting's checks, run names and the
//! report's order all read [`METHODS`].

pub mod kd;
pub mod ssr;

macro_rules! methods {
    ($($m:ident),* $(,)?) => {
        $(pub mod $m;)*
        /// Every method, in the order of the paper's tables (the baselines, NBAgent, the joint
        /// upper bound), which `--help`, errors and the report follow.
        pub const METHODS: &[&Method] = &[$(&$m::METHOD),*];
    };
}

methods!(finetune, er, lwf, icarl, podnet, clora, m2distill, nbagent, joint, gnfactor);

use crate::config::setting::{Setting, SETTING_KEYS};
use crate::config::{ConfigError, Source};
use crate::model::perceiver::{Group, ModelKind, QOutput};
use crate::model::sep::SkillBank;
use candle_core::{Result, Tensor};
use serde::de::DeserializeOwned;
use serde::Serialize;

/// A continual method as the registry holds it.
pub struct Method {
    /// `--method`'s value, the run directory's and the report's name.
    pub name: &'static str,
    /// One line for `--help`.
    pub about: &'static str,
    /// Its tables of options in a setting (`[srd]` and `[sep]` for NBAgent), each with the
    /// function that gives the table's values with defaults filled in, or the key that is wrong.
    pub options: &'static [(&'static str, Normalise)],
    /// Tables a run's stored `setting.json` written before they existed is read with, in TOML
    /// (NBAgent's `[sep]`: `trains = "opened"`, the rule of every run before the key): a stored
    /// run keeps what it trained with, where a new setting without the table takes its defaults.
    pub legacy: &'static [(&'static str, &'static str)],
    /// A short name of the setting's departures from the method's shipped options that change what
    /// it trains (NBAgent with `[sep] trains = "opened"`: `opened`), or `None`: runs and reports
    /// tell such variants apart ([`run_label`]).
    pub variant: fn(&Setting) -> Option<String>,
    /// Checks of the setting beyond its options (joint: one stage), as (key, value, allowed).
    pub check: fn(&Setting) -> std::result::Result<(), (String, String, String)>,
    /// The strategy of a checked setting.
    pub build: fn(&Setting) -> Box<dyn Strategy>,
}

/// An options table, as parsed, checked and written back with its defaults.
pub type Normalise = fn(&toml::Value) -> std::result::Result<toml::Value, (String, String, String)>;

/// A method without variants.
pub fn no_variant(_: &Setting) -> Option<String> {
    None
}

/// The method of a checked setting with its variant: `nbagent`, or `nbagent/opened`.
pub fn run_label(setting: &Setting) -> String {
    let mut parts: Vec<String> = method(&setting.method).ok().and_then(|m| (m.variant)(setting)).into_iter().collect();
    // one of the paper's settings with a replay memory of another size than the paper's (its
    // memory ablation); a setting of the user's own names its own memory
    let replays = for_method(setting).map(|s| s.replay()).unwrap_or(false);
    let paper = crate::config::setting::PRESETS.iter().any(|p| p.0 == setting.name);
    if replays && paper && setting.memory != crate::config::setting::DEFAULT_MEMORY_PER_SKILL {
        parts.push(format!("mem{}", setting.memory));
    }
    match parts.is_empty() {
        true => setting.method.clone(),
        false => format!("{}/{}", setting.method, parts.join("-")),
    }
}

/// A method without further checks.
pub fn no_check(_: &Setting) -> std::result::Result<(), (String, String, String)> {
    Ok(())
}

/// Options of one method's table: serde with defaults and denied unknown keys, then a range check.
pub trait Options: DeserializeOwned + Serialize {
    /// The first key out of range: (key, value, allowed).
    fn check(&self) -> std::result::Result<(), (String, String, String)>;
}

/// The table `v` as `T` (absent keys at their defaults), checked, written back.
pub fn normalise<T: Options>(v: &toml::Value) -> std::result::Result<toml::Value, (String, String, String)> {
    let t: T =
        v.clone().try_into().map_err(|e: toml::de::Error| (String::new(), String::new(), e.message().to_string()))?;
    t.check()?;
    toml::Value::try_from(&t).map_err(|e| (String::new(), String::new(), e.to_string()))
}

/// The method named `name`, or an error naming the methods there are.
pub fn method(name: &str) -> std::result::Result<&'static Method, String> {
    METHODS.iter().copied().find(|m| m.name == name).ok_or_else(|| {
        let names: Vec<&str> = METHODS.iter().map(|m| m.name).collect();
        format!("one of {}", names.join(", "))
    })
}

/// A setting's options of `table` as `T` (its defaults where the table is absent).
pub fn options_of<T: Options + Default>(setting: &Setting, table: &str) -> T {
    setting.options.get(table).and_then(|v| v.clone().try_into().ok()).unwrap_or_default()
}

/// Check what a setting says of methods: its method is registered, every table beside the
/// setting's own keys belongs to a method and holds allowed values, and the method's own checks
/// pass. Every method's table is then written with its defaults filled in, so that a run's
/// `setting.json` lists them all whichever keys the file gave.
pub fn check_setting(setting: &mut Setting, src: &Source) -> std::result::Result<(), ConfigError> {
    let m =
        method(&setting.method).map_err(|allowed| src.invalid("method", format!("{:?}", setting.method), &allowed))?;
    let mut tables: Vec<&str> = METHODS.iter().flat_map(|m| m.options.iter().map(|o| o.0)).collect();
    tables.sort();
    tables.dedup();
    for key in setting.options.keys() {
        if !tables.contains(&key.as_str()) {
            let allowed = format!(
                "a key of a setting ({}) or a method's table ({})",
                SETTING_KEYS.join(", "),
                tables.iter().map(|t| format!("[{t}]")).collect::<Vec<_>>().join(", ")
            );
            return Err(src.invalid(key, "(unknown key)", &allowed));
        }
    }
    // a table two methods share (`[ssr]`: NBAgent's and GNFactor's) is written once
    let mut done: Vec<&str> = Vec::new();
    for &(table, norm) in METHODS.iter().flat_map(|m| m.options.iter()) {
        if done.contains(&table) {
            continue;
        }
        done.push(table);
        let given = setting.options.get(table).cloned().unwrap_or_else(|| toml::Value::Table(Default::default()));
        let full = norm(&given).map_err(|(k, v, allowed)| {
            let key = if k.is_empty() { table.to_string() } else { format!("{table}.{k}") };
            src.invalid(&key, if v.is_empty() { given.to_string() } else { v }, &allowed)
        })?;
        setting.options.insert(table.to_string(), full);
    }
    (m.check)(setting).map_err(|(k, v, allowed)| src.invalid(&k, v, &allowed))
}

/// The first-stage key of the methods that train their first stage as PerAct does.
pub const PERACT_FIRST_STAGE: &str = "PerAct's first stage";

/// What a batch chunk gives a strategy's extra loss.
pub struct LossInput<'a> {
    pub student: &'a QOutput,
    /// The previous stage's frozen policy on the same inputs (stages after the first, when the
    /// strategy asks for a teacher).
    pub teacher: Option<&'a QOutput>,
    /// Per sample: drawn from the replay memory (an old skill).
    pub memory: &'a [bool],
    /// Memory samples in the whole batch (all chunks), for per-batch means.
    pub memory_in_batch: usize,
    /// Samples in the whole batch (all chunks).
    pub batch: usize,
    /// The stage being trained (0-based).
    pub stage: usize,
}

pub trait Strategy: Send + Sync {
    fn name(&self) -> &'static str;
    /// What the model carries beside PerAct's (SEP's bank, latents and LoRA; C-LoRA's adapters).
    fn model(&self) -> ModelKind {
        ModelKind::Plain
    }
    /// Build the model with SEP's skill bank, latents and LoRA.
    fn sep(&self) -> bool {
        self.model() == ModelKind::Sep
    }
    /// Start every SEP slot's latents from PerAct's shared latent array (`[sep] latent_init =
    /// "shared"`, `Policy::share_latent_init`).
    fn shared_latent_init(&self) -> bool {
        false
    }
    /// SEP's threshold delta for a new bank (with `sep`).
    fn delta(&self) -> f32 {
        crate::model::policy::DELTA
    }
    /// Draw half of every batch from the replay memory (when it holds anything).
    fn replay(&self) -> bool {
        false
    }
    /// Keep the previous stage's policy, frozen, as a teacher.
    fn teacher(&self) -> bool {
        false
    }
    /// SSR's options when the method renders (`[ssr] enabled`).
    fn ssr(&self) -> Option<ssr::SsrOptions> {
        None
    }
    /// Choose the replay memory by iCaRL's herding in the previous stage's feature space (else at
    /// random by the seed).
    fn herding(&self) -> bool {
        false
    }
    /// What its first stage trains, as a key: two runs of the same setting (its keys but the
    /// method, the methods' tables and the memory size, which the first stage never reads) and
    /// the same key give that stage the same bits, so one can take it from the other
    /// (`experiment::share`; `tests/sweep.rs` checks every key on the tiny model). `None`: not
    /// shared. FT, ER, LwF, iCaRL, PODNet and M2Distill all train it as PerAct does (no memory and
    /// no previous model exist yet, and nothing else is added), so they share one key; C-LoRA's
    /// runs share one of their own, NBAgent's one per SEP and SSR options.
    fn first_stage(&self) -> Option<String> {
        None
    }
    /// Does a chunk with these samples (`true`: from the memory) need the teacher's outputs?
    /// Default: where it holds memory samples (the teacher's forward is skipped elsewhere).
    fn distils(&self, memory: &[bool]) -> bool {
        memory.iter().any(|&m| m)
    }
    /// Does variable `name` train in `stage`? Default: everything, except SEP slots, which train
    /// only in the stage that opened them.
    fn trainable(&self, name: &str, stage: usize, bank: Option<&SkillBank>) -> bool {
        match Group::of(name) {
            Group::Slot(h) => slot_opened_in(bank, h, stage),
            _ => true,
        }
    }
    /// A loss added to the cross-entropy of a chunk (already weighted as it enters the total).
    fn extra_loss(&self, _x: &LossInput) -> Result<Option<Tensor>> {
        Ok(None)
    }
    /// A loss of the weights alone (C-LoRA's self-regularisation), added once a batch (each worker
    /// adds its share), already weighted as it enters the total.
    fn weight_loss(&self, _vars: &candle_nn::VarMap, _stage: usize) -> Result<Option<Tensor>> {
        Ok(None)
    }
    /// Change the weights as stage `stage` (after the first) begins, before its first step; it
    /// must leave the model's function unchanged and change nothing when repeated (a run resumed
    /// before the stage's first checkpoint runs it again). `seed`: the run's.
    fn begin_stage(&self, _vars: &candle_nn::VarMap, _seed: u64, _stage: usize) -> Result<()> {
        Ok(())
    }
}

/// Was SEP slot `h` opened in `stage` (so that it trains now)?
pub fn slot_opened_in(bank: Option<&SkillBank>, h: usize, stage: usize) -> bool {
    bank.is_some_and(|b| b.opened.get(h).is_some_and(|&s| s == stage))
}

/// A run's stored setting (`setting.json`) as the run trained it: a method's table that the file
/// lacks takes the method's `legacy` value where it has one, then [`check_setting`] fills in and
/// checks the rest.
pub fn stored_setting(text: &str, src: &Source) -> std::result::Result<Setting, ConfigError> {
    let mut s: Setting = serde_json::from_str(text)
        .map_err(|e| ConfigError::Parse { path: src.0.clone(), message: format!("not a setting: {e}") })?;
    if let Ok(m) = method(&s.method) {
        for (table, toml_text) in m.legacy {
            if !s.options.contains_key(*table) {
                let v: toml::Value = toml::from_str(toml_text).expect("a method's legacy table is TOML");
                s.options.insert(table.to_string(), v);
            }
        }
    }
    check_setting(&mut s, src)?;
    Ok(s)
}

/// The strategy of a setting checked by [`check_setting`].
pub fn for_method(setting: &Setting) -> anyhow::Result<Box<dyn Strategy>> {
    let m = method(&setting.method).map_err(|allowed| anyhow::anyhow!("method {:?}: {allowed}", setting.method))?;
    Ok((m.build)(setting))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn checked(toml: &str) -> std::result::Result<Setting, String> {
        let src = Source(PathBuf::from("x.toml"));
        let mut s = Setting::from_toml(toml, &src.0).map_err(|e| e.to_string())?;
        check_setting(&mut s, &src).map_err(|e| e.to_string())?;
        Ok(s)
    }

    /// The methods' tables: values checked by key, unknown keys and tables named, defaults
    /// filled in for every method whatever the file gave, the method's own checks.
    #[test]
    fn settings_name_what_is_wrong_with_their_methods() {
        let base = crate::config::setting::PRESETS.iter().find(|p| p.0 == "kitchen-5-1").unwrap().1;
        let err = checked(&format!("{base}\n[lwf]\ntau = 0\n")).unwrap_err();
        assert!(err.contains("lwf.tau") && err.contains("(0, 100]"), "{err}");
        let err = checked(&format!("{base}\n[lwf]\nlamda = 1\n")).unwrap_err();
        assert!(err.contains("lamda") && err.contains("`lwf`"), "{err}");
        let err = checked(&format!("{base}\n[lfw]\nlambda = 1\n")).unwrap_err();
        assert!(
            err.contains("lfw") && err.contains("[lwf]") && err.contains("[srd]") && err.contains("[sep]"),
            "{err}"
        );
        let err = checked(&base.replace("method = \"nbagent\"", "method = \"nbagnet\"")).unwrap_err();
        assert!(
            err.contains("nbagnet")
                && err.contains("ft, er, lwf, icarl, podnet, clora, m2distill, nbagent, joint, gnfactor"),
            "{err}"
        );
        let err = checked(&base.replace("method = \"nbagent\"", "method = \"joint\"")).unwrap_err();
        assert!(err.contains("one stage"), "{err}");

        let s = checked(&format!("{base}\n[lwf]\nlambda = 1\n")).unwrap();
        let lwf: lwf::LwfOptions = options_of(&s, "lwf");
        assert_eq!((lwf.lambda, lwf.tau), (1.0, 2.0));
        let srd: nbagent::SrdOptions = options_of(&s, "srd");
        assert_eq!(srd, nbagent::SrdOptions { lambda: 0.2, tau: 2.0 });
        // an integer and a float of the same value, and a table left out, write the same setting
        let t = checked(&format!("{base}\n[lwf]\nlambda = 1.0\ntau = 2\n")).unwrap();
        assert_eq!(s, t);
        assert_eq!(serde_json::to_string(&s).unwrap(), serde_json::to_string(&t).unwrap());
        // a run's setting.json reads back to the same setting
        let back: Setting = serde_json::from_str(&serde_json::to_string(&s).unwrap()).unwrap();
        assert_eq!(back, s);
        assert_eq!(for_method(&s).unwrap().name(), "nbagent");
    }

    /// A run's stored setting written before `[sep]` existed reads as that run trained (only the
    /// slots opened in a stage), where a new setting without the table takes the shipped rule.
    #[test]
    fn stored_settings_keep_the_rule_their_run_trained_with() {
        let base = crate::config::setting::PRESETS.iter().find(|p| p.0 == "kitchen-5-1").unwrap().1;
        let src = Source(PathBuf::from("setting.json"));
        let new = checked(base).unwrap();
        let sep: nbagent::SepOptions = options_of(&new, "sep");
        assert_eq!(sep.trains, nbagent::SlotRule::Routed);
        let mut old = serde_json::to_value(&new).unwrap();
        old.as_object_mut().unwrap().remove("sep");
        let stored = stored_setting(&old.to_string(), &src).unwrap();
        let sep: nbagent::SepOptions = options_of(&stored, "sep");
        assert_eq!(
            sep,
            nbagent::SepOptions {
                delta: 0.8,
                trains: nbagent::SlotRule::Opened,
                enabled: true,
                lora_first_stage: true,
                latent_init: nbagent::LatentInit::Independent
            }
        );
        // a stored setting that has the table keeps it
        let kept = stored_setting(&serde_json::to_string(&new).unwrap(), &src).unwrap();
        assert_eq!(kept, new);
        let err = stored_setting("{\"name\": 3}", &src).unwrap_err().to_string();
        assert!(err.contains("setting.json"), "{err}");
    }

    /// Runs and reports tell NBAgent's variants apart; the shipped options have no label.
    #[test]
    fn variants_label_runs() {
        let base = crate::config::setting::PRESETS.iter().find(|p| p.0 == "kitchen-5-1").unwrap().1;
        assert_eq!(run_label(&checked(base).unwrap()), "nbagent");
        let opened = base.replace("trains = \"routed\"", "trains = \"opened\"");
        assert_eq!(run_label(&checked(&opened).unwrap()), "nbagent/opened");
        let both = opened.replace("delta = 0.8", "delta = 0.9");
        assert_eq!(run_label(&checked(&both).unwrap()), "nbagent/opened-delta0.9");
        let er = base.replace("method = \"nbagent\"", "method = \"er\"");
        assert_eq!(run_label(&checked(&er.replace("trains = \"routed\"", "trains = \"opened\"")).unwrap()), "er");
        // the paper's module ablations, its hyper-parameter sweeps and memory sizes
        let with = |extra: &str| run_label(&checked(&format!("{base}\n{extra}")).unwrap());
        let no_sep = base.replace("trains = \"routed\"", "trains = \"routed\"\nenabled = false");
        assert_eq!(run_label(&checked(&no_sep).unwrap()), "nbagent/no-sep");
        let no_srd = base.replace("lambda = 0.2", "lambda = 0.0");
        assert_eq!(run_label(&checked(&no_srd).unwrap()), "nbagent/no-srd");
        let both = no_sep.replace("lambda = 0.2", "lambda = 0.0");
        assert_eq!(run_label(&checked(&both).unwrap()), "nbagent/no-sep-no-srd");
        assert_eq!(run_label(&checked(&base.replace("lambda = 0.2", "lambda = 0.5")).unwrap()), "nbagent/lambda2-0.5");
        assert_eq!(with("[ssr]\nlambda1 = 0.3"), "nbagent/lambda1-0.3");
        assert_eq!(with("[ssr]\nenabled = false"), "nbagent/no-ssr");
        assert_eq!(run_label(&checked(&base.replace("memory = 4", "memory = 6")).unwrap()), "nbagent/mem6");
        assert_eq!(run_label(&checked(&er.replace("memory = 4", "memory = 2")).unwrap()), "er/mem2");
        // without SEP NBAgent is PerAct's model, trained whole in every stage
        let s = for_method(&checked(&no_sep).unwrap()).unwrap();
        assert_eq!(s.model(), crate::model::perceiver::ModelKind::Plain);
        assert!(s.trainable("blocks.0.attn.to_q.weight", 3, None));
        // `[sep] lora_first_stage = false`: a slot's latents train in the first stage, its LoRA
        // only from the second; the shipped rule trains both from the first
        let later = base.replace("trains = \"routed\"", "trains = \"routed\"\nlora_first_stage = false");
        assert_eq!(run_label(&checked(&later).unwrap()), "nbagent/lora-later");
        // `[sep] latent_init = "shared"`: a label of its own, and a first stage of its own
        let shared = base.replace("trains = \"routed\"", "trains = \"routed\"\nlatent_init = \"shared\"");
        assert_eq!(run_label(&checked(&shared).unwrap()), "nbagent/shared-latents");
        let (a, b) = (for_method(&checked(&shared).unwrap()).unwrap(), for_method(&checked(base).unwrap()).unwrap());
        assert!(a.shared_latent_init() && !b.shared_latent_init());
        assert_ne!(a.first_stage(), b.first_stage());
        let bad = base.replace("trains = \"routed\"", "trains = \"routed\"\nlatent_init = \"copied\"");
        let err = format!("{:#}", checked(&bad).unwrap_err());
        assert!(err.contains("latent_init") && err.contains("independent") && err.contains("shared"), "{err}");
        let mut bank = crate::model::sep::SkillBank::new(4, 2, 0.8);
        bank.learn(&[1.0, 0.0], 0);
        bank.record(0, 0, false);
        let (lora, lat) = ("sep.lora.self_attn0.to_q.0.b", "sep.latents.0");
        let later = for_method(&checked(&later).unwrap()).unwrap();
        assert!(!later.trainable(lora, 0, Some(&bank)) && later.trainable(lat, 0, Some(&bank)));
        bank.record(0, 1, false);
        assert!(later.trainable(lora, 1, Some(&bank)));
        let shipped = for_method(&checked(base).unwrap()).unwrap();
        assert!(shipped.trainable(lora, 0, Some(&bank)) && shipped.trainable(lat, 0, Some(&bank)));
        assert_ne!(later.first_stage(), shipped.first_stage());
    }

    /// The registry's names are unique, every one builds a strategy of its own name, and each
    /// options table belongs to one method, except `[ssr]`, which NBAgent and GNFactor share.
    #[test]
    fn the_registry_names_each_method_once() {
        let mut names: Vec<&str> = METHODS.iter().map(|m| m.name).collect();
        assert_eq!(names, ["ft", "er", "lwf", "icarl", "podnet", "clora", "m2distill", "nbagent", "joint", "gnfactor"]);
        names.sort();
        names.dedup();
        assert_eq!(names.len(), METHODS.len());
        let joint = crate::config::setting::PRESETS.iter().find(|p| p.0 == "kitchen-joint").unwrap().1;
        let mut s = checked(joint).unwrap();
        for m in METHODS {
            s.method = m.name.to_string();
            assert_eq!((m.build)(&s).name(), m.name);
        }
        let mut tables: Vec<&str> = METHODS.iter().flat_map(|m| m.options.iter().map(|o| o.0)).collect();
        tables.sort();
        assert_eq!(tables, ["clora", "icarl", "lwf", "m2distill", "podnet", "sep", "srd", "ssr", "ssr"]);
    }
}
