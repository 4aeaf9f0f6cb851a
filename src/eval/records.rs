//! What a run's results carry beside its success matrix: the training loss at the end of each
//! stage (read from its log) and the run its first stage was taken from, if any.

/// What a run's `first_stage.json` holds: the run its first stage was taken from
/// (`experiment::share`).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct FirstStage {
    /// The donor's run directory, as it was given.
    pub from: std::path::PathBuf,
    pub method: String,
    /// The donor's checkpoint that was copied.
    pub checkpoint: String,
    /// Iterations this run trained itself and found equal to the donor's, term by term.
    pub verified_iterations: u64,
}

/// The training loss at the end of a stage: the mean over the stage's last tenth of logged lines
/// (at least one), so that one batch's noise does not decide it.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageLoss {
    /// PerAct's cross-entropy: translation + rotation + gripper + collision.
    pub behaviour: f64,
    /// The method's own term (distillation, SRD), already weighted.
    pub extra: f64,
    /// SSR's term.
    pub ssr: f64,
}

impl StageLoss {
    /// Per stage, from a run's log (lines of a stage in the order written).
    pub fn of_log(text: &str) -> Vec<StageLoss> {
        let lines: Vec<crate::train::step::LogLine> =
            text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
        let stages = lines.iter().map(|l| l.stage + 1).max().unwrap_or(0);
        (0..stages)
            .map(|m| {
                let of: Vec<&crate::train::step::LogLine> = lines.iter().filter(|l| l.stage == m).collect();
                let tail = &of[of.len() - (of.len() / 10).max(1).min(of.len())..];
                let n = tail.len().max(1) as f64;
                let mean = |f: &dyn Fn(&crate::train::step::LogLine) -> f64| tail.iter().map(|l| f(l)).sum::<f64>() / n;
                StageLoss {
                    behaviour: mean(&|l| l.trans + l.rot + l.grip + l.coll),
                    extra: mean(&|l| l.extra),
                    ssr: mean(&|l| l.ssr),
                }
            })
            .collect()
    }
}
