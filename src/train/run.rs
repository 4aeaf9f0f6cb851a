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
use crate::config::setting::{Method, Routing, Schedule, Setting};
use crate::lang::TextEncoder;
use crate::model::perceiver::{q_loss_parts, Group};
use crate::model::policy::Policy;
use crate::model::sep::Codes;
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
) -> Result<(Vec<Option<candle_core::Tensor>>, [f64; 4])> {
    let cfg = &policy.cfg;
    let b = samples.len();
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
    let work = |(part, code): (Vec<super::data::Sample>, Option<Vec<usize>>)| -> Result<(Vec<Option<candle_core::Tensor>>, [f64; 4])> {
        let share = part.len() as f64 / b as f64;
        let batch = to_batch(part, cfg.grid, cfg.lang_len, &dev)?;
        let codes = code.map(|c| Codes::new(&c, &dev)).transpose()?;
        let out = policy.model.forward(&batch.voxels, &batch.proprio, &batch.lang, codes.as_ref())?;
        let parts = q_loss_parts(&out, &batch.targets)?;
        let loss = (((&parts[0] + &parts[1])? + (&parts[2] + &parts[3])?)? * share)?;
        let grads = opt.collect(&loss.backward()?);
        let mut p = [0f64; 4];
        for (v, t) in p.iter_mut().zip(&parts) {
            *v = t.to_scalar::<f32>()? as f64 * share;
        }
        Ok((grads, p))
    };
    let results: Vec<Result<_>> = if w == 1 {
        chunks.into_iter().map(work).collect()
    } else {
        std::thread::scope(|s| {
            let hs: Vec<_> = chunks.into_iter().map(|c| s.spawn(|| work(c))).collect();
            hs.into_iter().map(|h| h.join().unwrap_or_else(|_| Err(anyhow::anyhow!("a training worker panicked")))).collect()
        })
    };
    let mut total: Option<(Vec<Option<candle_core::Tensor>>, [f64; 4])> = None;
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

/// Does the method use SEP?
pub fn uses_sep(m: Method) -> bool {
    match m {
        Method::Joint => false,
    }
}

/// Which variables train in `stage`: everything in the first stage; with SEP in later stages, the
/// skill-shared I/O layers and the slots this stage opened (the latent trunk and earlier skills'
/// slots are frozen, as the paper's SEP trains only skill-specific latents and LoRA on top of
/// the shared backbone).
pub fn trainable(name: &str, stage: usize, sep: bool, bank: Option<&crate::model::sep::SkillBank>) -> bool {
    match Group::of(name) {
        Group::Slot(h) => bank.is_some_and(|b| b.opened.get(h).is_some_and(|&s| s == stage)),
        Group::Trunk if sep && stage > 0 => false,
        _ => true,
    }
}

fn rebuild_optimizer(policy: &Policy, stage: usize, lamb: LambConfig) -> Result<Lamb> {
    let sep = policy.bank.is_some();
    let bank = policy.bank.clone();
    Ok(Lamb::new(&policy.map, lamb, &|n| trainable(n, stage, sep, bank.as_ref()))?)
}

/// Open slots for every instruction of the stage's demos before training, in a fixed order, so
/// the optimiser knows from its first step which slots it trains (Algorithm 2 run over the stage's
/// instructions; during training the bank keeps updating by Eq. 12 per sample).
fn open_slots(policy: &mut Policy, data: &[&SkillData], enc: &TextEncoder, stage: usize) -> Result<()> {
    let Some(bank) = policy.bank.as_mut() else { return Ok(()) };
    for sd in data {
        for ep in &sd.episodes {
            bank.learn(&enc.encode(&ep.instruction)?.sentence, stage);
        }
    }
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

/// Train every stage of `setting` (or continue a killed run with `resume`).
pub fn train(setting: &Setting, opts: &RunOptions) -> Result<RunSummary> {
    let cfg = setting.model_config()?;
    if cfg.lang_dim != crate::lang::DIM {
        bail!("model lang_dim = {} but the text encoder gives {} features", cfg.lang_dim, crate::lang::DIM);
    }
    let root = &opts.run_dir;
    let setting_json = serde_json::to_string_pretty(setting)?;
    let latest = checkpoint::latest(root)?;
    if opts.resume {
        let stored = std::fs::read_to_string(root.join("setting.json"))
            .with_context(|| format!("--resume: {} is not a run directory", root.display()))?;
        if stored != setting_json {
            bail!("--resume: {} was started with another setting (see its setting.json)", root.display());
        }
    } else if latest.is_some() || root.join("setting.json").exists() {
        bail!(
            "run directory {} already holds a run: pass --resume to continue it, or choose another --run",
            root.display()
        );
    } else {
        std::fs::create_dir_all(root).with_context(|| format!("cannot create {}", root.display()))?;
        crate::util::write_atomic(&root.join("setting.json"), setting_json.as_bytes())?;
    }
    let enc = TextEncoder::load(&opts.cache, cfg.lang_len)?;
    let sep = uses_sep(setting.method);
    let mut policy = Policy::new(&cfg, sep, setting.seed)?;
    let lamb_cfg = LambConfig { lr: setting.train.lr, ..LambConfig::default() };
    let log_path = root.join("train_log.jsonl");

    // where to start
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
    if opts.resume {
        if let Some(dir) = &latest {
            state = checkpoint::load_policy(dir, &mut policy)?;
            if let Some(s) = state.extra.get("stages") {
                summaries = serde_json::from_value(s.clone()).unwrap_or_default();
            }
            truncate_log(&log_path, state.stage, state.iteration)?;
            if state.stage_done {
                state.stage += 1;
                state.iteration = 0;
                state.stage_done = false;
            } else {
                resumed_opt = Some(dir.clone());
            }
            eprintln!("resuming {} at stage {} iteration {}", root.display(), state.stage, state.iteration);
        }
    } else {
        truncate_log(&log_path, 0, 0)?;
    }

    let mut cache: BTreeMap<String, SkillData> = BTreeMap::new();
    let mut batcher = Batcher::new(cfg.grid)?;
    let mut done_this_process = 0u64;
    let t = &setting.train;
    while state.stage < setting.stages.len() {
        let m = state.stage;
        let st = &setting.stages[m];
        for sk in &st.skills {
            if !cache.contains_key(sk) {
                cache.insert(sk.clone(), load_skill(&opts.data, sk, setting.episodes, opts.threads)?);
            }
        }
        let data: Vec<&SkillData> = st.skills.iter().map(|s| &cache[s]).collect();
        if state.iteration == 0 {
            open_slots(&mut policy, &data, &enc, m)?;
        }
        let mut opt = rebuild_optimizer(&policy, m, lamb_cfg)?;
        if let Some(dir) = resumed_opt.take() {
            checkpoint::load_optimizer(&dir, &mut opt, &state)?;
        }
        let trainable_params = opt.trainable();
        let total_params = policy.total_params();
        eprintln!(
            "stage {}/{}: {} skill(s), {} iterations, {} of {} parameters train",
            m + 1,
            setting.stages.len(),
            st.skills.len(),
            st.iterations,
            trainable_params,
            total_params
        );
        let bar = if opts.progress {
            let b = indicatif::ProgressBar::new(st.iterations);
            b.set_style(
                indicatif::ProgressStyle::with_template(
                    "{prefix} [{bar:30}] {pos}/{len} {msg} {per_sec} eta {eta}",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
                .progress_chars("=> "),
            );
            b.set_prefix(format!("stage {}", m + 1));
            b.set_position(state.iteration);
            b
        } else {
            indicatif::ProgressBar::hidden()
        };
        let stage_start = Instant::now();
        let mut window = Instant::now();
        let mut window_iters = 0u64;
        let mut last_loss = f64::NAN;
        let mut log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .with_context(|| format!("cannot open {}", log_path.display()))?;
        while state.iteration < st.iterations {
            if opts.stop_after.is_some_and(|n| done_this_process >= n) {
                bar.abandon();
                return Ok(RunSummary { finished: false, stages: summaries });
            }
            let it = state.iteration;
            let mut rng = crate::util::rng_for(setting.seed, &format!("batch/{m}/{it}"));
            let samples = batcher.draw(&mut rng, &data, t.batch, t.augment, &enc)?;
            let codes: Option<Vec<usize>> = match policy.bank.as_mut() {
                None => None,
                Some(bank) => Some(match setting.routing {
                    Routing::Bank => samples.iter().map(|s| bank.learn(&s.lang.sentence, m).code).collect(),
                    Routing::Oracle => {
                        let offset: usize = setting.stages[..m].iter().map(|s| s.skills.len()).sum();
                        samples.iter().map(|s| offset + s.skill).collect()
                    }
                }),
            };
            let (grads, p) = batch_grads(&policy, &opt, samples, codes.as_deref(), opts.threads)?;
            let lr = lr_at(t.lr, t.schedule, t.warmup, it, st.iterations);
            let grad_norm = opt.step_with(&grads, lr, t.clip_norm)?;
            let loss_v = p.iter().sum::<f64>();
            if !loss_v.is_finite() {
                bail!("stage {m} iteration {it}: the loss is {loss_v}");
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
            let at_end = state.iteration == st.iterations;
            if state.iteration % t.checkpoint_every == 0 && !at_end {
                state.optimizer_steps = opt.steps;
                state.bank = policy.bank.clone();
                state.train_seconds += stage_start.elapsed().as_secs_f64();
                state.extra = serde_json::json!({ "stages": summaries });
                checkpoint::save(root, &policy, &opt, &state)?;
                state.train_seconds -= stage_start.elapsed().as_secs_f64();
            }
        }
        bar.finish_and_clear();
        let seconds = stage_start.elapsed().as_secs_f64();
        state.train_seconds += seconds;
        summaries.push(StageSummary {
            stage: m,
            skills: st.skills.clone(),
            iterations: st.iterations,
            trainable_params,
            total_params,
            seconds,
            final_loss: last_loss,
        });
        state.optimizer_steps = opt.steps;
        state.bank = policy.bank.clone();
        state.stage_done = true;
        state.extra = serde_json::json!({ "stages": summaries });
        let dir = checkpoint::save(root, &policy, &opt, &state)?;
        eprintln!("stage {} done in {seconds:.1} s, loss {last_loss:.3}: {}", m + 1, dir.display());
        state.stage += 1;
        state.iteration = 0;
        state.stage_done = false;
    }
    Ok(RunSummary { finished: true, stages: summaries })
}
