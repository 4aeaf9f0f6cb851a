//! The training loop over a setting's stages: data, batches, loss, LAMB, schedule, logs,
//! checkpoints and resume.
//!
//! Run directory (`--run`, default `runs/<setting>-<method>-seed<seed>`):
//! - `setting.json`: the setting this run trains (a resume with another one is refused);
//! - `train_log.jsonl`: one line per `log_every` iterations (stage, iteration, loss and its four
//!   terms, learning rate, gradient norm, it/s);
//! - `checkpoints/`: see `checkpoint.rs`.
//!
//! Determinism: weights are seeded by name, each iteration's batch by (seed, stage, iteration), and
//! the checkpoint holds the weights, LAMB's moments and the skill bank, so `--resume` after a kill
//! gives the same bits as a run that was never stopped (same thread count).

use super::checkpoint::{self, State};
use super::data::{load_skill, to_batch, Batcher, SkillData};
use super::lamb::{Lamb, LambConfig};
use crate::config::setting::{Routing, Schedule, Setting};
use crate::config::SimConfig;
use crate::data::memory::{EpisodeRef, RandomSelection, ReplayMemory};
use crate::eval::metrics::Matrix;
use crate::eval::report::{Compute, Results, RESULTS_FORMAT};
use crate::eval::SkillEval;
use crate::lang::TextEncoder;
use crate::model::perceiver::{q_loss_parts_soft, Group};
use crate::model::policy::Policy;
use crate::model::sep::Codes;
use crate::provenance::Provenance;
use crate::strategy::{for_method, LossInput, Strategy};
use anyhow::{bail, Context, Result};
use candle_core::Device;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

pub struct RunOptions {
    pub data: PathBuf,
    pub run_dir: PathBuf,
    pub cache: PathBuf,
    pub threads: usize,
    pub resume: bool,
    /// Stop (as if killed) after this many iterations in this process: for tests of resume.
    pub stop_after: Option<u64>,
    pub progress: bool,
    /// Printed before each progress line (a sweep's "run 2/6 kitchen-5-1 er seed 1").
    pub label: String,
    pub sim: SimConfig,
    /// Closed-loop evaluation after every stage (off only for tests of the loop itself).
    pub evaluate: bool,
}

