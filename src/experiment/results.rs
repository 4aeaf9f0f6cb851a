//! After a stage: evaluate in closed loop and write the run's results (the matrix of the stages
//! so far, the paper's metrics, every episode, compute figures, provenance). `nbagent eval --run`
//! re-evaluates a finished run through the same code (`reevaluate`).

use crate::config::setting::{Routing, Setting};
use crate::config::SimConfig;
use crate::data::memory::ReplayMemory;
use crate::eval::metrics::Matrix;
use crate::eval::report::{Compute, Results, RESULTS_FORMAT};
use crate::eval::SkillEval;
use crate::lang::TextEncoder;
use crate::model::policy::Policy;
use crate::provenance::Provenance;
use crate::train::checkpoint;
use crate::train::step::StageSummary;
use anyhow::{bail, Result};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// How a stage is evaluated: the setting's test episodes per skill, action limit and routing.
#[derive(Debug, Clone, Copy)]
pub struct EvalPlan {
    pub episodes: usize,
    pub max_actions: usize,
    pub routing: Routing,
    pub threads: usize,
}

/// A user's changes to a setting's evaluation (`nbagent eval --episodes/--max-actions/--routing`).
#[derive(Debug, Clone, Copy, Default)]
pub struct PlanOverride {
    pub episodes: Option<usize>,
    pub max_actions: Option<usize>,
    pub routing: Option<Routing>,
}

impl EvalPlan {
    /// This plan with `o`'s changes.
    pub fn with(self, o: PlanOverride) -> EvalPlan {
        EvalPlan {
            episodes: o.episodes.unwrap_or(self.episodes),
            max_actions: o.max_actions.unwrap_or(self.max_actions),
            routing: o.routing.unwrap_or(self.routing),
            threads: self.threads,
        }
    }

    pub fn of(setting: &Setting, threads: usize) -> EvalPlan {
        EvalPlan {
            episodes: setting.eval.episodes,
            max_actions: setting.eval.max_actions,
            routing: setting.routing,
            threads,
        }
    }
}

/// The skills evaluated after stage `m`: those learned so far, or every skill of the setting
/// with `[eval] all_skills` (which fills the matrix's upper triangle, for Novel before learning).
pub fn skills_after(setting: &Setting, m: usize) -> Vec<String> {
    if setting.eval.all_skills {
        setting.skills_in_order()
    } else {
        setting.stages[..=m].iter().flat_map(|s| s.skills.clone()).collect()
    }
}

/// Evaluate `skills` in closed loop after stage `m` (0-based, for the messages); `owners` gives
/// each SEP slot's skill, for oracle routing.
#[allow(clippy::too_many_arguments)]
pub fn evaluate_skills(
    policy: &Policy,
    enc: &TextEncoder,
    setting: &Setting,
    sim: &SimConfig,
    skills: &[String],
    threads: usize,
    owners: &[String],
    m: usize,
) -> Result<Vec<SkillEval>> {
    evaluate_with(policy, enc, sim, skills, EvalPlan::of(setting, threads), owners, m)
}

/// Evaluate `skills` in closed loop as `plan` says, after stage `m` (for the messages).
pub fn evaluate_with(
    policy: &Policy,
    enc: &TextEncoder,
    sim: &SimConfig,
    skills: &[String],
    plan: EvalPlan,
    owners: &[String],
    m: usize,
) -> Result<Vec<SkillEval>> {
    let mut out = Vec::new();
    for sk in skills {
        let oracle = owners.iter().position(|o| o == sk);
        let t0 = Instant::now();
        let r = crate::eval::evaluate_skill(
            policy,
            enc,
            sim,
            sk,
            plan.episodes,
            plan.max_actions,
            plan.threads,
            plan.routing,
            oracle,
        )?;
        eprintln!("  eval after stage {}: {sk}: {:.1}% ({:.1} s)", m + 1, r.success, t0.elapsed().as_secs_f64());
        out.push(r);
    }
    Ok(out)
}

