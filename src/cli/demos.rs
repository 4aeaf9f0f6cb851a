//! `nbagent demos`: run the scripted experts. Records episodes of a suite's skills (a summary
//! per episode until the dataset format lands), or with `--check` measures the experts'
//! success over many seeds of every variation and prints the table.

use crate::config::SimConfig;
use crate::data::record::record_expert;
use crate::data::Episode;
use crate::sim::tasks::{self, EpisodeResult, SkillSpec, Suite};
use anyhow::{bail, Context};
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct DemosArgs {
    /// Suite: kitchen or living_room.
    #[arg(long)]
    pub suite: String,
    /// Only these skills (comma-separated RLBench names); all of the suite by default.
    #[arg(long)]
    pub skills: Option<String>,
    /// Episodes per skill (variations cycle: episode i has variation i mod count); 20 for
    /// train and 25 for test by default, as the paper.
    #[arg(long)]
    pub episodes: Option<usize>,
    /// train or test: disjoint seed ranges, so test scenes are never trained on.
    #[arg(long, default_value = "train")]
    pub split: String,
    /// Measure the expert over `--seeds` seeds of every variation and print the table.
    #[arg(long)]
    pub check: bool,
    /// Policy for `--check`: expert, idle (does nothing) or random (25 random keyframes,
    /// an episode's limit); idle and random are the controls that success is not trivial.
    #[arg(long, default_value = "expert")]
    pub policy: String,
    /// Seeds per variation for `--check`.
    #[arg(long, default_value_t = 100)]
    pub seeds: u64,
    /// Worker threads (episodes are independent; results do not depend on this).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Simulator config (TOML); the built-in `configs/sim.toml` when absent.
    #[arg(long)]
    pub sim_config: Option<PathBuf>,
    /// Data directory: episodes go to `<out>/<suite>/<skill>/<split>/ep_NNNN.safetensors`.
    #[arg(long, default_value = "data")]
    pub out: PathBuf,
}

/// First seed of each split; the ranges never overlap for any realistic episode count.
pub fn split_seed_base(split: &str) -> anyhow::Result<u64> {
    match split {
        "train" => Ok(0),
        "test" => Ok(1_000_000),
        other => bail!("unknown split `{other}`; allowed: train, test"),
    }
}

pub fn select_skills(suite: &str, skills: Option<&str>) -> anyhow::Result<Vec<&'static SkillSpec>> {
    let suite =
        Suite::parse(suite).with_context(|| format!("unknown suite `{suite}`; allowed: kitchen, living_room"))?;
    let in_suite: Vec<_> = tasks::suite(suite).collect();
    if in_suite.is_empty() {
        bail!("suite `{}` has no skills implemented yet", suite.name());
    }
    match skills {
        None => Ok(in_suite),
        Some(list) => list
            .split(',')
            .map(|n| {
                let spec = tasks::lookup(n.trim())?;
                if spec.suite != suite {
                    bail!("skill `{}` is in suite {}, not {}", spec.name, spec.suite.name(), suite.name());
                }
                Ok(spec)
            })
            .collect(),
    }
}