/// What a finished (or stopped) run reports.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RunSummary {
    pub finished: bool,
    pub stages: Vec<StageSummary>,
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct StageSummary {
    pub stage: usize,
    pub skills: Vec<String>,
    pub iterations: u64,
    pub trainable_params: usize,
    pub total_params: usize,
    pub seconds: f64,
    pub final_loss: f64,
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct LogLine {
    stage: usize,
    iter: u64,
    loss: f64,
    trans: f64,
    rot: f64,
    grip: f64,
    coll: f64,
    /// The strategy's extra loss (SRD for NBAgent), already weighted.
    extra: f64,
    lr: f64,
    grad_norm: f64,
    it_s: f64,
}

/// Forward and backward of one batch split over `workers` threads (data parallel, each on
/// single-threaded candle ops). Each part's loss is weighted by its share of the batch, so the
/// summed gradients are those of the whole batch's mean loss. Parts are summed in a fixed order:
/// the same thread count gives the same bits. Returns the gradients in `opt.params` order and the
/// batch's four loss terms.
pub fn batch_grads(
    policy: &Policy,
    opt: &Lamb,
    samples: Vec<super::data::Sample>,
    codes: Option<&[usize]>,
    workers: usize,
    strategy: &dyn Strategy,
    teacher: Option<&Policy>,
) -> Result<(Vec<Option<candle_core::Tensor>>, [f64; 5])> {
    let cfg = &policy.cfg;
    let b = samples.len();
    let memory_in_batch = samples.iter().filter(|s| s.memory).count();
    let w = workers.clamp(1, b.max(1));
    let dev = Device::Cpu;
    // contiguous chunks, sizes differing by at most one
    let mut chunks: Vec<(Vec<super::data::Sample>, Option<Vec<usize>>)> = Vec::with_capacity(w);
    let mut it = samples.into_iter();
    let mut start = 0;
    for k in 0..w {
        let n = b / w + usize::from(k < b % w);
        let part: Vec<_> = it.by_ref().take(n).collect();
        chunks.push((part, codes.map(|c| c[start..start + n].to_vec())));
        start += n;
    }
    // the stage's frozen parameters get no gradient (nor does anything that only they need)
    let frozen = opt.frozen_ids();
    let work = |(part, code): (Vec<super::data::Sample>, Option<Vec<usize>>)| -> Result<(Vec<Option<candle_core::Tensor>>, [f64; 5])> {
        let share = part.len() as f64 / b as f64;
        let memory: Vec<bool> = part.iter().map(|s| s.memory).collect();
        let batch = to_batch(part, cfg.grid, cfg.action_grid(), cfg.lang_len, &dev)?;
        let codes = code.map(|c| Codes::new(&c, &dev)).transpose()?;
        // one pass, or coarse-to-fine's two with their losses summed (the same four terms)
        let mut passes = vec![(&batch.voxels, &batch.targets)];
        if let Some((v, t)) = &batch.fine {
            passes.push((v, t));
        }
        let mut loss: Option<candle_core::Tensor> = None;
        let mut part_v = [0f64; 4];
        let mut extra_v = 0.0;
        for (level, (voxels, targets)) in passes.into_iter().enumerate() {
            let at = Some(&targets.voxel);
            let out = policy.model.forward_level(voxels, &batch.proprio, &batch.lang, codes.as_ref(), at, level)?;
            let parts = q_loss_parts_soft(&out, targets, cfg.trans_sigma)?;
            let mut l = (((&parts[0] + &parts[1])? + (&parts[2] + &parts[3])?)? * share)?;
            for (v, t) in part_v.iter_mut().zip(&parts) {
                *v += t.to_scalar::<f32>()? as f64 * share;
            }
            // the teacher only where the strategy's loss will read it
            let t_out = match teacher {
                Some(t) if strategy.distils(&memory) => Some(t.model.forward_level(
                    voxels,
                    &batch.proprio,
                    &batch.lang,
                    codes.as_ref(),
                    at,
                    level,
                )?),
                _ => None,
            };
            let extra = strategy.extra_loss(&LossInput {
                student: &out,
                teacher: t_out.as_ref(),
                memory: &memory,
                memory_in_batch,
                batch: b,
            })?;
            if let Some(e) = extra {
                extra_v += e.to_scalar::<f32>()? as f64;
                l = (l + e)?;
            }
            loss = Some(match loss {
                None => l,
                Some(acc) => (acc + l)?,
            });
        }
        let loss = loss.expect("at least one pass");
        let grads = opt.collect(&loss.backward_with_frozen(frozen)?);
        let p = [part_v[0], part_v[1], part_v[2], part_v[3], extra_v];
        Ok((grads, p))
    };
    let results: Vec<Result<_>> = if w == 1 {
        chunks.into_iter().map(work).collect()
    } else {
        std::thread::scope(|s| {
            let hs: Vec<_> = chunks.into_iter().map(|c| s.spawn(|| work(c))).collect();
            hs.into_iter()
                .map(|h| h.join().unwrap_or_else(|_| Err(anyhow::anyhow!("a training worker panicked"))))
                .collect()
        })
    };
    let mut total: Option<(Vec<Option<candle_core::Tensor>>, [f64; 5])> = None;
    for r in results {
        let (g, p) = r?;
        total = Some(match total {
            None => (g, p),
            Some((mut acc, mut ap)) => {
                for (a, x) in acc.iter_mut().zip(g) {
                    *a = match (a.take(), x) {
                        (Some(a), Some(x)) => Some((a + x)?),
                        (a, x) => a.or(x),
                    };
                }
                for (a, x) in ap.iter_mut().zip(p) {
                    *a += x;
                }
                (acc, ap)
            }
        });
    }
    total.ok_or_else(|| anyhow::anyhow!("an empty batch"))
}

/// Learning rate at iteration `it` of a stage of `total`.
pub fn lr_at(base: f64, schedule: Schedule, warmup: u64, it: u64, total: u64) -> f64 {
    let warm = if warmup > 0 && it < warmup { (it + 1) as f64 / warmup as f64 } else { 1.0 };
    let decay = match schedule {
        Schedule::Constant => 1.0,
        Schedule::Cosine => {
            let span = total.saturating_sub(warmup).max(1) as f64;
            let t = it.saturating_sub(warmup) as f64 / span;
            0.5 * (1.0 + (std::f64::consts::PI * t.min(1.0)).cos())
        }
    };
    base * warm * decay
}

/// Open slots for the instructions of a stage's demos before training, in a fixed order, so the
/// optimiser knows from its first step which slots it trains (Algorithm 2 over the stage's
/// instructions; during training the bank keeps updating by Eq. 12 per sample). Records which
/// skill opened each slot.
fn open_slots(
    policy: &mut Policy,
    data: &[&SkillData],
    enc: &TextEncoder,
    stage: usize,
    owners: &mut Vec<String>,
) -> Result<()> {
    let Some(bank) = policy.bank.as_mut() else { return Ok(()) };
    for sd in data {
        for ep in &sd.episodes {
            if bank.learn(&enc.encode(&ep.instruction)?.sentence, stage).opened {
                owners.push(sd.skill.clone());
            }
        }
    }
    Ok(())
}

/// Add the variables of SEP slots that opened during stage `m`'s training to the optimiser (the
/// strategy decides whether they train), so a slot trains in the stage that opens it wherever in
/// the stage that happens. (Before this, a slot opened after the stage's first step was never
/// trained, and `--resume` of such a run failed on its missing moments.)
fn train_new_slots(opt: &mut Lamb, policy: &Policy, strategy: &dyn Strategy, m: usize, opened: &[usize]) -> Result<()> {
    if opened.is_empty() {
        return Ok(());
    }
    let bank = policy.bank.as_ref();
    opt.extend(&policy.map, &|n| match Group::of(n) {
        Group::Slot(h) => opened.contains(&h) && strategy.trainable(n, m, bank),
        _ => false,
    })?;
    Ok(())
}

fn truncate_log(path: &Path, stage: usize, iter: u64) -> Result<()> {
    if !path.exists() {
        return Ok(());
    }
    let text = std::fs::read_to_string(path)?;
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<LogLine>(l).is_ok_and(|x| x.stage < stage || (x.stage == stage && x.iter <= iter))
        })
        .collect();
    let mut out = kept.join("\n");
    if !out.is_empty() {
        out.push('\n');
    }
    crate::util::write_atomic(path, out.as_bytes())?;
    Ok(())
}

