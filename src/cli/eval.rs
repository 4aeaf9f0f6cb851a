//! `nbagent eval`: re-evaluate a saved run (every stage's final checkpoint, rebuilding its matrix
//! and reports) or one checkpoint; `nbagent metrics`: the paper's metrics of a matrix a user
//! brings; `nbagent report`: the comparison table over runs.

use crate::config::setting::Routing;
use crate::eval::metrics::{round1, Matrix};
use crate::eval::report::{comparison, Results};
use crate::experiment::results::run_setting;
use crate::experiment::EvalPlan;
use crate::lang::TextEncoder;
use crate::model::policy::Policy;
use crate::train::checkpoint;
use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};

#[derive(Args, Debug)]
pub struct EvalArgs {
    #[command(flatten)]
    pub dev: super::DeviceArgs,
    /// A run directory (`nbagent train --run`): re-evaluate every stage's final checkpoint.
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// One checkpoint directory (e.g. runs/x/checkpoints/stage2-iter0002000).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Skills to evaluate (default: every skill of the run's setting).
    #[arg(long, value_delimiter = ',')]
    pub skills: Vec<String>,
    /// Test episodes per skill (default: the setting's).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Write a GIF of each skill's test episode 0 into this directory, for a person: a 320-pixel
    /// view, the motion between keyframes, the instruction and the outcome written on.
    #[arg(long)]
    pub gif: Option<PathBuf>,
    #[arg(long)]
    pub cache_dir: Option<PathBuf>,
    /// Most actions per episode (default: the setting's; 25 for a checkpoint outside a run).
    #[arg(long)]
    pub max_actions: Option<usize>,
    /// How instructions reach SEP's slots: bank (the skill bank, as the paper) or oracle (the
    /// slot the skill opened; a control). Default: the setting's.
    #[arg(long, value_parser = ["bank", "oracle"])]
    pub routing: Option<String>,
    /// With neither --run nor --checkpoint: evaluate the most recent run under this folder.
    #[arg(long, default_value = "runs")]
    pub runs: PathBuf,
    /// Episodes evaluated side by side.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
}

/// The policy of a checkpoint, the skill that opened each of its SEP slots (for oracle routing)
/// and its stage.
fn load_checkpoint(dir: &Path, cache: &Path) -> Result<(Policy, Vec<String>, usize)> {
    let (p, st) = checkpoint::open_policy(dir)?;
    let p = p.with_lifter(cache)?;
    let owners = serde_json::from_value(st.extra.get("owners").cloned().unwrap_or_default()).unwrap_or_default();
    Ok((p, owners, st.stage))
}

pub fn run(a: EvalArgs) -> Result<i32> {
    crate::util::check_threads(a.threads)?;
    a.dev.apply()?;
    if let Some(d) = &a.gif {
        crate::util::check_dir_flag("--gif", d)?;
    }
    if let Some(d) = &a.cache_dir {
        crate::util::check_dir_flag("--cache-dir", d)?;
    }
    if let Some(n) = a.episodes {
        if !(1..=10_000).contains(&n) {
            bail!("--episodes {n}: give 1 to 10000");
        }
    }
    if let Some(n) = a.max_actions {
        if !(1..=1000).contains(&n) {
            bail!("--max-actions {n}: give 1 to 1000");
        }
    }
    for sk in &a.skills {
        crate::sim::tasks::lookup(sk)?;
    }
    let change = crate::experiment::PlanOverride {
        episodes: a.episodes,
        max_actions: a.max_actions,
        routing: a.routing.as_deref().map(|r| if r == "oracle" { Routing::Oracle } else { Routing::Bank }),
    };
    if a.gif.is_some() && a.checkpoint.is_none() {
        bail!("--gif films one checkpoint's rollouts: give --checkpoint DIR");
    }
    let latest;
    let (run, checkpoint) = match (&a.run, &a.checkpoint) {
        (None, None) => {
            latest = crate::experiment::latest_run(&a.runs)?;
            println!("evaluating the most recent run: {}", latest.display());
            (Some(&latest), None)
        }
        (r, c) => (r.as_ref(), c.as_ref()),
    };
    crate::util::set_compute_threads(a.threads);
    let sim = crate::config::SimConfig::default_preset();
    let cache = crate::lang::cache_dir(a.cache_dir.as_deref());
    match (run, checkpoint) {
        (Some(run), None) => eval_run(&a, run, &sim, &cache, change),
        (None, Some(dir)) => eval_checkpoint(&a, dir, &sim, &cache, change),
        _ => bail!("give exactly one of --run DIR or --checkpoint DIR"),
    }
}