fn run_parallel<T: Send>(
    jobs: Vec<(&'static SkillSpec, usize, u64)>,
    threads: usize,
    cfg: &SimConfig,
    f: fn(&'static SkillSpec, &SimConfig, usize, u64) -> T,
) -> Vec<T> {
    crate::util::parallel_map(jobs.len(), threads, &|i| {
        let (spec, v, seed) = jobs[i];
        f(spec, cfg, v, seed)
    })
}

fn expert_episode(spec: &'static SkillSpec, cfg: &SimConfig, v: usize, seed: u64) -> (EpisodeResult, String) {
    policy_episode(spec, cfg, v, seed, Policy::Expert)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Policy {
    Expert,
    Idle,
    Random,
}

impl Policy {
    pub fn parse(s: &str) -> anyhow::Result<Policy> {
        match s {
            "expert" => Ok(Policy::Expert),
            "idle" => Ok(Policy::Idle),
            "random" => Ok(Policy::Random),
            other => bail!("unknown policy `{other}`; allowed: expert, idle, random"),
        }
    }
}

fn policy_episode(
    spec: &'static SkillSpec,
    cfg: &SimConfig,
    v: usize,
    seed: u64,
    policy: Policy,
) -> (EpisodeResult, String) {
    match spec.episode(cfg, seed, v) {
        Ok(mut ep) => {
            let r = match policy {
                Policy::Expert => ep.run_expert(&mut |_, _| {}),
                Policy::Idle => ep.run_actions(&[], true, &mut |_, _| {}),
                Policy::Random => {
                    let mut rng = crate::util::rng_for(seed, &format!("random-policy/{}/{v}", spec.name));
                    let acts = tasks::Episode::random_actions(&mut rng, 25);
                    // a rollout as RLBench's: success or a refused action ends the episode
                    ep.run_actions(&acts, true, &mut |_, _| {})
                }
            };
            (r, ep.instruction)
        }
        Err(e) => (EpisodeResult { success: false, keyframes: 0, steps: 0, error: None }, e.to_string()),
    }
}

/// The most episodes per skill `demos` records (train seeds stay far below the test range).
pub const MAX_EPISODES: usize = 10_000;
/// The most seeds per variation `demos --check` runs.
pub const MAX_CHECK_SEEDS: u64 = 100_000;

pub fn run(a: DemosArgs) -> anyhow::Result<i32> {
    let cfg = SimConfig::load(a.sim_config.as_deref())?;
    let specs = select_skills(&a.suite, a.skills.as_deref())?;
    let base = split_seed_base(&a.split)?;
    Policy::parse(&a.policy)?;
    crate::util::check_dir_flag("--out", &a.out)?;
    if let Some(n) = a.episodes {
        if !(1..=MAX_EPISODES).contains(&n) {
            bail!("--episodes {n}: give 1 to {MAX_EPISODES}");
        }
    }
    if !(1..=MAX_CHECK_SEEDS).contains(&a.seeds) {
        bail!("--seeds {}: give 1 to {MAX_CHECK_SEEDS}", a.seeds);
    }
    if let Some(t) = a.threads {
        crate::util::check_threads(t)?;
    }
    let threads = a.threads.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    if a.check {
        let mut jobs = Vec::new();
        for s in &specs {
            for v in 0..s.variations {
                for k in 0..a.seeds {
                    jobs.push((*s, v, base + k));
                }
            }
        }
        let t0 = std::time::Instant::now();
        let policy = Policy::parse(&a.policy)?;
        let f: fn(&'static SkillSpec, &SimConfig, usize, u64) -> (EpisodeResult, String) = match policy {
            Policy::Expert => expert_episode,
            Policy::Idle => |s, c, v, seed| policy_episode(s, c, v, seed, Policy::Idle),
            Policy::Random => |s, c, v, seed| policy_episode(s, c, v, seed, Policy::Random),
        };
        let results = run_parallel(jobs.clone(), threads, &cfg, f);
        println!("| skill | variation | {} success | mean keyframes (paper) | failures (seed: reason) |", a.policy);
        println!("|---|---|---|---|---|");
        let mut all_ok = true;
        let mut i = 0;
        for s in &specs {
            for v in 0..s.variations {
                let chunk = &results[i..i + a.seeds as usize];
                let seeds = &jobs[i..i + a.seeds as usize];
                i += a.seeds as usize;
                let ok = chunk.iter().filter(|(r, _)| r.success).count();
                let kf = chunk.iter().map(|(r, _)| r.keyframes).sum::<usize>() as f32 / chunk.len().max(1) as f32;
                let fails: Vec<String> = chunk
                    .iter()
                    .zip(seeds)
                    .filter(|((r, _), _)| !r.success && policy == Policy::Expert)
                    .take(5)
                    .map(|((r, _), j)| {
                        format!(
                            "{}: {}",
                            j.2,
                            r.error.as_ref().map(|e| e.to_string()).unwrap_or_else(|| "success test not met".into())
                        )
                    })
                    .collect();
                let pct = 100.0 * ok as f32 / chunk.len().max(1) as f32;
                // the bar: experts succeed in at least 98%; idle and random in about none
                all_ok &= if policy == Policy::Expert { pct >= 98.0 } else { pct <= 5.0 };
                println!(
                    "| {} | {v} | {ok}/{} ({pct:.0}%) | {kf:.1} ({:.1}) | {} |",
                    s.name,
                    chunk.len(),
                    s.paper_keyframes,
                    fails.join("; ")
                );
            }
        }
        eprintln!("{} episodes in {:.1} s on {threads} threads", results.len(), t0.elapsed().as_secs_f32());
        return Ok(if all_ok { 0 } else { 1 });
    }
    record(&a, &cfg, &specs, base, threads)
}

/// Remove `.<name>.<pid>.tmp` files (unfinished atomic writes of a killed process) in `dir`.
fn remove_stale_tmp(dir: &std::path::Path) -> anyhow::Result<()> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Ok(()) };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') && name.ends_with(".tmp") && e.path().is_file() {
            std::fs::remove_file(e.path()).with_context(|| format!("cannot remove {}", e.path().display()))?;
        }
    }
    Ok(())
}

/// One recorded (or found) episode file.
#[derive(serde::Serialize)]
struct IndexEntry {
    skill: &'static str,
    split: String,
    variation: usize,
    seed: u64,
    file: String,
    success: bool,
    keyframes: usize,
    steps: usize,
    bytes: u64,
    instruction: String,
}