/// The success matrix of the evaluations so far, over every skill of the setting.
pub fn matrix_of(setting: &Setting, evals: &[Vec<SkillEval>]) -> Matrix {
    let skills = setting.skills_in_order();
    let stage_of: Vec<usize> =
        skills.iter().map(|sk| setting.stages.iter().position(|st| st.skills.contains(sk)).unwrap_or(0)).collect();
    let rows = evals
        .iter()
        .map(|row| {
            skills.iter().map(|sk| row.iter().find(|e| &e.skill == sk).map_or(f64::NAN, |e| e.success)).collect()
        })
        .collect();
    Matrix { skills, stage_of, rows }
}

fn weights_bytes(dir: &Path) -> u64 {
    std::fs::metadata(dir.join("model.safetensors")).map(|m| m.len()).unwrap_or(0)
}

/// Share of the last evaluation's episodes of the skills learned so far whose instruction went
/// to a slot opened for that skill (SEP's routing accuracy).
fn routing_accuracy(setting: &Setting, evals: &[Vec<SkillEval>], owners: &[String]) -> f64 {
    let m = evals.len();
    let seen: Vec<String> = setting.stages[..m].iter().flat_map(|s| s.skills.clone()).collect();
    let (mut hit, mut n) = (0usize, 0usize);
    for e in evals[m - 1].iter().filter(|e| seen.contains(&e.skill)) {
        for o in &e.episodes {
            n += 1;
            if o.slot.and_then(|h| owners.get(h)).is_some_and(|own| own == &e.skill) {
                hit += 1;
            }
        }
    }
    100.0 * hit as f64 / n.max(1) as f64
}

/// Write results.json and the reports for the stages done so far into run directory `root`.
#[allow(clippy::too_many_arguments)]
pub fn write(
    setting: &Setting,
    root: &Path,
    evals: &[Vec<SkillEval>],
    summaries: &[StageSummary],
    owners: &[String],
    sep: bool,
    eval_seconds: f64,
    provenance: &[Provenance],
) -> Result<()> {
    if evals.is_empty() {
        return Ok(());
    }
    let matrix = matrix_of(setting, evals);
    // an unfinished run: the metrics of its last finished stage, over the skills learned by then
    let metrics = match matrix.learned_by(evals.len() - 1).metrics() {
        Ok(m) => m,
        Err(e) => {
            eprintln!("no metrics yet: {e}");
            return Ok(());
        }
    };
    let iters: u64 = summaries.iter().map(|s| s.iterations).sum();
    let secs: f64 = summaries.iter().map(|s| s.seconds).sum();
    let last_dir = summaries.last().map(|s| checkpoint::stage_dir(root, s.stage, s.iterations));
    // the replay memory the last stage trained with (episode files it keeps)
    let mem_bytes = ReplayMemory::load(&root.join("memory.json"))
        .map(|mm| mm.episodes().map(|(_, r)| std::fs::metadata(&r.file).map(|x| x.len()).unwrap_or(0)).sum())
        .unwrap_or(0);
    let r = Results {
        format: RESULTS_FORMAT.into(),
        setting: setting.name.clone(),
        method: setting.method.clone(),
        seed: setting.seed,
        order: setting.order,
        matrix,
        metrics,
        evals: evals.to_vec(),
        compute: Compute {
            total_params: summaries.first().map_or(0, |s| s.total_params),
            trainable_params: summaries.iter().map(|s| s.trainable_params).collect(),
            seconds_per_100_iterations: if iters > 0 { 100.0 * secs / iters as f64 } else { 0.0 },
            train_seconds: secs,
            eval_seconds,
            checkpoint_bytes: last_dir.map(|d| weights_bytes(&d)).unwrap_or(0),
            memory_bytes: mem_bytes,
        },
        routing_accuracy: sep.then(|| routing_accuracy(setting, evals, owners)),
        provenance: provenance.to_vec(),
        stages_total: setting.stages.len(),
        first_stage_from: super::share::record_of(root),
        stage_losses: Vec::new(),
    };
    r.write(root)
}