/// The replay memory after stages `0..m`: `per_skill` episodes of every skill learned so far,
/// chosen by the seeded rule from its training episodes (deterministic, so a resumed run
/// rebuilds the same memory).
fn memory_after(setting: &Setting, m: usize, cache: &BTreeMap<String, SkillData>) -> Result<Option<ReplayMemory>> {
    if setting.memory == 0 || m == 0 {
        return Ok(None);
    }
    let rule = RandomSelection { seed: setting.seed };
    let mut mem = ReplayMemory::new(setting.memory, &rule)?;
    for st in &setting.stages[..m] {
        for sk in &st.skills {
            let cands: Vec<EpisodeRef> = cache[sk]
                .episodes
                .iter()
                .map(|e| EpisodeRef { file: e.file.clone(), variation: e.variation, seed: e.seed })
                .collect();
            mem.add_skill(sk, &cands, &rule);
        }
    }
    Ok(Some(mem))
}

/// The memory's episodes as training data, per skill in the order they were learned.
fn memory_data(mem: &ReplayMemory, cache: &BTreeMap<String, SkillData>) -> Vec<SkillData> {
    mem.order
        .iter()
        .map(|sk| {
            let keep: Vec<&PathBuf> = mem.skills[sk].iter().map(|r| &r.file).collect();
            SkillData {
                skill: sk.clone(),
                episodes: cache[sk].episodes.iter().filter(|e| keep.contains(&&e.file)).cloned().collect(),
            }
        })
        .collect()
}

