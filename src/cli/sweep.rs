//! `nbagent sweep`: settings x task orders x seeds x methods in one command. Each run is the
//! ordinary run directory of `nbagent train` (`<runs>/<setting>-<method>-seed<seed>[-order<o>]`):
//! a finished run is skipped, an unfinished one resumes from its last checkpoint, a failed run
//! is reported and the others go on. `--shard I/N` takes every N-th run starting at I (0-based),
//! so a cluster's job array splits one sweep over machines (docs/experiments.md has the Slurm
//! lines); there is no scheduler here.

use super::train::{build_setting, default_run_dir, record_missing};
use crate::eval::report::Results;
use crate::experiment::{run as train, share, RunOptions};
use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Args, Debug)]
pub struct SweepArgs {
    #[command(flatten)]
    pub dev: super::DeviceArgs,
    /// Settings (built-in names or TOML files), comma-separated.
    #[arg(long, value_delimiter = ',', required = true)]
    pub settings: Vec<String>,
    /// Methods, comma-separated (ft, er, lwf, icarl, podnet, clora, m2distill, nbagent, joint, gnfactor); default each setting's own.
    #[arg(long, value_delimiter = ',')]
    pub methods: Vec<String>,
    /// Seeds, comma-separated, or a range `0..3` (0, 1, 2).
    #[arg(long, default_value = "0")]
    pub seeds: String,
    /// Task orders, comma-separated (1 = the paper's IDs).
    #[arg(long, value_delimiter = ',', default_value = "1")]
    pub orders: Vec<usize>,
    /// This machine's share: `I/N` runs every N-th run starting at run I (0-based).
    #[arg(long)]
    pub shard: Option<String>,
    /// Where the run directories go.
    #[arg(long, default_value = "runs")]
    pub runs: PathBuf,
    #[arg(long, default_value = "data")]
    pub data: PathBuf,
    #[arg(long)]
    pub cache_dir: Option<PathBuf>,
    /// Compute threads of every run (same seed and threads, same bits).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Override every stage's iterations (recorded in each run's setting.json).
    #[arg(long)]
    pub iterations: Option<u64>,
    /// Test episodes per skill after every stage (default: the setting's, the paper's 25).
    #[arg(long)]
    pub eval_episodes: Option<usize>,
    /// Copy each finished run's small files (results, matrices, per-episode CSV, setting, log,
    /// provenance; no checkpoints) to `<DIR>/<run name>/`, e.g. the repository's `results/`.
    #[arg(long)]
    pub results: Option<PathBuf>,
    /// Print the runs and their state (finished, resumable, new) and stop.
    #[arg(long)]
    pub dry_run: bool,
    /// Train every run's first stage itself. By default a run of FT, ER, LwF, iCaRL, PODNet or
    /// M2Distill takes it from a finished run of one of them beside it (same setting and seed),
    /// once its own first iterations have given the same bits (docs/experiments.md).
    #[arg(long)]
    pub no_share_first_stage: bool,
    /// Which checkpoints to keep: `all` (every `checkpoint_every` iterations and each stage's end)
    /// or `stage-ends` (each finished stage's final checkpoint and the newest of the stage in
    /// progress: what --resume, `eval --run` and a shared first stage read; a kitchen-5-1 NBAgent
    /// run then holds 6 checkpoints instead of 33).
    #[arg(long, default_value = "all", value_parser = ["all", "stage-ends"])]
    pub keep_checkpoints: String,
    /// Stop each run after this many iterations in this process, as if killed (tests of resume).
    #[arg(long, hide = true)]
    pub stop_after: Option<u64>,
}

