//! The orchestration layer: a run's stage loop. Start a run or resume a killed one (`start`),
//! then per stage: prepare it (its skills' demos, the replay memory, the teacher, SEP's new slots,
//! the optimiser: `stage`), train its iterations (`train::step` does one), evaluate it in closed
//! loop and write the run's results (`results`). `nbagent train`, `nbagent sweep` and `nbagent
//! eval --run` all go through here.
//!
//! Run directory (`--run`, default `runs/<setting>-<method>-seed<seed>`):
//! - `setting.json`: the setting this run trains (a resume with another one is refused);
//! - `lock`: the process training it now, while one does (`lock`: a second one is refused);
//! - `provenance.json`: commit, CPU, SIMD level and threads of each process that trained it;
//! - `train_log.jsonl`: one line per `log_every` iterations (stage, iteration, loss and its four
//!   terms, learning rate, gradient norm, it/s);
//! - `checkpoints/`: see `train::checkpoint`;
//! - `results.json`, `matrix.csv`, `metrics.md`, `episodes.csv` and the figures, rewritten after
//!   every stage (see `eval::report`).
//!
//! Determinism: weights are seeded by name, each iteration's batch by (seed, stage, iteration), and
//! the checkpoint holds the weights, LAMB's moments and the skill bank, so `--resume` after a kill
//! gives the same bits as a run that was never stopped (same thread count and CPU).

pub mod lock;
pub mod results;
pub mod share;
mod stage;
mod start;

pub use crate::train::step::StageSummary;
pub use results::{evaluate_skills, latest_run, matrix_of, reevaluate, EvalPlan, PlanOverride};
pub use start::setting_differs;

use crate::config::setting::Setting;
use crate::config::SimConfig;
use crate::train::checkpoint;
use anyhow::Result;
use std::collections::BTreeMap;
use std::path::PathBuf;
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
    /// Closed-loop evaluation after every stage (off only for tests of the loop itself, and on
    /// data-parallel ranks other than 0).
    pub evaluate: bool,
    /// This process's place in a data-parallel run (`--gpus`); one process by default.
    pub ranks: crate::train::dist::Ranks,
    /// A run to take the first stage from, once this run's own first iterations have given its
    /// bits (`share`); ignored by a run past its first stage's first iterations.
    pub first_stage_from: Option<share::Donor>,
    /// Which checkpoints the run keeps (`--keep-checkpoints`).
    pub keep: crate::train::checkpoint::Keep,
}

/// What a finished (or stopped) run reports.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RunSummary {
    pub finished: bool,
    pub stages: Vec<StageSummary>,
}

/// Train every stage of `setting` (or continue a killed run with `opts.resume`), evaluating after
/// each stage and writing the run's results.
pub fn run(setting: &Setting, opts: &RunOptions) -> Result<RunSummary> {
    let mut run = start::Run::open(setting, opts)?;
    // every skill's training demos, loaded once for the whole run
    let mut cache = BTreeMap::new();
    let mut donor = opts.first_stage_from.clone();
    while run.state.stage < setting.stages.len() {
        let m = run.state.stage;
        let mut stage = stage::prepare(&mut run, &mut cache, m)?;
        run.start_once()?;
        if let (0, Some(d), Some(v)) = (m, donor.take(), share::verify_iterations(setting)) {
            if run.state.iteration < v && !run.state.stage_done {
                run.pause_at = Some(v);
                stage::train(&mut run, &mut stage, &cache, m)?;
                run.pause_at = None;
                if run.state.iteration < v {
                    // stopped (`stop_after`) before the comparison
                    return Ok(RunSummary { finished: false, stages: run.summaries });
                }
                if share::adopt(&mut run, &d, v)? {
                    // the run now stands where one killed after the stage's last iteration would
                    continue;
                }
            }
        }
        if !stage::train(&mut run, &mut stage, &cache, m)? {
            return Ok(RunSummary { finished: false, stages: run.summaries });
        }
        drop(stage);
        finish_stage(&mut run, m)?;
    }
    Ok(RunSummary { finished: true, stages: run.summaries })
}

/// After stage `m`'s last iteration: evaluate in closed loop, mark the stage done in its final
/// checkpoint, rewrite the results.
fn finish_stage(run: &mut start::Run, m: usize) -> Result<()> {
    let (setting, opts) = (run.setting, run.opts);
    if opts.evaluate && run.evals.len() <= m {
        let t0 = Instant::now();
        let skills = results::skills_after(setting, m);
        let e = evaluate_skills(&run.policy, &run.enc, setting, &opts.sim, &skills, opts.threads, &run.owners, m)?;
        run.eval_seconds += t0.elapsed().as_secs_f64();
        run.evals.push(e);
    }
    run.state.stage_done = true;
    run.state.extra = run.extra();
    let dir = checkpoint::stage_dir(&opts.run_dir, m, setting.stages[m].iterations);
    checkpoint::update_state(&dir, &run.state)?;
    if opts.keep == checkpoint::Keep::StageEnds {
        // also what a shared first stage left beside the donor's final checkpoint
        checkpoint::prune_stage(&opts.run_dir, m, setting.stages[m].iterations)?;
    }
    results::write(
        setting,
        &opts.run_dir,
        &run.evals,
        &run.summaries,
        &run.owners,
        run.strategy.sep(),
        run.eval_seconds,
        &run.provenance,
    )?;
    if let Some(s) = run.summaries.last() {
        eprintln!("stage {} done: {:.1} s of training, loss {:.3}: {}", m + 1, s.seconds, s.final_loss, dir.display());
    }
    run.state.stage += 1;
    run.state.iteration = 0;
    run.state.stage_done = false;
    run.stage_seconds = 0.0;
    Ok(())
}
