//! One stage: prepare it (its demos, the replay memory, the frozen teacher, SEP's slots for its
//! instructions, the optimiser over what the strategy trains), then train its iterations with
//! logs, progress and checkpoints.

use super::start::Run;
use crate::data::memory::{EpisodeRef, HerdingSelection, RandomSelection, ReplayMemory, SelectionRule};
use crate::model::policy::Policy;
use crate::train::checkpoint;
use crate::train::data::{load_skill_with, Keep, SkillData, TrainEpisode};
use crate::train::lamb::Lamb;
use crate::train::step::{
    batch_grads_ranked, lr_at, open_slots, route_batch, train_routed_slots, LogLine, StageSummary,
};
use anyhow::{bail, Context, Result};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

/// The replay memory after stages `0..m`: `per_skill` episodes of every skill learned so far,
/// chosen from its training episodes by the seeded random rule, or by herding in the feature
/// space of `herding` (the previous stage's final policy, so the memory is re-selected as the
/// features move); deterministic both ways, so a resumed run rebuilds the same memory.
fn memory_after(
    setting: &crate::config::setting::Setting,
    m: usize,
    cache: &BTreeMap<String, SkillData>,
    herding: Option<(&Policy, &crate::lang::TextEncoder, usize)>,
) -> Result<Option<ReplayMemory>> {
    if setting.memory == 0 || m == 0 {
        return Ok(None);
    }
    let old: Vec<&String> = setting.stages[..m].iter().flat_map(|st| &st.skills).collect();
    let random = RandomSelection { seed: setting.seed };
    let herd = match herding {
        Some((policy, enc, threads)) => {
            let eps: Vec<&TrainEpisode> = old.iter().flat_map(|sk| &cache[*sk].episodes).collect();
            let feats = crate::util::parallel_map(eps.len(), threads.max(1), &|i| episode_feature(policy, eps[i], enc));
            let mut features = BTreeMap::new();
            for (e, f) in eps.iter().zip(feats) {
                features.insert(e.file.clone(), f?);
            }
            Some(HerdingSelection { features })
        }
        None => None,
    };
    let rule: &dyn SelectionRule = match &herd {
        Some(h) => h,
        None => &random,
    };
    let mut mem = ReplayMemory::new(setting.memory, rule)?;
    for sk in old {
        let cands: Vec<EpisodeRef> = cache[sk]
            .episodes
            .iter()
            .map(|e| EpisodeRef { file: e.file.clone(), variation: e.variation, seed: e.seed })
            .collect();
        mem.add_skill(sk, &cands, rule);
    }
    Ok(Some(mem))
}