/// Seeds as a list `0,1,2` or a half-open range `0..3`.
pub fn parse_seeds(s: &str) -> Result<Vec<u64>> {
    let bad = || anyhow::anyhow!("--seeds {s:?}: give seeds as 0,1,2 or a range 0..3");
    let seeds: Vec<u64> = if let Some((a, b)) = s.split_once("..") {
        let (a, b): (u64, u64) = (a.trim().parse().map_err(|_| bad())?, b.trim().parse().map_err(|_| bad())?);
        if b <= a {
            bail!("--seeds {s:?}: the range is empty (the end is excluded)");
        }
        if b - a > MAX_RUNS as u64 {
            bail!("--seeds {s:?}: at most {MAX_RUNS} seeds");
        }
        (a..b).collect()
    } else {
        s.split(',').map(|x| x.trim().parse::<u64>().map_err(|_| bad())).collect::<Result<_>>()?
    };
    let mut sorted = seeds.clone();
    sorted.sort_unstable();
    sorted.dedup();
    if sorted.len() != seeds.len() {
        bail!("--seeds {s:?}: a seed is listed twice");
    }
    Ok(seeds)
}

/// `I/N` with 0 <= I < N.
pub fn parse_shard(s: &str) -> Result<(usize, usize)> {
    let bad = || anyhow::anyhow!("--shard {s:?}: give I/N with 0 <= I < N, e.g. 0/4");
    let (i, n) = s.split_once('/').ok_or_else(bad)?;
    let (i, n): (usize, usize) = (i.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
    if n == 0 || i >= n {
        return Err(bad());
    }
    Ok((i, n))
}

/// The most runs one sweep lists (a guard against a typo like `--seeds 0..1000000`).
pub const MAX_RUNS: usize = 10_000;

/// One run of the sweep, resolved: its setting and directory.
pub struct Planned {
    pub setting: crate::config::Setting,
    pub dir: PathBuf,
}

/// What a run directory holds.
#[derive(Debug, PartialEq, Eq)]
pub enum State {
    New,
    /// Checkpoints or a setting, no finished results yet.
    Resumable,
    Finished,
    /// Not in the run directory, but finished in `--results` (its small files: a run whose
    /// checkpoints went with a machine): skipped, not trained again.
    Kept,
}

pub fn state_of(dir: &Path) -> State {
    if let Ok(r) = Results::read(&dir.join("results.json")) {
        if r.finished() && r.stages_total > 0 {
            return State::Finished;
        }
    }
    if dir.join("setting.json").exists() {
        State::Resumable
    } else {
        State::New
    }
}

/// [`state_of`] the run directory, and a new run that `results` holds finished is [`State::Kept`].
pub fn state_with(dir: &Path, results: Option<&Path>) -> State {
    match (state_of(dir), results.zip(dir.file_name())) {
        (State::New, Some((r, name))) if state_of(&r.join(name)) == State::Finished => State::Kept,
        (s, _) => s,
    }
}

/// Every run of the sweep in its order (setting, order, seed, method), this shard's share only;
/// every setting and flag is checked before any run starts.
pub fn plan(a: &SweepArgs) -> Result<Vec<Planned>> {
    crate::util::check_threads(a.threads)?;
    a.dev.apply()?;
    crate::util::check_dir_flag("--runs", &a.runs)?;
    crate::util::check_dir_flag("--data", &a.data)?;
    if let Some(d) = &a.results {
        crate::util::check_dir_flag("--results", d)?;
    }
    if let Some(d) = &a.cache_dir {
        crate::util::check_dir_flag("--cache-dir", d)?;
    }
    let seeds = parse_seeds(&a.seeds)?;
    let shard = a.shard.as_deref().map(parse_shard).transpose()?;
    let methods: Vec<Option<&str>> =
        if a.methods.is_empty() { vec![None] } else { a.methods.iter().map(|m| Some(m.as_str())).collect() };
    let total = a.settings.len() * a.orders.len() * seeds.len() * methods.len();
    if total > MAX_RUNS {
        bail!("the sweep lists {total} runs: at most {MAX_RUNS}");
    }
    let mut all = Vec::new();
    for name in &a.settings {
        for &order in &a.orders {
            for &seed in &seeds {
                for m in &methods {
                    let setting = build_setting(name, *m, Some(order), Some(seed), a.iterations, a.eval_episodes)
                        .with_context(|| format!("sweep: setting {name:?}, order {order}, seed {seed}"))?;
                    let dir = default_run_dir(&a.runs, &setting);
                    all.push(Planned { setting, dir });
                }
            }
        }
    }
    let mut dirs: Vec<&PathBuf> = all.iter().map(|p| &p.dir).collect();
    dirs.sort();
    if let Some(w) = dirs.windows(2).find(|w| w[0] == w[1]) {
        bail!("the sweep names run {} twice (a setting or method listed twice?)", w[0].display());
    }
    Ok(match shard {
        None => all,
        Some((i, n)) => all.into_iter().enumerate().filter(|(k, _)| k % n == i).map(|(_, p)| p).collect(),
    })
}

/// The files of a run that `--results` keeps: everything a report or a reader needs, no weights.
pub const SMALL_FILES: &[&str] = &[
    "results.json",
    "matrix.csv",
    "metrics.md",
    "episodes.csv",
    "matrix.png",
    "matrix.svg",
    "stages.png",
    "stages.svg",
    "setting.json",
    "provenance.json",
    "memory.json",
    "train_log.jsonl",
    crate::experiment::share::FILE,
];

/// Copy a finished run's small files to `<to>/<run name>/` (each file written atomically).
pub fn keep_small_files(run: &Path, to: &Path) -> Result<PathBuf> {
    let name = run.file_name().with_context(|| format!("{}: a run directory has a name", run.display()))?;
    let dest = to.join(name);
    for f in SMALL_FILES {
        let src = run.join(f);
        if src.is_file() {
            let bytes = std::fs::read(&src).with_context(|| format!("cannot read {}", src.display()))?;
            crate::util::write_atomic(&dest.join(f), &bytes)
                .with_context(|| format!("cannot write {}", dest.join(f).display()))?;
        }
    }
    Ok(dest)
}

/// Has the run in `dir` not yet trained past the iterations a shared first stage compares?
fn at_start(dir: &Path, setting: &crate::config::Setting) -> bool {
    let Some(v) = share::verify_iterations(setting) else { return false };
    match crate::train::checkpoint::latest(dir) {
        Ok(None) => true,
        Ok(Some(ck)) => crate::train::checkpoint::read_state(&ck)
            .is_ok_and(|st| st.stage == 0 && st.iteration < v && !st.stage_done),
        Err(_) => false,
    }
}

/// One line of a finished run: its metrics.
fn summary_line(dir: &Path) -> String {
    match Results::read(&dir.join("results.json")) {
        Ok(r) => {
            let x = &r.metrics;
            let f = |v: Option<f64>| v.map(|v| format!("{v:.1}")).unwrap_or_else(|| "-".into());
            format!(
                "Base {:.1} / Novel {} / All {:.1} / Avg {} / For {}",
                x.base,
                f(x.novel),
                x.all,
                f(x.avg),
                f(x.forgetting)
            )
        }
        Err(e) => format!("no results ({e:#})"),
    }
}

/// Where `--results` keeps run `p`'s small files.
fn kept_dir(a: &SweepArgs, p: &Planned) -> PathBuf {
    a.results.as_deref().unwrap_or(Path::new(".")).join(p.dir.file_name().unwrap_or_default())
}

/// Why a run finished only in `--results` is not the planned one (it was trained with another
/// setting), or `None` when it is: such a run is reported, not trained over.
fn kept_differs(a: &SweepArgs, p: &Planned) -> Option<String> {
    let dir = kept_dir(a, p);
    match crate::experiment::setting_differs(&dir, &p.setting) {
        Ok(keys) if keys.is_empty() => None,
        Ok(keys) => Some(format!(
            "{} holds a finished run of another setting (differs in {keys:?}); move it away to train this one",
            dir.display()
        )),
        Err(e) => Some(format!("{e:#}")),
    }
}

/// A finished run of the sweep: skipped (its small files kept in `results`), or, when it holds a
/// run of another setting (e.g. one trained before a key was added with another default), reported
/// and not counted as done: the returned reason.
fn finished(p: &Planned, label: &str, results: Option<&Path>) -> Result<Option<String>> {
    let why = match crate::experiment::setting_differs(&p.dir, &p.setting) {
        Ok(keys) if keys.is_empty() => None,
        Ok(keys) => Some(format!("{} holds a finished run of another setting (differs in {keys:?})", p.dir.display())),
        Err(e) => Some(format!("{e:#}")),
    };
    if let Some(why) = why {
        eprintln!("{label}{why}");
        return Ok(Some(why));
    }
    println!("{label}finished before, skipped: {}", summary_line(&p.dir));
    if let Some(to) = results {
        keep_small_files(&p.dir, to)?;
    }
    Ok(None)
}

/// What a planned run has left to do, as things stand: iterations to train (of its total) and
/// closed-loop test episodes to play, for `--dry-run`'s plan.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Work {
    pub train: u64,
    pub total: u64,
    /// Iterations of a first stage taken from another run (on disk, or planned before this one).
    pub shared: u64,
    pub episodes: u64,
}

