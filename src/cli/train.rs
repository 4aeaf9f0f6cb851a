//! `nbagent train --setting NAME|PATH`: train a setting's stages (see `experiment`).

use crate::config::Setting;
use crate::experiment::{run as train, RunOptions};
use anyhow::{Context, Result};
use clap::Args;
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct TrainArgs {
    #[command(flatten)]
    pub dev: super::DeviceArgs,
    /// A built-in setting (kitchen-joint, living-joint) or a TOML file.
    #[arg(long)]
    pub setting: String,
    /// Run directory (default runs/<setting>-<method>-seed<seed>).
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// Where `nbagent demos` wrote the episodes.
    #[arg(long, default_value = "data")]
    pub data: PathBuf,
    /// Cache of the text encoder's wheel (default $NBAGENT_CACHE, else ~/.cache/nbagent).
    #[arg(long)]
    pub cache_dir: Option<PathBuf>,
    /// Compute threads (candle's matmuls and data loading); same seed and threads, same bits.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Continue the run in --run from its last checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Override every stage's iterations (quick runs; recorded in the run's setting.json).
    #[arg(long)]
    pub iterations: Option<u64>,
    /// Override the seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override the method: ft, er, lwf, icarl, podnet, clora, m2distill, nbagent, joint, gnfactor (`strategy::METHODS`).
    #[arg(long)]
    pub method: Option<String>,
    /// Task order (1 = the paper's IDs; 2 and 3 are the setting's fixed permutations).
    #[arg(long)]
    pub order: Option<usize>,
    /// Override the evaluation episodes per skill.
    #[arg(long)]
    pub eval_episodes: Option<usize>,
    /// Simulator config (default: the built-in configs/sim.toml).
    #[arg(long)]
    pub sim_config: Option<PathBuf>,
    /// Skip the closed-loop evaluation after each stage.
    #[arg(long)]
    pub no_eval: bool,
    /// Do not record missing demonstrations (by default `train` runs `nbagent demos` for every
    /// skill whose training episodes are not all in --data).
    #[arg(long)]
    pub no_record: bool,
    /// Which checkpoints to keep: `all` (every `checkpoint_every` iterations and each stage's end)
    /// or `stage-ends` (each finished stage's final checkpoint and the newest of the stage in
    /// progress: what --resume, `eval --run` and a shared first stage read; a kitchen-5-1 NBAgent
    /// run then holds 6 checkpoints instead of 33).
    #[arg(long, default_value = "all", value_parser = ["all", "stage-ends"])]
    pub keep_checkpoints: String,
    /// Stop after this many iterations as if killed (to test --resume).
    #[arg(long, hide = true)]
    pub stop_after: Option<u64>,
    /// Take the first stage from this finished run (FT, ER, LwF, iCaRL, PODNet or M2Distill, the
    /// same setting and seed) once this run's own first iterations have given the same bits.
    #[arg(long)]
    pub first_stage_from: Option<PathBuf>,
    /// Data parallel over this many GPUs, one process each (ranks on cuda:0 .. cuda:N-1,
    /// gradients all-reduced through NCCL); needs `--device cuda` and a `--features nccl` build.
    #[arg(long, default_value_t = 1)]
    pub gpus: usize,
    /// This process's rank in a `--gpus` run (set by the launcher for the ranks it starts).
    #[arg(long, hide = true)]
    pub rank: Option<usize>,
}

/// The setting a `train` (or one run of a `sweep`) trains: the preset or file, then the flags
/// that override it, each checked by name.
pub fn build_setting(
    name: &str,
    method: Option<&str>,
    order: Option<usize>,
    seed: Option<u64>,
    iterations: Option<u64>,
    eval_episodes: Option<usize>,
) -> Result<Setting> {
    let mut setting = Setting::load(name)?;
    crate::sim::tasks::check_setting(&setting)?;
    if let Some(o) = order {
        setting = setting.with_order(o, std::path::Path::new(name))?;
    }
    if let Some(m) = method {
        crate::strategy::method(m).map_err(|allowed| anyhow::anyhow!("--method {m:?}: {allowed}"))?;
        setting.method = m.to_string();
    }
    // the method's checks (joint is one stage) and every method's table, defaults filled in
    crate::strategy::check_setting(&mut setting, &crate::config::Source(PathBuf::from(name))).map_err(
        |e| match method {
            Some(m) => anyhow::anyhow!("--method {m}: {e}"),
            None => e.into(),
        },
    )?;
    if let Some(n) = eval_episodes {
        if !(1..=10_000).contains(&n) {
            anyhow::bail!("--eval-episodes {n}: give 1 to 10000");
        }
        setting.eval.episodes = n;
    }
    if let Some(n) = iterations {
        if !(1..=10_000_000).contains(&n) {
            anyhow::bail!("--iterations {n}: give 1 to 10000000");
        }
        setting.stages.iter_mut().for_each(|s| s.iterations = n);
        if setting.train.warmup > n {
            // a quick run (e.g. the bit checks at --iterations 30): allowed, but said
            eprintln!(
                "note: --iterations {n} is below the setting's warm-up of {} iterations: the learning rate never \
                 reaches its peak",
                setting.train.warmup
            );
        }
    }
    if let Some(s) = seed {
        setting.seed = s;
    }
    Ok(setting)
}

