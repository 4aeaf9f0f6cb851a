//! Starting a run, or resuming a killed one: the setting must be the run's own, the thread count
//! the one it was trained with; the last checkpoint gives the weights, the skill bank, the stage
//! summaries and evaluations so far. Nothing on disk changes until every file to be loaded has
//! read (`Run::start_once`, called once the stage's optimiser state has loaded).

use super::RunOptions;
use crate::config::setting::Setting;
use crate::config::ModelConfig;
use crate::eval::SkillEval;
use crate::lang::TextEncoder;
use crate::model::policy::Policy;
use crate::provenance::Provenance;
use crate::strategy::{for_method, Strategy};
use crate::train::checkpoint::{self, State};
use crate::train::data::Batcher;
use crate::train::lamb::LambConfig;
use crate::train::step::{truncate_log, StageSummary};
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

/// A run in progress: what it trains and where it stands.
pub struct Run<'a> {
    pub setting: &'a Setting,
    pub opts: &'a RunOptions,
    pub cfg: ModelConfig,
    pub strategy: Box<dyn Strategy>,
    pub enc: TextEncoder,
    pub policy: Policy,
    pub lamb: LambConfig,
    pub state: State,
    pub summaries: Vec<StageSummary>,
    pub evals: Vec<Vec<SkillEval>>,
    /// The skill that opened each SEP slot.
    pub owners: Vec<String>,
    pub eval_seconds: f64,
    pub provenance: Vec<Provenance>,
    pub batcher: Batcher,
    /// SSR's semantic teacher, loaded when an episode's cached maps must be computed.
    pub teacher_net: Option<crate::teacher::cache::LazyTeacher>,
    /// The checkpoint whose optimiser state the first stage of this process loads.
    pub resumed_opt: Option<PathBuf>,
    /// Iterations trained by this process (for `stop_after`).
    pub done_this_process: u64,
    /// Seconds the current stage has trained, in this process and the ones before it (up to the
    /// checkpoint it resumed from): a resumed stage's time is its whole time.
    pub stage_seconds: f64,
    /// The log's cut-back point, until the deferred start has happened.
    pending_start: Option<(usize, u64)>,
    /// Stop the stage's loop at this iteration (a shared first stage's comparison).
    pub pause_at: Option<u64>,
    /// This process's hold on the run directory, for as long as the run is open.
    _lock: super::lock::RunLock,
}

/// The keys in which the run directory's stored setting (read as that run trained it,
/// `strategy::stored_setting`) differs from `setting`, other methods' tables left out (ER does
/// not read `[sep]`); empty when they are the same.
pub fn setting_differs(root: &Path, setting: &Setting) -> Result<Vec<String>> {
    let path = root.join("setting.json");
    let text = std::fs::read_to_string(&path).with_context(|| format!("{} is not a run directory", root.display()))?;
    let src = crate::config::Source(path);
    let stored = crate::strategy::stored_setting(&text, &src)?;
    let mut now = setting.clone();
    crate::strategy::check_setting(&mut now, &src)?;
    let (mut was, mut now) = (serde_json::to_value(&stored)?, serde_json::to_value(&now)?);
    let own: Vec<&str> =
        crate::strategy::method(&setting.method).map(|m| m.options.iter().map(|o| o.0).collect()).unwrap_or_default();
    let others: Vec<&str> = crate::strategy::METHODS
        .iter()
        .flat_map(|m| m.options.iter().map(|o| o.0))
        .filter(|t| !own.contains(t))
        .collect();
    for v in [&mut was, &mut now] {
        if let serde_json::Value::Object(o) = v {
            o.retain(|k, _| !others.contains(&k.as_str()));
        }
    }
    Ok(match (&was, &now) {
        (serde_json::Value::Object(a), serde_json::Value::Object(b)) => {
            let mut keys: Vec<String> = b.keys().filter(|k| a.get(*k) != b.get(*k)).cloned().collect();
            keys.extend(a.keys().filter(|k| !b.contains_key(*k)).cloned());
            keys
        }
        _ if was != now => vec!["(the whole setting)".into()],
        _ => Vec::new(),
    })
}