/// The work left in run `dir` of `setting`: what its last checkpoint and `results.json` have not
/// done, less the first stage when `shared` (a donor will give it: the run then trains only the
/// iterations that check the donor's bits, and evaluates the stage itself).
pub fn work_left(dir: &Path, setting: &crate::config::Setting, state: &State, shared: bool) -> Work {
    let its: Vec<u64> = setting.stages.iter().map(|s| s.iterations).collect();
    let total: u64 = its.iter().sum();
    let per_stage =
        |m: usize| crate::experiment::results::skills_after(setting, m).len() as u64 * setting.eval.episodes as u64;
    let (done, evaluated) = match state {
        State::Finished | State::Kept => return Work { total, ..Work::default() },
        State::New => (0, 0),
        State::Resumable => {
            let done = crate::train::checkpoint::latest(dir)
                .ok()
                .flatten()
                .and_then(|ck| crate::train::checkpoint::read_state(&ck).ok())
                .map_or(0, |st| its[..st.stage.min(its.len())].iter().sum::<u64>() + st.iteration);
            let evaluated = Results::read(&dir.join("results.json")).map_or(0, |r| r.matrix.rows.len());
            (done, evaluated)
        }
    };
    let shared = match (shared, share::verify_iterations(setting)) {
        (true, Some(v)) if done == 0 => its[0] - v,
        _ => 0,
    };
    let episodes = (evaluated..its.len()).map(per_stage).sum();
    Work { train: total - done.min(total) - shared, total, shared, episodes }
}

