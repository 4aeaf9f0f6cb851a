//! The command line: subcommands, anyhow at the edge, exit codes (0 done, 1 a failed check,
//! 2 bad input or an error).

mod demos;
mod eval;
mod gpus;
mod render;
mod render_nerf;
mod sep;
mod sweep;
mod teacher;
mod train;

use clap::{Parser, Subcommand};

/// `--device` and `--precision`, shared by `train`, `sweep` and `eval` (docs/gpu.md).
#[derive(clap::Args, Debug, Clone)]
pub struct DeviceArgs {
    /// Where the policy runs: cpu, cuda or cuda:N (cuda needs a `--features cuda` build).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Matmul precision on a GPU: f32, or bf16 (bf16 products, f32 weights, gradients and LAMB).
    #[arg(long, default_value = "f32")]
    pub precision: String,
}

impl DeviceArgs {
    /// `--device` parsed (exit 2 naming the value and what is allowed).
    pub fn spec(&self) -> anyhow::Result<nbagent_device::DeviceSpec> {
        self.device.parse().map_err(|e: String| anyhow::anyhow!("--{e}"))
    }

    /// Check both flags (exit 2 naming the value and what is allowed) and open the device.
    pub fn apply(&self) -> anyhow::Result<()> {
        let spec = self.spec()?;
        let precision: nbagent_device::Precision =
            self.precision.parse().map_err(|e: String| anyhow::anyhow!("--{e}"))?;
        nbagent_device::select(spec, precision).map_err(|e| anyhow::anyhow!("--{e}"))
    }
}

use crate::device as nbagent_device;

#[derive(Parser, Debug)]
#[command(name = "nbagent", version, about = "Never-ending behaviour cloning (NBAgent) on a rapier3d simulator")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Build a skill's scene and write PNGs of every camera (RGB, depth, segmentation).
    Render(render::RenderArgs),
    /// Run the scripted experts: record episodes, or `--check` their success per variation.
    Demos(demos::DemosArgs),
    /// Train a setting's stages (e.g. `--setting kitchen-joint`), with checkpoints and --resume.
    Train(train::TrainArgs),
    /// Settings x orders x seeds x methods: every run trained (finished ones skipped, unfinished
    /// ones resumed), e.g. `--settings kitchen-5-1 --methods er,nbagent --seeds 0,1,2`.
    Sweep(sweep::SweepArgs),
    /// Re-evaluate a run (every stage) or one checkpoint in closed loop; optional GIFs.
    Eval(eval::EvalArgs),
    /// The paper's metrics (Base/Novel/All/Avg/For) of a success matrix CSV.
    Metrics(eval::MetricsArgs),
    /// The comparison table (methods x settings) and per-skill table over runs.
    Report(eval::ReportArgs),
    /// Two sets of runs paired by seed, episode by episode on the same test scenes (e.g. a lever's
    /// setting against the shipped one): All and its interval, and the sign test of the episodes.
    Compare(eval::CompareArgs),
    /// How SEP's skill bank routes language: instruction similarity within and across skills,
    /// the delta table, and where given instructions (e.g. paraphrases) go.
    Sep(sep::SepArgs),
    /// SSR's semantic targets: compute (or find current) the teacher's feature maps of every
    /// recorded NeRF view of a suite's training demos, cached next to the episodes.
    Teacher(teacher::TeacherArgs),
}

/// Parse the process arguments, run, and return the exit code.
pub fn main() -> i32 {
    crate::util::tune_allocator();
    // `nbagent demos ... | head` should end quietly, as other Unix tools do, not panic on EPIPE
    #[cfg(unix)]
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { 2 } else { 0 };
            let _ = e.print();
            return code;
        }
    };
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            2
        }
    }
}

pub fn run(cli: Cli) -> anyhow::Result<i32> {
    match cli.command {
        Command::Render(a) => render::run(a),
        Command::Demos(a) => demos::run(a),
        Command::Train(a) => train::run(a),
        Command::Sweep(a) => sweep::run(a),
        Command::Eval(a) => eval::run(a),
        Command::Metrics(a) => eval::metrics(a),
        Command::Report(a) => eval::report(a),
        Command::Compare(a) => eval::compare(a),
        Command::Sep(a) => sep::run(a),
        Command::Teacher(a) => teacher::run(a),
    }
}