/// `--resume` needs the run's own setting (compared as settings, not as text: a run written
/// before a defaulted key was added reads with that key's default and still resumes); a new run
/// needs an empty directory. Returns the run's last checkpoint.
fn check_directory(setting: &Setting, root: &Path, resume: bool) -> Result<Option<PathBuf>> {
    let latest = checkpoint::latest(root)?;
    if resume {
        let keys = setting_differs(root, setting).with_context(|| format!("--resume: {}", root.display()))?;
        if !keys.is_empty() {
            bail!(
                "--resume: {} was started with another setting (differs in {keys:?}; see its setting.json)",
                root.display()
            );
        }
    } else if latest.is_some() || root.join("setting.json").exists() {
        bail!(
            "run directory {} already holds a run: pass --resume to continue it, or choose another --run",
            root.display()
        );
    }
    Ok(latest)
}

/// Who computes this run, appended to who computed it before: a resume on another thread count
/// would give other bits (refused); on another CPU or SIMD level it goes on, recorded (the
/// results name every machine).
fn provenance_of(root: &Path, resume: bool, threads: usize) -> Result<Vec<Provenance>> {
    let here = Provenance::current(threads);
    let path = root.join("provenance.json");
    let mut provenance: Vec<Provenance> = if resume && path.exists() {
        let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{}: not a provenance list", path.display()))?
    } else {
        Vec::new()
    };
    if let Some(first) = provenance.first() {
        if first.threads != here.threads {
            bail!(
                "--resume: {} was trained with --threads {} and this is --threads {}: the same bits need the same \
                 thread count (pass --threads {})",
                root.display(),
                first.threads,
                here.threads,
                first.threads
            );
        }
        if !first.same_bits(&here) || first.cpu != here.cpu {
            eprintln!(
                "warning: {} was started as {} and continues as {}: its bits will differ from an uninterrupted run's",
                root.display(),
                first.describe(),
                here.describe()
            );
        }
    }
    if provenance.last() != Some(&here) {
        provenance.push(here);
    }
    Ok(provenance)
}