/// `--dry-run`: each run with its state, a resumable one's setting check, where a new one's first
/// stage would come from (a finished run on disk, or a run planned before it, once that one has
/// trained it), and the work left: per run and for the whole plan.
fn print_plan(a: &SweepArgs, planned: &[Planned], states: &[State]) {
    let n = planned.len();
    let mut sum = Work::default();
    for (k, (p, s)) in planned.iter().zip(states).enumerate() {
        let other = match s {
            State::New => String::new(),
            State::Kept => kept_differs(a, p).map(|w| format!(": {w}")).unwrap_or_default(),
            _ => match crate::experiment::setting_differs(&p.dir, &p.setting) {
                Ok(keys) if keys.is_empty() => String::new(),
                Ok(keys) => format!(", of another setting: differs in {keys:?}"),
                Err(e) => format!(", unreadable: {e:#}"),
            },
        };
        let from = match (s, a.no_share_first_stage) {
            (State::New, false) => share::find(&p.dir, &p.setting, a.threads, true, "")
                .map(|d| d.dir.display().to_string())
                .or_else(|| {
                    // a run planned before it that will train its first stage here
                    let trains = |j: &usize| matches!(states[*j], State::New | State::Resumable);
                    let earlier =
                        (0..k).filter(trains).map(|j| &planned[j]).find(|q| share::would_share(&q.setting, &p.setting));
                    earlier.map(|q| format!("{}, planned before it", q.dir.display()))
                }),
            _ => None,
        };
        let busy = crate::experiment::lock::holder(&p.dir)
            .filter(|h| h.alive() != Some(false))
            .map(|h| format!(", held by {} (its file lock)", h.describe()))
            .unwrap_or_default();
        let w = work_left(&p.dir, &p.setting, s, from.is_some());
        let from = from.map(|d| format!(", first stage from {d}")).unwrap_or_default();
        println!(
            "run {}/{n}: {} ({s:?}{other}{busy}{from}): {} of {} iterations to train, {} test episodes",
            k + 1,
            p.dir.display(),
            w.train,
            w.total,
            w.episodes
        );
        sum = Work {
            train: sum.train + w.train,
            total: sum.total + w.total,
            shared: sum.shared + w.shared,
            episodes: sum.episodes + w.episodes,
        };
    }
    println!(
        "plan: {} of {} iterations to train ({} taken with shared first stages), {} test episodes",
        sum.train, sum.total, sum.shared, sum.episodes
    );
}

