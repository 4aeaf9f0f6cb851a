//! `nbagent demos`: run the scripted experts. Records episodes of a suite's skills (a summary
//! per episode until the dataset format lands), or with `--check` measures the experts'
//! success over many seeds of every variation and prints the table.

use crate::config::SimConfig;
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
    /// Episodes per skill (variations cycle: episode i has variation i mod count).
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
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

/// Run `jobs` on `threads` workers, keeping the input order.
fn run_parallel<T: Send>(
    jobs: Vec<(&'static SkillSpec, usize, u64)>,
    threads: usize,
    cfg: &SimConfig,
    f: fn(&'static SkillSpec, &SimConfig, usize, u64) -> T,
) -> Vec<T> {
    let n = jobs.len();
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<std::sync::Mutex<Option<T>>> = (0..n).map(|_| std::sync::Mutex::new(None)).collect();
    std::thread::scope(|s| {
        for _ in 0..threads.max(1) {
            s.spawn(|| loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                if i >= n {
                    break;
                }
                let (spec, v, seed) = jobs[i];
                let r = f(spec, cfg, v, seed);
                if let Ok(mut slot) = results[i].lock() {
                    *slot = Some(r);
                }
            });
        }
    });
    results.into_iter().filter_map(|m| m.into_inner().ok().flatten()).collect()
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

pub fn run(a: DemosArgs) -> anyhow::Result<i32> {
    let cfg = SimConfig::load(a.sim_config.as_deref())?;
    let specs = select_skills(&a.suite, a.skills.as_deref())?;
    let base = split_seed_base(&a.split)?;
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
    let mut jobs = Vec::new();
    for s in &specs {
        for e in 0..a.episodes {
            jobs.push((*s, e % s.variations, base + e as u64));
        }
    }
    let results = run_parallel(jobs.clone(), threads, &cfg, expert_episode);
    let mut failed = 0;
    for ((spec, v, seed), (r, instruction)) in jobs.iter().zip(&results) {
        failed += usize::from(!r.success);
        println!(
            "{} v{v} seed {seed}: {} in {} keyframes, {} steps: \"{instruction}\"{}",
            spec.name,
            if r.success { "success" } else { "FAILED" },
            r.keyframes,
            r.steps,
            r.error.as_ref().map(|e| format!(" ({e})")).unwrap_or_default()
        );
    }
    println!("| skill | expert success | mean keyframes (paper) |");
    println!("|---|---|---|");
    for s in &specs {
        let mine: Vec<_> =
            jobs.iter().zip(&results).filter(|((j, _, _), _)| j.name == s.name).map(|(_, r)| &r.0).collect();
        let ok = mine.iter().filter(|r| r.success).count();
        let kf = mine.iter().map(|r| r.keyframes).sum::<usize>() as f32 / mine.len().max(1) as f32;
        println!("| {} | {ok}/{} | {kf:.1} ({:.1}) |", s.name, mine.len(), s.paper_keyframes);
    }
    eprintln!("{} episodes, {} failed", results.len(), failed);
    Ok(0)
}