impl<'a> Run<'a> {
    pub fn open(setting: &'a Setting, opts: &'a RunOptions) -> Result<Run<'a>> {
        crate::sim::tasks::check_setting(setting)?;
        crate::strategy::check_setting(
            &mut setting.clone(),
            &crate::config::Source(opts.run_dir.join("setting.json")),
        )?;
        let cfg = setting.model_config()?;
        if cfg.lang_dim != crate::lang::DIM {
            bail!("model lang_dim = {} but the text encoder gives {} features", cfg.lang_dim, crate::lang::DIM);
        }
        let strategy = for_method(setting)?;
        let root = &opts.run_dir;
        check_directory(setting, root, opts.resume)?;
        std::fs::create_dir_all(root).with_context(|| format!("cannot create {}", root.display()))?;
        let lock = super::lock::RunLock::acquire(root)?;
        // a process that held the lock may have written the run in the meantime: read it now
        let latest = if opts.resume { checkpoint::latest(root)? } else { check_directory(setting, root, false)? };
        let provenance = provenance_of(root, opts.resume, opts.threads)?;
        if !opts.resume {
            crate::util::write_atomic(&root.join("setting.json"), serde_json::to_string_pretty(setting)?.as_bytes())?;
        }
        let enc = TextEncoder::load(&opts.cache, cfg.lang_len)?;
        let kind = strategy.model();
        let mut policy = Policy::new(&cfg, kind, setting.seed)?;
        if strategy.shared_latent_init() {
            policy.share_latent_init(setting.seed)?;
        }
        if let Some(ssr) = strategy.ssr() {
            policy = policy.with_ssr(ssr.nerf(), setting.seed)?;
        }
        let mut policy = policy.with_lifter(&opts.cache)?;
        if let Some(b) = policy.bank.as_mut() {
            // the setting's threshold (a resumed run reads its bank, delta included, from its checkpoint)
            b.delta = strategy.delta();
        }
        let lamb = LambConfig { lr: setting.train.lr, ..LambConfig::default() };
        let state = State {
            format: checkpoint::FORMAT.into(),
            setting: setting.name.clone(),
            method: setting.method.clone(),
            model: cfg.clone(),
            sep: kind == crate::model::perceiver::ModelKind::Sep,
            clora: kind == crate::model::perceiver::ModelKind::CLora,
            ssr: policy.ssr.as_ref().map(|s| *s.head.config()),
            stage: 0,
            iteration: 0,
            stage_done: false,
            optimizer_steps: 0,
            lamb,
            bank: policy.bank.clone(),
            train_seconds: 0.0,
            extra: serde_json::Value::Null,
        };
        let mut batcher = Batcher::new(&cfg)?;
        batcher.ssr_rays = strategy.ssr().map_or(0, |s| s.rays);
        // SSR's semantic targets and `teacher_voxels`' lifted features come from the one teacher
        let needs_teacher = strategy.ssr().is_some_and(|s| s.has_teacher()) || cfg.teacher_voxels > 0;
        let strategy_teacher = needs_teacher.then(|| match &policy.lifter {
            Some(t) => crate::teacher::cache::LazyTeacher::loaded(&opts.cache, t.clone()),
            None => crate::teacher::cache::LazyTeacher::new(&opts.cache),
        });
        let mut run = Run {
            setting,
            opts,
            cfg,
            strategy,
            enc,
            policy,
            lamb,
            state,
            summaries: Vec::new(),
            evals: Vec::new(),
            owners: Vec::new(),
            eval_seconds: 0.0,
            provenance,
            batcher,
            teacher_net: strategy_teacher,
            resumed_opt: None,
            done_this_process: 0,
            stage_seconds: 0.0,
            // a new run, or one killed before its first checkpoint: from zero, and so is its log
            pending_start: Some((0, 0)),
            pause_at: None,
            _lock: lock,
        };
        if let (true, Some(dir)) = (opts.resume, &latest) {
            run.resume_from(dir)?;
        }
        Ok(run)
    }

    /// The weights, bank and progress of checkpoint `dir`.
    pub(super) fn resume_from(&mut self, dir: &Path) -> Result<()> {
        self.state = checkpoint::load_policy(dir, &mut self.policy)?;
        let get = |k: &str| self.state.extra.get(k).cloned().unwrap_or(serde_json::Value::Null);
        self.summaries = serde_json::from_value(get("stages")).unwrap_or_default();
        self.evals = serde_json::from_value(get("evals")).unwrap_or_default();
        self.owners = serde_json::from_value(get("owners")).unwrap_or_default();
        self.eval_seconds = get("eval_seconds").as_f64().unwrap_or(0.0);
        // absent in checkpoints written before it was kept: the stage's earlier time is then lost
        self.stage_seconds = if self.state.stage_done { 0.0 } else { get("stage_seconds").as_f64().unwrap_or(0.0) };
        self.pending_start = Some((self.state.stage, self.state.iteration));
        if self.state.stage_done {
            self.state.stage += 1;
            self.state.iteration = 0;
            self.state.stage_done = false;
        } else {
            self.resumed_opt = Some(dir.to_path_buf());
        }
        eprintln!(
            "resuming {} at stage {} iteration {}",
            self.opts.run_dir.display(),
            self.state.stage + 1,
            self.state.iteration
        );
        Ok(())
    }

    /// What a start changes on disk, once: the log cut back to the checkpoint, a killed process's
    /// temporary files removed, this process recorded in `provenance.json`.
    pub fn start_once(&mut self) -> Result<()> {
        let Some((st, it)) = self.pending_start.take() else { return Ok(()) };
        let root = &self.opts.run_dir;
        truncate_log(&root.join("train_log.jsonl"), st, it)?;
        let stale = checkpoint::clean_stale(root)?;
        if stale > 0 {
            eprintln!("removed {stale} temporary file(s) a killed process left in {}", root.display());
        }
        crate::util::write_atomic(&root.join("provenance.json"), &serde_json::to_vec_pretty(&self.provenance)?)?;
        Ok(())
    }

    /// The run's progress as the checkpoint's `extra`.
    pub fn extra(&self) -> serde_json::Value {
        serde_json::json!({
            "stages": self.summaries,
            "evals": self.evals,
            "owners": self.owners,
            "eval_seconds": self.eval_seconds,
            "stage_seconds": self.stage_seconds,
        })
    }
}