/// Every stage of a run, as training evaluated it: writes `reeval/` in the run directory.
fn eval_run(
    a: &EvalArgs,
    run: &Path,
    sim: &crate::config::SimConfig,
    cache: &Path,
    change: crate::experiment::PlanOverride,
) -> Result<i32> {
    let skills = (!a.skills.is_empty()).then_some(a.skills.as_slice());
    let re = crate::experiment::reevaluate(run, sim, cache, skills, change, a.threads)?;
    let m = &re.matrix;
    let out = run.join("reeval");
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    crate::util::write_atomic(&out.join("matrix.csv"), m.to_csv().as_bytes())?;
    crate::util::write_atomic(&out.join("evals.json"), &serde_json::to_vec_pretty(&re.evals)?)?;
    for (k, row) in re.evals.iter().enumerate() {
        for r in row {
            println!("stage {} {}: {:.1}%", k + 1, r.skill, r.success);
        }
    }
    if let Ok(x) = m.learned_by(re.evals.len() - 1).metrics() {
        print_metrics(&x);
    }
    println!("written: {}", out.display());
    Ok(0)
}

/// One checkpoint: inside a run directory with the run's skills, episode count, action limit and
/// routing; a checkpoint on its own with the paper's 25 episodes and 25 actions, routed by the
/// bank, over `--skills`. Writes `eval.json` in the checkpoint and, with `--gif`, the films.
fn eval_checkpoint(
    a: &EvalArgs,
    dir: &Path,
    sim: &crate::config::SimConfig,
    cache: &Path,
    change: crate::experiment::PlanOverride,
) -> Result<i32> {
    let (policy, owners, stage) = load_checkpoint(dir, cache)?;
    let setting = match dir.parent().and_then(|p| p.parent()) {
        Some(run) if run.join("setting.json").is_file() => Some(run_setting(run)?),
        _ => None,
    };
    let skills = match (&setting, a.skills.is_empty()) {
        (_, false) => a.skills.clone(),
        (Some(s), true) => s.skills_in_order(),
        (None, true) => bail!("{}: not inside a run directory (no ../../setting.json): give --skills", dir.display()),
    };
    let plan = match &setting {
        Some(s) => EvalPlan::of(s, a.threads),
        None => EvalPlan { episodes: 25, max_actions: 25, routing: Routing::Bank, threads: a.threads },
    }
    .with(change);
    let enc = TextEncoder::load(cache, policy.cfg.lang_len)?;
    // the same evaluation as training's
    let rows = crate::experiment::results::evaluate_with(&policy, &enc, sim, &skills, plan, &owners, stage)?;
    for r in &rows {
        let sk = &r.skill;
        println!("{sk}: {:.1}% of {} episodes", r.success, r.episodes.len());
        if let Some(gdir) = &a.gif {
            std::fs::create_dir_all(gdir).with_context(|| format!("cannot create {}", gdir.display()))?;
            let spec = crate::sim::tasks::lookup(sk)?;
            let oracle = owners.iter().position(|o| o == sk);
            let mut film = crate::eval::film::Film::new(sim);
            crate::eval::rollout(&policy, &enc, sim, spec, 0, plan.max_actions, plan.routing, oracle, Some(&mut film))?;
            let path = gdir.join(format!("{sk}.gif"));
            film.write_gif(&path)?;
            println!("  gif: {} ({} frames, test episode 0)", path.display(), film.frames.len());
        }
    }
    crate::util::write_atomic(&dir.join("eval.json"), &serde_json::to_vec_pretty(&rows)?)?;
    Ok(0)
}

fn print_metrics(x: &crate::eval::metrics::Metrics) {
    let f = |v: Option<f64>| v.map(|v| format!("{:.1}", round1(v))).unwrap_or_else(|| "-".into());
    println!("| Base | Novel | All | Avg | For |\n|---|---|---|---|---|");
    println!("| {:.1} | {} | {:.1} | {} | {} |", round1(x.base), f(x.novel), round1(x.all), f(x.avg), f(x.forgetting));
}