/// An episode's feature for herding: the mean of the L2-normalised pooled features (what the
/// rotation, gripper and collision heads read) of its observations, each with the proprio of the
/// first training pair that observes it, without augmentation.
fn episode_feature(policy: &Policy, ep: &TrainEpisode, enc: &crate::lang::TextEncoder) -> Result<Vec<f32>> {
    let mut observer = crate::model::input::Observer::for_model(&policy.cfg)?;
    let lang = enc.encode(&ep.instruction)?;
    let mut obs = Vec::new();
    for o in &ep.obs {
        let Some(pair) = ep.pairs.iter().find(|p| p.obs_step == o.step) else { continue };
        obs.push(observer.observe_with(
            &ep.points(o),
            &o.rgb,
            ep.front_map(o),
            pair.open_amount,
            pair.t,
            lang.clone(),
        )?);
    }
    let x = crate::model::input::ModelInput::stack(obs.iter(), &policy.cfg, &policy.device)?;
    let out = policy.forward(&x, None, None)?;
    let pooled = out.features.ok_or_else(|| anyhow::anyhow!("a forward without features"))?.pooled;
    let norm = pooled.sqr()?.sum_keepdim(1)?.sqrt()?.clamp(1e-12, f64::INFINITY)?;
    Ok(pooled.broadcast_div(&norm)?.mean(0)?.to_vec1::<f32>()?)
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

/// Free the observations of old skills' episodes that are not in the replay memory: nothing reads
/// them again. The seeded random rule keeps choosing the same episodes from the same candidates,
/// so each episode stays in the cache (its file, variation and seed, which the rule reads) with
/// its observations, pairs and views dropped. (Herding re-selects from every episode's features
/// each stage, so it keeps them all.) At the last stage of kitchen-5-1 this keeps 20 + 9 x 4 of
/// the 200 episodes' data, not all of them.
fn release_unremembered(cache: &mut BTreeMap<String, SkillData>, mem: &ReplayMemory) {
    for (sk, kept) in &mem.skills {
        let Some(data) = cache.get_mut(sk) else { continue };
        for e in data.episodes.iter_mut().filter(|e| !kept.iter().any(|r| r.file == e.file)) {
            e.obs = Vec::new();
            e.pairs = Vec::new();
            e.ring = None;
        }
    }
}

/// A prepared stage.
pub struct Stage {
    /// The replay memory's episodes (empty without replay).
    memory: Vec<SkillData>,
    /// The previous stage's final weights, frozen (for the strategies that distil).
    teacher: Option<Policy>,
    opt: Lamb,
}

/// Prepare stage `m`: load its skills' demos into `cache`, build and save the replay memory,
/// load the teacher, open SEP's slots for the stage's instructions (at its first iteration) and
/// build the optimiser over what the strategy trains (with its moments on a resume mid-stage).
pub fn prepare(run: &mut Run, cache: &mut BTreeMap<String, SkillData>, m: usize) -> Result<Stage> {
    let (setting, opts) = (run.setting, run.opts);
    let st = &setting.stages[m];
    let needed: Vec<String> = setting.stages[..=m].iter().flat_map(|s| s.skills.clone()).collect();
    for sk in &needed {
        if !cache.contains_key(sk) {
            let ssr = run.strategy.ssr();
            let keep = Keep {
                views: ssr.as_ref().map_or(0, |s| s.views),
                ring_teacher: run.teacher_net.as_ref().filter(|_| ssr.as_ref().is_some_and(|s| s.has_teacher())),
                front_teacher: run.teacher_net.as_ref().filter(|_| run.cfg.teacher_voxels > 0),
                rule: setting.train.keyframes,
            };
            cache.insert(sk.clone(), load_skill_with(&opts.data, sk, setting.episodes, opts.threads, &keep)?);
        }
    }
    let teacher = if (run.strategy.teacher() || run.strategy.herding()) && m > 0 {
        let mut tp = Policy::new(&run.cfg, run.strategy.model(), 0)?;
        if let Some(ssr) = run.strategy.ssr() {
            tp = tp.with_ssr(ssr.nerf(), 0)?;
        }
        let prev = &setting.stages[m - 1];
        checkpoint::load_policy(&checkpoint::stage_dir(&opts.run_dir, m - 1, prev.iterations), &mut tp)?;
        Some(tp)
    } else {
        None
    };
    let herding = teacher.as_ref().filter(|_| run.strategy.herding()).map(|t| (t, &run.enc, opts.threads));
    let mem = if run.strategy.replay() { memory_after(setting, m, cache, herding)? } else { None };
    let memory = mem.as_ref().map(|mm| memory_data(mm, cache)).unwrap_or_default();
    if let Some(mm) = &mem {
        mm.save(&opts.run_dir.join("memory.json"))?;
        if !run.strategy.herding() {
            release_unremembered(cache, mm);
        }
    }
    let teacher = teacher.filter(|_| run.strategy.teacher());
    if run.state.iteration == 0 && !run.state.stage_done {
        let data: Vec<&SkillData> = st.skills.iter().map(|s| &cache[s]).collect();
        open_slots(&mut run.policy, &data, &run.enc, m, &mut run.owners)?;
        if m > 0 {
            run.strategy.begin_stage(&run.policy.map, setting.seed, m)?;
        }
    }
    let bank = run.policy.bank.clone();
    let strategy = &run.strategy;
    let mut opt = Lamb::new(&run.policy.map, run.lamb, &|n| strategy.trainable(n, m, bank.as_ref()))?;
    opt.threads = opts.threads;
    if let Some(dir) = run.resumed_opt.take() {
        checkpoint::load_optimizer(&dir, &mut opt, &run.state)?;
    }
    Ok(Stage { memory, teacher, opt })
}

/// Progress of a stage: an indicatif bar on a terminal; without one (a log file, a cluster job)
/// a plain line every tenth of the stage.
struct Progress {
    bar: indicatif::ProgressBar,
    plain: bool,
    every: u64,
    start: Instant,
    first: u64,
}

impl Progress {
    fn new(run: &Run, m: usize) -> Progress {
        let (opts, stages) = (run.opts, run.setting.stages.len());
        let iterations = run.setting.stages[m].iterations;
        let bar = if opts.progress && run.state.iteration < iterations {
            let b = indicatif::ProgressBar::new(iterations);
            b.set_style(
                indicatif::ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {msg} {per_sec} eta {eta}")
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
                    .progress_chars("=> "),
            );
            b.set_prefix(format!("{}stage {}/{stages}", opts.label, m + 1));
            b.set_position(run.state.iteration);
            b
        } else {
            indicatif::ProgressBar::hidden()
        };
        Progress {
            bar,
            plain: opts.progress && !std::io::IsTerminal::is_terminal(&std::io::stderr()),
            every: (iterations / 10).max(1),
            start: Instant::now(),
            first: run.state.iteration,
        }
    }

    fn update(&self, run: &Run, m: usize, loss: f64) {
        let (it, total) = (run.state.iteration, run.setting.stages[m].iterations);
        self.bar.set_position(it);
        if self.plain && (it % self.every == 0 || it == total) {
            let rate = (it - self.first) as f64 / self.start.elapsed().as_secs_f64().max(1e-9);
            let eta = (total - it) as f64 / rate.max(1e-9);
            eprintln!(
                "{}stage {}/{}: {it}/{total} iterations, {rate:.2} it/s, eta {}, loss {loss:.3}",
                run.opts.label,
                m + 1,
                run.setting.stages.len(),
                crate::util::hms(eta)
            );
        }
    }
}

/// The weights, LAMB's moments and the loop's state (with the bank and the run's progress).
fn save_checkpoint(run: &mut Run, opt: &Lamb) -> Result<()> {
    run.state.optimizer_steps = opt.steps;
    run.state.bank = run.policy.bank.clone();
    run.state.extra = run.extra();
    checkpoint::save(&run.opts.run_dir, &run.policy, opt, &run.state)?;
    if run.opts.keep == checkpoint::Keep::StageEnds {
        checkpoint::prune_stage(&run.opts.run_dir, run.state.stage, run.state.iteration)?;
    }
    Ok(())
}

/// Train stage `m`'s remaining iterations, logging every `log_every` and checkpointing every
/// `checkpoint_every` and at the end. `Ok(false)` when `stop_after` stopped it (as if killed).
pub fn train(run: &mut Run, stage: &mut Stage, cache: &BTreeMap<String, SkillData>, m: usize) -> Result<bool> {
    let (setting, opts) = (run.setting, run.opts);
    let st = &setting.stages[m];
    let t = &setting.train;
    let data: Vec<&SkillData> = st.skills.iter().map(|s| &cache[s]).collect();
    let mem_refs: Vec<&SkillData> = stage.memory.iter().collect();
    let total_params = run.policy.total_params();
    eprintln!(
        "stage {}/{} ({}): {} skill(s) {:?}, {} iterations, memory of {} skill(s), {} of {} parameters train",
        m + 1,
        setting.stages.len(),
        run.strategy.name(),
        st.skills.len(),
        st.skills,
        st.iterations,
        mem_refs.len(),
        stage.opt.trainable(),
        total_params
    );
    let progress = Progress::new(run, m);
    // the stage's time before this call (earlier processes, or a pause for the shared-stage check)
    let seconds_before = run.stage_seconds;
    let log_path = opts.run_dir.join("train_log.jsonl");
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("cannot open {}", log_path.display()))?;
    let mut window = Instant::now();
    let mut window_iters = 0u64;
    while run.state.iteration < st.iterations {
        if opts.stop_after.is_some_and(|n| run.done_this_process >= n)
            || run.pause_at.is_some_and(|p| run.state.iteration >= p)
        {
            progress.bar.abandon();
            run.stage_seconds = seconds_before + progress.start.elapsed().as_secs_f64();
            return Ok(false);
        }
        let it = run.state.iteration;
        let mut rng = crate::util::rng_for(setting.seed, &format!("batch/{m}/{it}"));
        let samples = run.batcher.draw(&mut rng, &data, &mem_refs, t.batch, t.augmentation(), &run.enc)?;
        // slots this stage reaches for the first time (opened now by Algorithm 2 on a sample no key
        // matches any more, e.g. after the EMA moved one, or matched for the first time) train
        // from this step on where the strategy says they train
        let (codes, first) =
            route_batch(&mut run.policy, setting.routing, &samples, &data, &mem_refs, &mut run.owners, m);
        let opt = &mut stage.opt;
        train_routed_slots(opt, &run.policy, &*run.strategy, m, &first)?;
        let (grads, p) = batch_grads_ranked(
            &run.policy,
            opt,
            samples,
            codes.as_deref(),
            opts.threads,
            &*run.strategy,
            stage.teacher.as_ref(),
            m,
            &opts.ranks,
        )?;
        let lr = lr_at(t.lr, t.schedule, t.warmup, it, st.iterations);
        let grad_norm = opt.step_with(&grads, lr, t.clip_norm)?;
        let loss = p.total();
        if !loss.is_finite() {
            bail!("stage {} iteration {it}: the loss is {loss}", m + 1);
        }
        run.state.iteration += 1;
        run.done_this_process += 1;
        window_iters += 1;
        if run.state.iteration % t.log_every == 0 || run.state.iteration == st.iterations {
            let it_s = window_iters as f64 / window.elapsed().as_secs_f64().max(1e-9);
            writeln!(log, "{}", serde_json::to_string(&LogLine::of(m, run.state.iteration, p, lr, grad_norm, it_s))?)?;
            progress.bar.set_message(format!("loss {loss:.3}"));
            window = Instant::now();
            window_iters = 0;
        }
        progress.update(run, m, loss);
        let at_end = run.state.iteration == st.iterations;
        run.stage_seconds = seconds_before + progress.start.elapsed().as_secs_f64();
        if at_end {
            run.summaries.push(StageSummary {
                stage: m,
                skills: st.skills.clone(),
                iterations: st.iterations,
                // at the stage's end: with any slot that opened during it
                trainable_params: stage.opt.trainable(),
                total_params,
                seconds: run.stage_seconds,
                final_loss: loss,
            });
        }
        if run.state.iteration % t.checkpoint_every == 0 || at_end {
            save_checkpoint(run, &stage.opt)?;
        }
    }
    progress.bar.finish_and_clear();
    Ok(true)
}