fn stage_dir(root: &Path, stage: usize, iterations: u64) -> PathBuf {
    root.join("checkpoints").join(checkpoint::dir_name(stage, iterations))
}

/// Evaluate `skills` in closed loop after `stage`.
fn evaluate_stage(
    policy: &Policy,
    enc: &TextEncoder,
    setting: &Setting,
    opts: &RunOptions,
    stage: usize,
    owners: &[String],
) -> Result<Vec<SkillEval>> {
    let all = setting.skills_in_order();
    let seen: Vec<String> = setting.stages[..=stage].iter().flat_map(|s| s.skills.clone()).collect();
    let skills = if setting.eval.all_skills { all.clone() } else { seen };
    let mut out = Vec::new();
    for sk in &skills {
        let oracle = owners.iter().position(|o| o == sk);
        let t0 = Instant::now();
        let r = crate::eval::evaluate_skill(
            policy,
            enc,
            &opts.sim,
            sk,
            setting.eval.episodes,
            setting.eval.max_actions,
            opts.threads,
            setting.routing,
            oracle,
        )?;
        eprintln!("  eval after stage {}: {sk}: {:.1}% ({:.1} s)", stage + 1, r.success, t0.elapsed().as_secs_f64());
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

fn dir_bytes(dir: &Path) -> u64 {
    std::fs::metadata(dir.join("model.safetensors")).map(|m| m.len()).unwrap_or(0)
}

/// Write results.json and the reports for the stages done so far.
fn write_results(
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
    let last_dir = summaries.last().map(|s| stage_dir(root, s.stage, s.iterations));
    let m = evals.len();
    // the replay memory the last stage trained with (episode files it keeps)
    let mem_bytes = ReplayMemory::load(&root.join("memory.json"))
        .map(|mm| mm.episodes().map(|(_, r)| std::fs::metadata(&r.file).map(|x| x.len()).unwrap_or(0)).sum())
        .unwrap_or(0);
    let routing_accuracy = sep.then(|| {
        let mut hit = 0usize;
        let mut n = 0usize;
        let last = &evals[m - 1];
        let seen: Vec<String> = setting.stages[..m].iter().flat_map(|s| s.skills.clone()).collect();
        for e in last.iter().filter(|e| seen.contains(&e.skill)) {
            for o in &e.episodes {
                n += 1;
                if o.slot.and_then(|h| owners.get(h)).is_some_and(|own| own == &e.skill) {
                    hit += 1;
                }
            }
        }
        100.0 * hit as f64 / n.max(1) as f64
    });
    let r = Results {
        format: RESULTS_FORMAT.into(),
        setting: setting.name.clone(),
        method: setting.method.name().into(),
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
            checkpoint_bytes: last_dir.map(|d| dir_bytes(&d)).unwrap_or(0),
            memory_bytes: mem_bytes,
        },
        routing_accuracy,
        provenance: provenance.to_vec(),
        stages_total: setting.stages.len(),
    };
    r.write(root)
}

/// Train every stage of `setting` (or continue a killed run with `resume`), evaluating after
/// each stage.
pub fn train(setting: &Setting, opts: &RunOptions) -> Result<RunSummary> {
    crate::sim::tasks::check_setting(setting)?;
    let cfg = setting.model_config()?;
    if cfg.lang_dim != crate::lang::DIM {
        bail!("model lang_dim = {} but the text encoder gives {} features", cfg.lang_dim, crate::lang::DIM);
    }
    let strategy = for_method(setting);
    let root = &opts.run_dir;
    let setting_json = serde_json::to_string_pretty(setting)?;
    let latest = checkpoint::latest(root)?;
    if opts.resume {
        let stored = std::fs::read_to_string(root.join("setting.json"))
            .with_context(|| format!("--resume: {} is not a run directory", root.display()))?;
        // compared as settings, not as text: a run written before a defaulted key was added
        // (e.g. `[lwf]`) reads with that key's default and still resumes
        let stored: Setting = serde_json::from_str(&stored)
            .with_context(|| format!("--resume: {}/setting.json does not read as a setting", root.display()))?;
        let (was, now) = (serde_json::to_value(&stored)?, serde_json::to_value(setting)?);
        if was != now {
            let keys: Vec<&String> = match (&was, &now) {
                (serde_json::Value::Object(a), serde_json::Value::Object(b)) => {
                    b.keys().filter(|k| a.get(*k) != b.get(*k)).collect()
                }
                _ => Vec::new(),
            };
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
    // who computes this run: a resume on another thread count would give other bits (refused);
    // on another CPU or SIMD level it goes on, recorded (the results name every machine)
    let here = Provenance::current(opts.threads);
    let prov_path = root.join("provenance.json");
    let mut provenance: Vec<Provenance> = if opts.resume && prov_path.exists() {
        let text =
            std::fs::read_to_string(&prov_path).with_context(|| format!("cannot read {}", prov_path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{}: not a provenance list", prov_path.display()))?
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
    if !opts.resume {
        std::fs::create_dir_all(root).with_context(|| format!("cannot create {}", root.display()))?;
        crate::util::write_atomic(&root.join("setting.json"), setting_json.as_bytes())?;
    }
    // what a resume changes on disk (the log cut back to the checkpoint, a killed process's
    // temporary files removed, this process recorded) waits until every file it loads has read
    let mut pending_start: Option<(usize, u64)>;
    let start_run = |truncate: Option<(usize, u64)>| -> Result<()> {
        if let Some((st, it)) = truncate {
            truncate_log(&root.join("train_log.jsonl"), st, it)?;
        }
        let stale = checkpoint::clean_stale(root)?;
        if stale > 0 {
            eprintln!("removed {stale} temporary file(s) a killed process left in {}", root.display());
        }
        crate::util::write_atomic(&prov_path, &serde_json::to_vec_pretty(&provenance)?)?;
        Ok(())
    };
    let enc = TextEncoder::load(&opts.cache, cfg.lang_len)?;
    let sep = strategy.sep();
    let mut policy = Policy::new(&cfg, sep, setting.seed)?;
    let lamb_cfg = LambConfig { lr: setting.train.lr, ..LambConfig::default() };
    let log_path = root.join("train_log.jsonl");

    let mut state = State {
        format: checkpoint::FORMAT.into(),
        setting: setting.name.clone(),
        method: setting.method.name().into(),
        model: cfg.clone(),
        sep,
        stage: 0,
        iteration: 0,
        stage_done: false,
        optimizer_steps: 0,
        lamb: lamb_cfg,
        bank: policy.bank.clone(),
        train_seconds: 0.0,
        extra: serde_json::Value::Null,
    };
    let mut resumed_opt: Option<PathBuf> = None;
    let mut summaries: Vec<StageSummary> = Vec::new();
    let mut evals: Vec<Vec<SkillEval>> = Vec::new();
    let mut owners: Vec<String> = Vec::new();
    let mut eval_seconds = 0.0;
    if opts.resume {
        if let Some(dir) = &latest {
            state = checkpoint::load_policy(dir, &mut policy)?;
            let get = |k: &str| state.extra.get(k).cloned().unwrap_or(serde_json::Value::Null);
            summaries = serde_json::from_value(get("stages")).unwrap_or_default();
            evals = serde_json::from_value(get("evals")).unwrap_or_default();
            owners = serde_json::from_value(get("owners")).unwrap_or_default();
            eval_seconds = get("eval_seconds").as_f64().unwrap_or(0.0);
            pending_start = Some((state.stage, state.iteration));
            if state.stage_done {
                state.stage += 1;
                state.iteration = 0;
                state.stage_done = false;
            } else {
                resumed_opt = Some(dir.clone());
            }
            eprintln!("resuming {} at stage {} iteration {}", root.display(), state.stage + 1, state.iteration);
        } else {
            // killed before its first checkpoint: it starts again from zero, and so does its log
            pending_start = Some((0, 0));
        }
    } else {
        pending_start = Some((0, 0));
    }
    let mut started = false;

    let mut cache: BTreeMap<String, SkillData> = BTreeMap::new();
    let mut batcher = Batcher::new(cfg.grid, cfg.action_grid())?.with_crops(cfg.c2f_extent);
    let mut done_this_process = 0u64;
    let t = &setting.train;
    while state.stage < setting.stages.len() {
        let m = state.stage;
        let st = &setting.stages[m];
        let needed: Vec<String> = setting.stages[..=m].iter().flat_map(|s| s.skills.clone()).collect();
        for sk in &needed {
            if !cache.contains_key(sk) {
                cache.insert(sk.clone(), load_skill(&opts.data, sk, setting.episodes, opts.threads)?);
            }
        }
        let mem = if strategy.replay() { memory_after(setting, m, &cache)? } else { None };
        let mem_data = mem.as_ref().map(|mm| memory_data(mm, &cache)).unwrap_or_default();
        if let Some(mm) = &mem {
            mm.save(&root.join("memory.json"))?;
        }
        let data: Vec<&SkillData> = st.skills.iter().map(|s| &cache[s]).collect();
        let mem_refs: Vec<&SkillData> = mem_data.iter().collect();
        // the teacher: the previous stage's final weights, frozen
        let teacher = if strategy.teacher() && m > 0 {
            let mut tp = Policy::new(&cfg, sep, 0)?;
            checkpoint::load_policy(&stage_dir(root, m - 1, setting.stages[m - 1].iterations), &mut tp)?;
            Some(tp)
        } else {
            None
        };
        if state.iteration == 0 && !state.stage_done {
            open_slots(&mut policy, &data, &enc, m, &mut owners)?;
        }
        let bank = policy.bank.clone();
        let mut opt = Lamb::new(&policy.map, lamb_cfg, &|n| strategy.trainable(n, m, bank.as_ref()))?;
        opt.threads = opts.threads;
        if let Some(dir) = resumed_opt.take() {
            checkpoint::load_optimizer(&dir, &mut opt, &state)?;
        }
        if !started {
            start_run(pending_start.take())?;
            started = true;
        }
        let trainable_params = opt.trainable();
        let total_params = policy.total_params();
        eprintln!(
            "stage {}/{} ({}): {} skill(s) {:?}, {} iterations, memory of {} skill(s), {} of {} parameters train",
            m + 1,
            setting.stages.len(),
            strategy.name(),
            st.skills.len(),
            st.skills,
            st.iterations,
            mem_refs.len(),
            trainable_params,
            total_params
        );
        let bar = if opts.progress && state.iteration < st.iterations {
            let b = indicatif::ProgressBar::new(st.iterations);
            b.set_style(
                indicatif::ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {msg} {per_sec} eta {eta}")
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
                    .progress_chars("=> "),
            );
            b.set_prefix(format!("{}stage {}/{}", opts.label, m + 1, setting.stages.len()));
            b.set_position(state.iteration);
            b
        } else {
            indicatif::ProgressBar::hidden()
        };
        let stage_start = Instant::now();
        let stage_first = state.iteration;
        // without a terminal (a log file, a cluster job) a plain line every tenth of the stage
        let plain = opts.progress && !std::io::IsTerminal::is_terminal(&std::io::stderr());
        let plain_every = (st.iterations / 10).max(1);
        let mut window = Instant::now();
        let mut window_iters = 0u64;
        let mut last_loss;
        let mut log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .with_context(|| format!("cannot open {}", log_path.display()))?;
        let save_extra = |summaries: &Vec<StageSummary>, evals: &Vec<Vec<SkillEval>>, owners: &Vec<String>, es: f64| serde_json::json!({ "stages": summaries, "evals": evals, "owners": owners, "eval_seconds": es });
        while state.iteration < st.iterations {
            if opts.stop_after.is_some_and(|n| done_this_process >= n) {
                bar.abandon();
                return Ok(RunSummary { finished: false, stages: summaries });
            }
            let it = state.iteration;
            let mut rng = crate::util::rng_for(setting.seed, &format!("batch/{m}/{it}"));
            let samples = batcher.draw(&mut rng, &data, &mem_refs, t.batch, t.augmentation(), &enc)?;
            // slots that open now (Algorithm 2 on a sample whose instruction no key matches any
            // more, e.g. after the EMA moved it) train from this step on, like the stage's others
            let mut opened_now: Vec<usize> = Vec::new();
            let codes: Option<Vec<usize>> = match policy.bank.as_mut() {
                None => None,
                Some(bank) => Some(match setting.routing {
                    Routing::Bank => samples
                        .iter()
                        .map(|s| {
                            let r = bank.learn(&s.lang.sentence, m);
                            if r.opened {
                                let name = if s.skill < data.len() {
                                    data[s.skill].skill.clone()
                                } else {
                                    mem_refs[s.skill - data.len()].skill.clone()
                                };
                                owners.push(name);
                                opened_now.push(r.code);
                            }
                            r.code
                        })
                        .collect(),
                    Routing::Oracle => samples
                        .iter()
                        .map(|s| {
                            let name = if s.skill < data.len() {
                                &data[s.skill].skill
                            } else {
                                &mem_refs[s.skill - data.len()].skill
                            };
                            owners.iter().position(|o| o == name).unwrap_or(0)
                        })
                        .collect(),
                }),
            };
            train_new_slots(&mut opt, &policy, &*strategy, m, &opened_now)?;
            let (grads, p) =
                batch_grads(&policy, &opt, samples, codes.as_deref(), opts.threads, &*strategy, teacher.as_ref())?;
            let lr = lr_at(t.lr, t.schedule, t.warmup, it, st.iterations);
            let grad_norm = opt.step_with(&grads, lr, t.clip_norm)?;
            let loss_v = p.iter().sum::<f64>();
            if !loss_v.is_finite() {
                bail!("stage {} iteration {it}: the loss is {loss_v}", m + 1);
            }
            last_loss = loss_v;
            state.iteration += 1;
            done_this_process += 1;
            window_iters += 1;
            if state.iteration % t.log_every == 0 || state.iteration == st.iterations {
                let it_s = window_iters as f64 / window.elapsed().as_secs_f64().max(1e-9);
                let line = LogLine {
                    stage: m,
                    iter: state.iteration,
                    loss: loss_v,
                    trans: p[0],
                    rot: p[1],
                    grip: p[2],
                    coll: p[3],
                    extra: p[4],
                    lr,
                    grad_norm,
                    it_s,
                };
                writeln!(log, "{}", serde_json::to_string(&line)?)?;
                bar.set_message(format!("loss {loss_v:.3}"));
                window = Instant::now();
                window_iters = 0;
            }
            bar.set_position(state.iteration);
            if plain && (state.iteration % plain_every == 0 || state.iteration == st.iterations) {
                let done = state.iteration - stage_first;
                let rate = done as f64 / stage_start.elapsed().as_secs_f64().max(1e-9);
                let eta = (st.iterations - state.iteration) as f64 / rate.max(1e-9);
                eprintln!(
                    "{}stage {}/{}: {}/{} iterations, {rate:.2} it/s, eta {}, loss {loss_v:.3}",
                    opts.label,
                    m + 1,
                    setting.stages.len(),
                    state.iteration,
                    st.iterations,
                    crate::util::hms(eta)
                );
            }
            let at_end = state.iteration == st.iterations;
            if state.iteration % t.checkpoint_every == 0 || at_end {
                if at_end {
                    let seconds = stage_start.elapsed().as_secs_f64();
                    summaries.push(StageSummary {
                        stage: m,
                        skills: st.skills.clone(),
                        iterations: st.iterations,
                        // at the stage's end: with any slot that opened during it
                        trainable_params: opt.trainable(),
                        total_params,
                        seconds,
                        final_loss: last_loss,
                    });
                }
                state.optimizer_steps = opt.steps;
                state.bank = policy.bank.clone();
                state.extra = save_extra(&summaries, &evals, &owners, eval_seconds);
                checkpoint::save(root, &policy, &opt, &state)?;
            }
        }
        bar.finish_and_clear();
        // evaluation, then the stage is done
        if opts.evaluate && evals.len() <= m {
            let t0 = Instant::now();
            let e = evaluate_stage(&policy, &enc, setting, opts, m, &owners)?;
            eval_seconds += t0.elapsed().as_secs_f64();
            evals.push(e);
        }
        state.stage_done = true;
        state.extra = save_extra(&summaries, &evals, &owners, eval_seconds);
        let dir = stage_dir(root, m, st.iterations);
        checkpoint::update_state(&dir, &state)?;
        write_results(setting, root, &evals, &summaries, &owners, sep, eval_seconds, &provenance)?;
        if let Some(s) = summaries.last() {
            eprintln!(
                "stage {} done: {:.1} s of training, loss {:.3}: {}",
                m + 1,
                s.seconds,
                s.final_loss,
                dir.display()
            );
        }
        state.stage += 1;
        state.iteration = 0;
        state.stage_done = false;
    }
    Ok(RunSummary { finished: true, stages: summaries })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::data::synthetic_samples;

    #[test]
    fn a_slot_opened_mid_stage_trains_in_that_stage() {
        let cfg = crate::config::setting::load_model("tiny").unwrap();
        let mut policy = Policy::new(&cfg, true, 0).unwrap();
        let strategy = crate::strategy::nbagent::NbAgent { lambda: 0.2, tau: 2.0 };
        let bank = policy.bank.as_mut().unwrap();
        let mut l = vec![0.0f32; cfg.lang_dim];
        l[0] = 1.0;
        assert!(bank.learn(&l, 0).opened);
        let bank = policy.bank.clone();
        let mut opt =
            Lamb::new(&policy.map, LambConfig::default(), &|n| strategy.trainable(n, 0, bank.as_ref())).unwrap();
        // mid-stage, an instruction orthogonal to every key opens slot 1
        let mut l2 = vec![0.0f32; cfg.lang_dim];
        l2[1] = 1.0;
        let r = policy.bank.as_mut().unwrap().learn(&l2, 0);
        assert!(r.opened && r.code == 1);
        let held = |opt: &Lamb| opt.params.iter().filter(|p| Group::of(&p.0) == Group::Slot(1)).count();
        assert_eq!(held(&opt), 0);
        train_new_slots(&mut opt, &policy, &strategy, 0, &[1]).unwrap();
        assert!(held(&opt) > 0);
        // one step on samples routed to it moves its latents
        let get = |p: &Policy| {
            p.map.data().lock().unwrap()["sep.latents.1"].as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap()
        };
        let before = get(&policy);
        let samples = synthetic_samples(cfg.grid, cfg.lang_len, 2);
        let (grads, _) = batch_grads(&policy, &opt, samples, Some(&[1, 1]), 1, &strategy, None).unwrap();
        opt.step_with(&grads, 1e-2, 10.0).unwrap();
        assert_ne!(before, get(&policy), "the new slot's latents did not train");
        // a slot opened in an earlier stage is not added (it stays frozen)
        let n = opt.params.len();
        train_new_slots(&mut opt, &policy, &strategy, 1, &[0]).unwrap();
        assert_eq!(opt.params.len(), n);
    }
}