#[derive(Args, Debug)]
pub struct MetricsArgs {
    /// CSV: a header of skill names (optionally led by `stage`), one row per stage, success in %.
    #[arg(long)]
    pub matrix: PathBuf,
    /// Skills in the first (base) stage.
    #[arg(long)]
    pub base: usize,
}

pub fn metrics(a: MetricsArgs) -> Result<i32> {
    let text = std::fs::read_to_string(&a.matrix).with_context(|| format!("cannot read {}", a.matrix.display()))?;
    let m = Matrix::from_csv(&text, a.base, &a.matrix)?;
    print_metrics(&m.metrics()?);
    Ok(0)
}

#[derive(Args, Debug)]
pub struct ReportArgs {
    /// Run directories (each with results.json).
    #[arg(long, num_args = 1.., required = true)]
    pub runs: Vec<PathBuf>,
    /// Where to write report.md, report.csv (a row per run), episodes.csv (every episode) and, per
    /// setting, the figures <setting>-stages.png/.svg and <setting>-methods.png/.svg.
    #[arg(long, default_value = "runs/report")]
    pub out: PathBuf,
    /// Print each method's paired difference against this one (e.g. er), per seed.
    #[arg(long)]
    pub against: Option<String>,
}

/// A run's results with its method labelled by its variant (`nbagent/opened`), read from the
/// run's setting as it trained (`strategy::stored_setting`; a run without a setting.json keeps its
/// method's name).
fn labelled_results(dir: &Path) -> Result<Results> {
    let mut r = Results::read(&dir.join("results.json"))?;
    if let Ok(log) = std::fs::read_to_string(dir.join("train_log.jsonl")) {
        r.stage_losses = crate::eval::report::StageLoss::of_log(&log);
    }
    // a run written before results.json named its first stage's donor keeps it beside
    if r.first_stage_from.is_none() {
        r.first_stage_from = crate::experiment::share::record_of(dir);
    }
    if dir.join("setting.json").is_file() {
        r.method = crate::strategy::run_label(&run_setting(dir)?);
    }
    Ok(r)
}

#[derive(Args, Debug)]
pub struct CompareArgs {
    /// Run directories of side A (each with results.json), e.g. the shipped setting's seeds.
    #[arg(long, num_args = 1.., required = true)]
    pub runs: Vec<PathBuf>,
    /// Run directories of side B, paired with A's by seed and task order, e.g. a lever's seeds.
    #[arg(long = "with", num_args = 1.., required = true)]
    pub with: Vec<PathBuf>,
}

/// `nbagent compare`: prints the episode-paired comparison of two sets of runs (`eval::paired`).
pub fn compare(a: CompareArgs) -> Result<i32> {
    let read = |dirs: &[PathBuf]| dirs.iter().map(|d| labelled_results(d)).collect::<Result<Vec<_>>>();
    let c = crate::eval::paired::compare(&read(&a.runs)?, &read(&a.with)?)?;
    print!("{}", c.markdown());
    Ok(0)
}

pub fn report(a: ReportArgs) -> Result<i32> {
    crate::util::check_dir_flag("--out", &a.out)?;
    let runs: Vec<Results> = a.runs.iter().map(|r| labelled_results(r)).collect::<Result<_>>()?;
    if let Some(b) = &a.against {
        if !runs.iter().any(|r| &r.method == b) {
            let mut have: Vec<&str> = runs.iter().map(|r| r.method.as_str()).collect();
            have.sort();
            have.dedup();
            bail!("--against {b:?}: no run of that method among --runs (they hold {})", have.join(", "));
        }
    }
    let (md, csv) = comparison(&runs, a.against.as_deref());
    let episodes: String =
        std::iter::once(Results::EPISODES_HEADER.to_string()).chain(runs.iter().map(|r| r.episodes_csv())).collect();
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    crate::util::write_atomic(&a.out.join("report.md"), md.as_bytes())?;
    crate::util::write_atomic(&a.out.join("report.csv"), csv.as_bytes())?;
    crate::util::write_atomic(&a.out.join("episodes.csv"), episodes.as_bytes())?;
    let figures = crate::eval::report::report_figures(&runs, &a.out)?;
    print!("{md}");
    for f in &figures {
        println!("figure: {}.png (and .svg)", f.display());
    }
    println!("written: {}", a.out.display());
    Ok(0)
}