/// The sweep's first line: how many runs, and in which state.
fn print_counts(a: &SweepArgs, states: &[State]) {
    let count = |s: State| states.iter().filter(|x| **x == s).count();
    let kept = match (count(State::Kept), a.results.as_deref()) {
        (0, _) | (_, None) => String::new(),
        (k, Some(r)) => format!(", {k} finished in {} only", r.display()),
    };
    println!(
        "sweep: {} run(s){}: {} finished, {} to resume, {} new{kept}",
        states.len(),
        a.shard.as_deref().map(|s| format!(" (shard {s})")).unwrap_or_default(),
        count(State::Finished),
        count(State::Resumable),
        count(State::New)
    );
}

pub fn run(a: SweepArgs) -> Result<i32> {
    let planned = plan(&a)?;
    crate::util::set_compute_threads(a.threads);
    let n = planned.len();
    let states: Vec<State> = planned.iter().map(|p| state_with(&p.dir, a.results.as_deref())).collect();
    print_counts(&a, &states);
    if a.dry_run {
        print_plan(&a, &planned, &states);
        return Ok(0);
    }
    let sim = crate::config::SimConfig::default_preset();
    let cache = crate::lang::cache_dir(a.cache_dir.as_deref());
    let mut failed: Vec<(PathBuf, String)> = Vec::new();
    for (k, (p, s)) in planned.iter().zip(states).enumerate() {
        let label = format!(
            "run {}/{n} {} {} seed {}{}: ",
            k + 1,
            p.setting.name,
            p.setting.method,
            p.setting.seed,
            if p.setting.order == 1 { String::new() } else { format!(" order {}", p.setting.order) }
        );
        if s == State::Kept {
            match kept_differs(&a, p) {
                Some(why) => {
                    eprintln!("{label}{why}");
                    failed.push((p.dir.clone(), why));
                }
                None => println!("{label}finished before (its small files in {}), skipped", kept_dir(&a, p).display()),
            }
            continue;
        }
        if s == State::Finished {
            if let Some(why) = finished(p, &label, a.results.as_deref())? {
                failed.push((p.dir.clone(), why));
            }
            continue;
        }
        let t0 = Instant::now();
        let one = || -> Result<bool> {
            record_missing(&p.setting, &a.data, a.threads)?;
            let donor = match a.no_share_first_stage || !at_start(&p.dir, &p.setting) {
                true => None,
                false => share::find(&p.dir, &p.setting, a.threads, true, &label),
            };
            let opts = RunOptions {
                data: a.data.clone(),
                run_dir: p.dir.clone(),
                cache: cache.clone(),
                threads: a.threads,
                resume: s == State::Resumable,
                stop_after: a.stop_after,
                progress: true,
                label: label.clone(),
                sim: sim.clone(),
                evaluate: true,
                ranks: crate::train::dist::Ranks::single(),
                first_stage_from: donor,
                keep: super::train::keep_checkpoints(&a.keep_checkpoints),
            };
            Ok(train(&p.setting, &opts)?.finished)
        };
        // a panic in one run is that run's failure, not the sweep's end
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(one))
            .unwrap_or_else(|_| Err(anyhow::anyhow!("the run panicked")));
        let took = crate::util::hms(t0.elapsed().as_secs_f64());
        match outcome {
            Ok(true) => {
                println!("{label}finished in {took}: {}", summary_line(&p.dir));
                if let Some(to) = &a.results {
                    println!("{label}small files kept in {}", keep_small_files(&p.dir, to)?.display());
                }
            }
            Ok(false) => println!("{label}stopped after {took} (--stop-after): resume with the same command"),
            Err(e) => {
                println!("{label}FAILED after {took}: {e:#}");
                failed.push((p.dir.clone(), format!("{e:#}")));
            }
        }
    }
    if failed.is_empty() {
        println!("sweep: done");
        Ok(0)
    } else {
        println!("sweep: {} of {n} run(s) failed:", failed.len());
        for (d, e) in &failed {
            println!("  {}: {e}", d.display());
        }
        Ok(1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_and_shards_parse_and_bad_ones_are_named() {
        assert_eq!(parse_seeds("0,1,2").unwrap(), vec![0, 1, 2]);
        assert_eq!(parse_seeds("3..6").unwrap(), vec![3, 4, 5]);
        for bad in ["", "a", "1,1", "3..3", "0..99999999", "-1"] {
            let e = parse_seeds(bad).unwrap_err().to_string();
            assert!(e.contains("--seeds"), "{bad}: {e}");
        }
        assert_eq!(parse_shard("1/4").unwrap(), (1, 4));
        for bad in ["4/4", "0/0", "1", "a/b", "-1/2"] {
            assert!(parse_shard(bad).unwrap_err().to_string().contains("--shard"), "{bad}");
        }
    }

    fn args(shard: Option<&str>) -> SweepArgs {
        SweepArgs {
            dev: crate::cli::DeviceArgs { device: "cpu".into(), precision: "f32".into() },
            settings: vec!["kitchen-5-1".into()],
            methods: vec!["er".into(), "nbagent".into()],
            seeds: "0..3".into(),
            orders: vec![1, 2],
            shard: shard.map(String::from),
            runs: "runs".into(),
            data: "data".into(),
            cache_dir: None,
            threads: 2,
            iterations: None,
            eval_episodes: None,
            results: None,
            dry_run: true,
            no_share_first_stage: false,
            keep_checkpoints: "all".into(),
            stop_after: None,
        }
    }

    /// The shards of a sweep are disjoint and together its whole plan.
    #[test]
    fn shards_split_the_plan() {
        let all: Vec<PathBuf> = plan(&args(None)).unwrap().into_iter().map(|p| p.dir).collect();
        assert_eq!(all.len(), 12);
        assert_eq!(all[0], PathBuf::from("runs/kitchen-5-1-er-seed0"));
        assert_eq!(all[1], PathBuf::from("runs/kitchen-5-1-nbagent-seed0"));
        assert_eq!(all[6], PathBuf::from("runs/kitchen-5-1-er-seed0-order2"));
        let mut joined: Vec<PathBuf> =
            (0..5).flat_map(|i| plan(&args(Some(&format!("{i}/5")))).unwrap().into_iter().map(|p| p.dir)).collect();
        joined.sort();
        let mut want = all.clone();
        want.sort();
        assert_eq!(joined, want);
        let mut dup = args(None);
        dup.methods = vec!["er".into(), "er".into()];
        assert!(plan(&dup).err().unwrap().to_string().contains("twice"));
        let mut bad = args(None);
        bad.methods = vec!["icarl-x".into()];
        assert!(format!("{:#}", plan(&bad).err().unwrap()).contains("--method"));
    }
}