/// `runs/<setting>-<method>-seed<seed>`, with `-order<o>` for task orders other than the first
/// and the method's variant after its name (`kitchen-5-1-nbagent-opened-seed0`).
pub fn default_run_dir(root: &std::path::Path, setting: &Setting) -> PathBuf {
    let order = if setting.order == 1 { String::new() } else { format!("-order{}", setting.order) };
    let label = crate::strategy::run_label(setting).replace('/', "-");
    root.join(format!("{}-{label}-seed{}{order}", setting.name, setting.seed))
}

pub fn run(a: TrainArgs) -> Result<i32> {
    crate::util::check_threads(a.threads)?;
    let on_cuda = a.dev.spec()? != crate::device::DeviceSpec::Cpu;
    crate::train::dist::Ranks::check_gpus(a.gpus, on_cuda)?;
    match a.rank {
        // a rank the launcher started: its own GPU
        Some(r) => super::DeviceArgs { device: format!("cuda:{r}"), ..a.dev.clone() }.apply()?,
        None => a.dev.apply()?,
    }
    crate::util::check_dir_flag("--data", &a.data)?;
    if let Some(d) = &a.run {
        crate::util::check_dir_flag("--run", d)?;
    }
    if let Some(d) = &a.cache_dir {
        crate::util::check_dir_flag("--cache-dir", d)?;
    }
    crate::util::set_compute_threads(a.threads);
    let setting = build_setting(&a.setting, a.method.as_deref(), a.order, a.seed, a.iterations, a.eval_episodes)?;
    let sim = crate::config::SimConfig::load(a.sim_config.as_deref())?;
    let run_dir = a.run.clone().unwrap_or_else(|| default_run_dir(std::path::Path::new("runs"), &setting));
    if a.resume && !run_dir.join("setting.json").is_file() {
        anyhow::bail!("--resume: {} is not a run directory (no setting.json)", run_dir.display());
    }
    if !a.no_record && a.rank.is_none() {
        record_missing(&setting, &a.data, a.threads)?;
    }
    let donor = match &a.first_stage_from {
        Some(_) if a.gpus > 1 || a.rank.is_some() => {
            anyhow::bail!("--first-stage-from: one process only (not with --gpus {})", a.gpus)
        }
        Some(d) => Some(
            crate::experiment::share::check(d, &setting, a.threads, !a.no_eval)
                .with_context(|| format!("--first-stage-from {}", d.display()))?,
        ),
        None => None,
    };
    let gpus = super::gpus::start(a.gpus, a.rank, &run_dir)?;
    let opts = RunOptions {
        data: a.data.clone(),
        run_dir: gpus.run_dir.clone(),
        cache: crate::lang::cache_dir(a.cache_dir.as_deref()),
        threads: a.threads,
        resume: a.resume,
        stop_after: a.stop_after,
        progress: gpus.ranks.rank == 0,
        label: String::new(),
        sim,
        evaluate: !a.no_eval && gpus.ranks.rank == 0,
        ranks: gpus.ranks.clone(),
        first_stage_from: donor,
        keep: keep_checkpoints(&a.keep_checkpoints),
    };
    let summary = train(&setting, &opts)?;
    gpus.wait()?;
    for s in &summary.stages {
        println!(
            "stage {}: {} skill(s), {} iterations in {:.1} s ({:.2} it/s), final loss {:.3}, {} of {} parameters trained",
            s.stage + 1,
            s.skills.len(),
            s.iterations,
            s.seconds,
            s.iterations as f64 / s.seconds.max(1e-9),
            s.final_loss,
            s.trainable_params,
            s.total_params
        );
    }
    println!("{} {}", if summary.finished { "finished:" } else { "stopped:" }, run_dir.display());
    Ok(0)
}

/// Record the training demos of every skill of `setting` that has fewer than it needs.
pub fn record_missing(setting: &Setting, data: &std::path::Path, threads: usize) -> Result<()> {
    let mut by_suite: std::collections::BTreeMap<&'static str, Vec<String>> = Default::default();
    for sk in setting.skills_in_order() {
        // too few files, or a file this build does not read (damaged, or another format
        // version): `demos` records over every file that does not read back, whichever it is
        let ok = crate::train::data::episode_files(data, &sk, setting.episodes)
            .is_ok_and(|files| files.iter().all(|f| crate::data::Episode::read(f).is_ok()));
        if !ok {
            by_suite.entry(crate::sim::tasks::lookup(&sk)?.suite.name()).or_default().push(sk);
        }
    }
    for (suite, skills) in by_suite {
        eprintln!("recording the missing demonstrations of {} ({suite})", skills.join(", "));
        let args = [
            "nbagent".to_string(),
            "demos".into(),
            "--suite".into(),
            suite.into(),
            "--skills".into(),
            skills.join(","),
            "--episodes".into(),
            setting.episodes.to_string(),
            "--split".into(),
            "train".into(),
            "--out".into(),
            data.display().to_string(),
            "--threads".into(),
            threads.to_string(),
        ];
        let cli = <super::Cli as clap::Parser>::try_parse_from(args)?;
        let code = super::run(cli)?;
        if code != 0 {
            anyhow::bail!("recording demonstrations of {} failed", skills.join(", "));
        }
    }
    Ok(())
}

/// `--keep-checkpoints` (clap has checked the value).
pub fn keep_checkpoints(v: &str) -> crate::train::checkpoint::Keep {
    match v {
        "stage-ends" => crate::train::checkpoint::Keep::StageEnds,
        _ => crate::train::checkpoint::Keep::All,
    }
}