/// Per skill: expert success, keyframes against the paper's, bytes per episode.
fn print_summary(specs: &[&'static SkillSpec], entries: &[IndexEntry]) {
    println!("| skill | expert success | keyframes by PerAct's rule (paper's Avg. Kf) | bytes per episode |");
    println!("|---|---|---|---|");
    for s in specs {
        let mine: Vec<_> = entries.iter().filter(|e| e.skill == s.name).collect();
        let n = mine.len().max(1) as f32;
        let ok = mine.iter().filter(|e| e.success).count();
        let kf = mine.iter().map(|e| e.keyframes).sum::<usize>() as f32 / n;
        let bytes = mine.iter().map(|e| e.bytes).sum::<u64>() as f32 / n;
        println!("| {} | {ok}/{} | {kf:.1} ({:.1}) | {:.0} |", s.name, mine.len(), s.paper_keyframes, bytes);
    }
}

/// The split's index with this call's entries: the entries of the skills it did not record are
/// kept.
fn merged_index(
    index: &std::path::Path,
    specs: &[&'static SkillSpec],
    entries: &[IndexEntry],
) -> anyhow::Result<Vec<serde_json::Value>> {
    let mut all: Vec<serde_json::Value> = std::fs::read(index)
        .ok()
        .and_then(|b| serde_json::from_slice::<Vec<serde_json::Value>>(&b).ok())
        .unwrap_or_default()
        .into_iter()
        .filter(|e| !specs.iter().any(|s| e.get("skill").and_then(|v| v.as_str()) == Some(s.name)))
        .collect();
    for e in entries {
        all.push(serde_json::to_value(e)?);
    }
    Ok(all)
}

fn record(
    a: &DemosArgs,
    cfg: &SimConfig,
    specs: &[&'static SkillSpec],
    base: u64,
    threads: usize,
) -> anyhow::Result<i32> {
    let suite = specs[0].suite.name();
    let mut jobs = Vec::new();
    let episodes = a.episodes.unwrap_or(if a.split == "test" { 25 } else { 20 });
    let views = a.split != "test";
    for s in specs {
        for e in 0..episodes {
            let path = a.out.join(suite).join(s.name).join(&a.split).join(format!("ep_{e:04}.safetensors"));
            jobs.push((*s, e % s.variations, base + e as u64, path));
        }
    }
    // what a killed `demos` left: temporary files of episode writes that never finished
    for s in specs {
        remove_stale_tmp(&a.out.join(suite).join(s.name).join(&a.split))?;
    }
    let t0 = std::time::Instant::now();
    let results = crate::util::parallel_map(jobs.len(), threads, &|i| -> anyhow::Result<(IndexEntry, bool)> {
        let (spec, v, seed, path) = &jobs[i];
        let entry = |ep: &Episode, bytes: u64| IndexEntry {
            skill: spec.name,
            split: a.split.clone(),
            variation: *v,
            seed: *seed,
            file: path.display().to_string(),
            success: ep.success,
            keyframes: ep.keyframes.len(),
            steps: ep.states.len(),
            bytes,
            instruction: ep.instruction.clone(),
        };
        // a file that reads back whole is kept: re-running `demos` only fills the gaps
        if let Ok(ep) = Episode::read(path) {
            if ep.skill == spec.name && ep.seed == *seed && ep.variation == *v {
                let bytes = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
                return Ok((entry(&ep, bytes), true));
            }
        }
        let (ep, _) = record_expert(spec, cfg, *seed, *v, views)?;
        let bytes = ep.write(path)?;
        Ok((entry(&ep, bytes), false))
    });
    let mut entries = Vec::new();
    let mut skipped = 0;
    for r in results {
        let (e, existed) = r?;
        skipped += usize::from(existed);
        println!(
            "{}: {} v{} seed {}, {} steps, {} keyframes, {} bytes{}: \"{}\"",
            e.file,
            if e.success { "success" } else { "FAILED" },
            e.variation,
            e.seed,
            e.steps,
            e.keyframes,
            e.bytes,
            if existed { " (kept)" } else { "" },
            e.instruction
        );
        entries.push(e);
    }
    print_summary(specs, &entries);
    let total: u64 = entries.iter().map(|e| e.bytes).sum();
    let index = a.out.join(suite).join(format!("index_{}.json", a.split));
    let all = merged_index(&index, specs, &entries)?;
    crate::util::write_atomic(&index, serde_json::to_string_pretty(&all)?.as_bytes())
        .with_context(|| format!("cannot write {}", index.display()))?;
    println!(
        "{suite} {}: {} episodes, {} bytes ({:.1} MB), {} kept from an earlier run; index {}",
        a.split,
        entries.len(),
        total,
        total as f64 / 1e6,
        skipped,
        index.display()
    );
    eprintln!("{:.1} s on {threads} threads", t0.elapsed().as_secs_f32());
    Ok(0)
}