/// The most recent run under `runs`: the run directory (one with a `setting.json`) whose
/// results or checkpoints changed last.
pub fn latest_run(runs: &Path) -> Result<PathBuf> {
    let entries = std::fs::read_dir(runs).map_err(|e| {
        anyhow::anyhow!("no run to evaluate: cannot read {} ({e}); give --run or --checkpoint", runs.display())
    })?;
    let mut best: Option<(std::time::SystemTime, PathBuf)> = None;
    for e in entries.flatten() {
        let dir = e.path();
        if !dir.join("setting.json").is_file() {
            continue;
        }
        let changed = ["results.json", "checkpoints", "setting.json"]
            .iter()
            .filter_map(|f| std::fs::metadata(dir.join(f)).and_then(|m| m.modified()).ok())
            .max();
        if let Some(t) = changed {
            if best.as_ref().is_none_or(|(b, _)| t > *b) {
                best = Some((t, dir));
            }
        }
    }
    best.map(|b| b.1)
        .ok_or_else(|| anyhow::anyhow!("no run directory under {}: give --run or --checkpoint", runs.display()))
}

/// The setting a run directory trains (its `setting.json`).
pub fn run_setting(run: &Path) -> Result<Setting> {
    use anyhow::Context;
    let p = run.join("setting.json");
    let text = std::fs::read_to_string(&p)
        .with_context(|| format!("{} is not a run directory (no setting.json)", run.display()))?;
    crate::strategy::stored_setting(&text, &crate::config::Source(p.clone()))
        .with_context(|| format!("{}: not a setting", p.display()))
}

/// What `reevaluate` computed: the matrix of the stages it found and their evaluations.
pub struct Reevaluated {
    pub matrix: Matrix,
    pub evals: Vec<Vec<SkillEval>>,
}

/// Re-evaluate every finished stage of run directory `run` from its stage-final checkpoints, as
/// the run evaluated them (its setting's action limit and routing, each slot's owner for oracle
/// routing, unless `change` says otherwise), over `skills` (default: the stage's, as in training).
pub fn reevaluate(
    run: &Path,
    sim: &SimConfig,
    cache: &Path,
    skills: Option<&[String]>,
    change: PlanOverride,
    threads: usize,
) -> Result<Reevaluated> {
    let setting = run_setting(run)?;
    let plan = EvalPlan::of(&setting, threads).with(change);
    // every checkpoint is opened before the first episode runs: a damaged one is named at once
    let mut stages: Vec<(PathBuf, Policy, Vec<String>)> = Vec::new();
    for (m, st) in setting.stages.iter().enumerate() {
        let dir = checkpoint::stage_dir(run, m, st.iterations);
        if !dir.join("state.json").is_file() {
            break;
        }
        let (policy, state) = checkpoint::open_policy(&dir)?;
        let policy = policy.with_lifter(cache)?;
        let owners = serde_json::from_value(state.extra.get("owners").cloned().unwrap_or_default()).unwrap_or_default();
        stages.push((dir, policy, owners));
    }
    if stages.is_empty() {
        bail!("{}: no finished stage to evaluate", run.display());
    }
    let mut evals = Vec::new();
    for (m, (_, policy, owners)) in stages.iter().enumerate() {
        let enc = TextEncoder::load(cache, policy.cfg.lang_len)?;
        let sk = match skills {
            Some(s) => s.to_vec(),
            None => skills_after(&setting, m),
        };
        evals.push(evaluate_with(policy, &enc, sim, &sk, plan, owners, m)?);
    }
    Ok(Reevaluated { matrix: matrix_of(&setting, &evals), evals })
}
