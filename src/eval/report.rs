//! Per-run results (`results.json`, `matrix.csv`, `metrics.md`, `episodes.csv`, `matrix.png/.svg`,
//! `stages.png/.svg`) and
//! the cross-run comparison table of `nbagent report`.

use super::metrics::{round1, Matrix, Metrics};
pub use super::records::StageLoss;
use super::stats::{paired, Estimate};
use super::SkillEval;
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const RESULTS_FORMAT: &str = "nbagent-results-1";

fn one() -> usize {
    1
}

/// The paper's compute table for one run.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct Compute {
    pub total_params: usize,
    /// Trainable parameters of each stage.
    pub trainable_params: Vec<usize>,
    /// Seconds per 100 training iterations, over all stages.
    pub seconds_per_100_iterations: f64,
    pub train_seconds: f64,
    pub eval_seconds: f64,
    /// Bytes of one checkpoint's weights and of the replay memory's episode files at the end.
    pub checkpoint_bytes: u64,
    pub memory_bytes: u64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Results {
    pub format: String,
    pub setting: String,
    pub method: String,
    pub seed: u64,
    /// Task order (1 = the paper's IDs).
    #[serde(default = "one")]
    pub order: usize,
    pub matrix: Matrix,
    pub metrics: Metrics,
    /// Evaluations after every stage (the episodes' outcomes included).
    pub evals: Vec<Vec<SkillEval>>,
    pub compute: Compute,
    /// Routing: share of evaluated episodes of each skill whose instruction went to a slot opened
    /// for that skill (SEP only).
    #[serde(default)]
    pub routing_accuracy: Option<f64>,
    /// The commit, CPU, SIMD level and threads of each process that trained the run (one entry
    /// unless it was resumed elsewhere); empty in results written before this was recorded.
    #[serde(default)]
    pub provenance: Vec<crate::provenance::Provenance>,
    /// The setting's stages; the run is unfinished while the matrix has fewer rows (its metrics
    /// are then those of its last finished stage). 0 in results written before this was recorded.
    #[serde(default)]
    pub stages_total: usize,
    /// The run its first stage was taken from (`experiment::share`), when it was.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub first_stage_from: Option<super::records::FirstStage>,
    /// The training loss at the end of each stage, from `train_log.jsonl` ([`StageLoss::of_log`]);
    /// not stored in `results.json` (the log is beside it), filled in when a run is read.
    #[serde(skip)]
    pub stage_losses: Vec<StageLoss>,
}

impl Results {
    /// Every stage trained and evaluated.
    pub fn finished(&self) -> bool {
        self.stages_total == 0 || self.matrix.rows.len() >= self.stages_total
    }

    pub fn read(path: &Path) -> Result<Results> {
        let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
        let r: Results =
            serde_json::from_slice(&bytes).with_context(|| format!("{}: not a results file", path.display()))?;
        if r.format != RESULTS_FORMAT {
            anyhow::bail!("{}: format {:?}, expected {RESULTS_FORMAT:?}", path.display(), r.format);
        }
        Ok(r)
    }

    pub fn metrics_markdown(&self) -> String {
        let m = &self.metrics;
        let f = |x: Option<f64>| x.map(|v| format!("{:.1}", round1(v))).unwrap_or_else(|| "-".into());
        let mut s = format!("# {} / {} (seed {})\n\n", self.setting, self.method, self.seed);
        if !self.finished() {
            s.push_str(&format!(
                "Unfinished: {} of {} stages; the metrics are those after stage {}, over the skills learned by then.\n\n",
                self.matrix.rows.len(),
                self.stages_total,
                self.matrix.rows.len()
            ));
        }
        s.push_str("| Base | Novel | All | Avg | For |\n|---|---|---|---|---|\n");
        s.push_str(&format!(
            "| {:.1} | {} | {:.1} | {} | {} |\n\n",
            round1(m.base),
            f(m.novel),
            round1(m.all),
            f(m.avg),
            f(m.forgetting)
        ));
        s.push_str("Success (%) after each stage:\n\n| stage |");
        for sk in &self.matrix.skills {
            s.push_str(&format!(" {sk} |"));
        }
        s.push_str(" All |\n|---|");
        s.push_str(&"---|".repeat(self.matrix.skills.len() + 1));
        s.push('\n');
        for (i, row) in self.matrix.rows.iter().enumerate() {
            s.push_str(&format!("| {} |", i + 1));
            for v in row {
                s.push_str(&if v.is_finite() { format!(" {v:.1} |") } else { " |".into() });
            }
            s.push_str(&format!(" {:.1} |\n", m.all_per_stage[i]));
        }
        let c = &self.compute;
        s.push_str(&format!(
            "\nTrainable parameters per stage: {:?} of {}; {:.1} s per 100 iterations; training {:.0} s, \
             evaluation {:.0} s; checkpoint {:.1} MB, memory {:.1} MB.\n",
            c.trainable_params,
            c.total_params,
            c.seconds_per_100_iterations,
            c.train_seconds,
            c.eval_seconds,
            c.checkpoint_bytes as f64 / 1e6,
            c.memory_bytes as f64 / 1e6
        ));
        if let Some(r) = self.routing_accuracy {
            s.push_str(&format!("SEP routing: {r:.1}% of evaluated instructions reached their own skill's slot.\n"));
        }
        s
    }

    /// The header of [`Results::episodes_csv`].
    pub const EPISODES_HEADER: &'static str =
        "setting,method,order,seed,stage,skill,episode,scene_seed,variation,success,actions,failure,slot,instruction\n";

    /// Every evaluated episode, one CSV row each (no header): after which stage (1-based), which
    /// skill and test episode, whether it succeeded, the actions taken, why it failed (an action
    /// the executor refused, or no success within the actions taken) and the SEP slot.
    pub fn episodes_csv(&self) -> String {
        let mut s = String::new();
        for (m, row) in self.evals.iter().enumerate() {
            for ev in row {
                for (e, o) in ev.episodes.iter().enumerate() {
                    let failure = match (&o.error, o.success) {
                        (_, true) => String::new(),
                        (Some(err), false) => csv_field(err),
                        (None, false) => format!("not done after {} action(s)", o.actions),
                    };
                    s.push_str(&format!(
                        "{},{},{},{},{},{},{e},{},{},{},{},{failure},{},{}\n",
                        self.setting,
                        self.method,
                        self.order.max(1),
                        self.seed,
                        m + 1,
                        ev.skill,
                        o.seed,
                        o.variation,
                        u8::from(o.success),
                        o.actions,
                        o.slot.map(|h| h.to_string()).unwrap_or_default(),
                        csv_field(&o.instruction)
                    ));
                }
            }
        }
        s
    }

    /// Write results.json, matrix.csv, metrics.md, episodes.csv and the two figures (PNG and SVG) into `dir`.
    pub fn write(&self, dir: &Path) -> Result<()> {
        crate::util::write_atomic(&dir.join("results.json"), &serde_json::to_vec_pretty(self)?)?;
        crate::util::write_atomic(&dir.join("matrix.csv"), self.matrix.to_csv().as_bytes())?;
        crate::util::write_atomic(&dir.join("metrics.md"), self.metrics_markdown().as_bytes())?;
        let episodes = format!("{}{}", Self::EPISODES_HEADER, self.episodes_csv());
        crate::util::write_atomic(&dir.join("episodes.csv"), episodes.as_bytes())?;
        self.write_figures(dir)
    }

    /// `matrix.png/.svg` (the success matrix, labelled) and `stages.png/.svg` (All and
    /// forgetting per stage, with axes and a legend).
    pub fn write_figures(&self, dir: &Path) -> Result<()> {
        use super::plots::{save, MatrixFigure, Series, StagesFigure};
        let name = format!("{} / {} / seed {}", setting_label(self), self.method, self.seed);
        save(&MatrixFigure { matrix: &self.matrix, title: format!("success (%) - {name}") }, &dir.join("matrix"))?;
        let one = |v: f64| v.is_finite().then_some(Estimate { mean: v, n: 1, half: None });
        let all = Series { label: "All".into(), points: self.metrics.all_per_stage.iter().map(|v| one(*v)).collect() };
        let forg = Series {
            label: "forgetting".into(),
            points: self.metrics.forgetting_per_stage.iter().map(|v| v.and_then(one)).collect(),
        };
        let fig = StagesFigure {
            title: name,
            panels: vec![("All and forgetting after each stage".into(), "percent".into(), vec![all, forg])],
        };
        save(&fig, &dir.join("stages"))
    }
}

/// The paper's compute table over runs: trainable parameters (the first stage's, then the mean of
/// the later stages'), storage (one checkpoint's weights, the replay memory's episodes) and
/// training time per 100 iterations, one row per run.
pub fn compute_table(runs: &[Results]) -> String {
    let mut md = String::from(
        "\nCompute per run:\n\n| method | setting | seed | trainable (first stage) | trainable (later stages, mean) | \
         total | checkpoint MB | memory MB | s / 100 it | training s | evaluation s |\n\
         |---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    let mut order: Vec<&Results> = runs.iter().collect();
    order.sort_by(|a, b| (&a.setting, &a.method, a.seed).cmp(&(&b.setting, &b.method, b.seed)));
    for r in order {
        let c = &r.compute;
        let later = &c.trainable_params.get(1..).unwrap_or_default();
        let later = if later.is_empty() {
            "-".to_string()
        } else {
            format!("{:.0}", later.iter().sum::<usize>() as f64 / later.len() as f64)
        };
        md.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.0} | {:.0} |\n",
            r.method,
            r.setting,
            r.seed,
            c.trainable_params.first().map(|n| n.to_string()).unwrap_or_else(|| "-".into()),
            later,
            c.total_params,
            c.checkpoint_bytes as f64 / 1e6,
            c.memory_bytes as f64 / 1e6,
            c.seconds_per_100_iterations,
            c.train_seconds,
            c.eval_seconds
        ));
    }
    md
}

/// Methods in the paper's table order (`strategy::METHODS`), a variant (`nbagent/opened`) beside
/// its method; others follow, by name.
fn method_rank(m: &str) -> (usize, String) {
    let order = crate::strategy::METHODS;
    let base = m.split('/').next().unwrap_or(m);
    (order.iter().position(|x| x.name == base).unwrap_or(order.len()), m.to_string())
}

/// A setting as the tables name it: `kitchen-5-1`, or `kitchen-5-1 order 2`.
fn setting_label(r: &Results) -> String {
    if r.order <= 1 {
        r.setting.clone()
    } else {
        format!("{} order {}", r.setting, r.order)
    }
}

/// The five paper metrics and the four transfer metrics of one run, by name.
fn metric_values(r: &Results) -> [(&'static str, Option<f64>); 9] {
    let m = &r.metrics;
    let t = r.matrix.transfer();
    [
        ("Base", Some(m.base)),
        ("Novel", m.novel),
        ("All", Some(m.all)),
        ("Avg", m.avg),
        ("For", m.forgetting),
        ("FWT", t.map(|t| t.fwt)),
        ("NBT", t.and_then(|t| t.nbt)),
        ("AUC", t.map(|t| t.auc)),
        ("BWT", t.and_then(|t| t.bwt)),
    ]
}

const PAPER_METRICS: std::ops::Range<usize> = 0..5;
const TRANSFER_METRICS: std::ops::Range<usize> = 5..9;

/// The runs of one method on one setting (and task order): its seeds.
pub(super) struct Group<'a> {
    pub(super) setting: String,
    pub(super) method: String,
    pub(super) runs: Vec<&'a Results>,
}

impl Group<'_> {
    /// Metric `k` over the seeds, with each seed's value for pairing.
    fn values(&self, k: usize) -> Vec<(u64, f64)> {
        self.runs.iter().filter_map(|r| metric_values(r)[k].1.map(|v| (r.seed, v))).collect()
    }

    fn estimate(&self, k: usize) -> Option<Estimate> {
        let v: Vec<f64> = self.values(k).into_iter().map(|x| x.1).collect();
        Estimate::of(&v)
    }
}

/// The figures of `nbagent report`, per setting (and task order): `<setting>-stages.png/.svg`
/// (All and forgetting after each stage, a line per method: the mean over its finished seeds and
/// the 95% t-interval as a band) and `<setting>-methods.png/.svg` (the paper's five metrics as
/// bars per method, with their intervals). Returns the files' stems.
pub fn report_figures(runs: &[Results], out: &Path) -> Result<Vec<std::path::PathBuf>> {
    use super::plots::{save, ComparisonFigure, Series, StagesFigure};
    let done: Vec<&Results> = runs.iter().filter(|r| r.finished()).collect();
    let gs = Groups::of(&done);
    let mut written = Vec::new();
    for s in &gs.settings {
        let groups: Vec<&Group> = gs.groups.iter().filter(|g| &g.setting == s).collect();
        let (all, forg): (Vec<Series>, Vec<Series>) = groups.iter().map(|g| g.stage_series()).unzip();
        let band = "band: 95% t-interval over seeds";
        let stages = StagesFigure {
            title: format!("{s}: after each stage ({band})"),
            panels: vec![
                ("All (success over skills learned so far)".into(), "success (%)".into(), all),
                ("forgetting".into(), "forgetting (%)".into(), forg),
            ],
        };
        let file = s.replace(' ', "-");
        let stem = out.join(format!("{file}-stages"));
        save(&stages, &stem)?;
        written.push(stem);
        let bars = ComparisonFigure {
            title: format!("{s}: mean over seeds, 95% t-interval"),
            methods: groups
                .iter()
                .map(|g| {
                    let label = format!("{} (n={})", g.method, g.runs.len());
                    (label, PAPER_METRICS.map(|k| (metric_values(g.runs[0])[k].0.to_string(), g.estimate(k))).collect())
                })
                .collect(),
        };
        let stem = out.join(format!("{file}-methods"));
        save(&bars, &stem)?;
        written.push(stem);
    }
    Ok(written)
}

/// The finished runs grouped by setting (and task order) and method, in the tables' order.
pub(super) struct Groups<'a> {
    pub(super) settings: Vec<String>,
    methods: Vec<String>,
    pub(super) groups: Vec<Group<'a>>,
}

impl<'a> Groups<'a> {
    fn of(done: &[&'a Results]) -> Groups<'a> {
        let mut settings: Vec<String> = done.iter().map(|r| setting_label(r)).collect();
        settings.sort();
        settings.dedup();
        let mut methods: Vec<String> = done.iter().map(|r| r.method.clone()).collect();
        methods.sort_by_key(|m| method_rank(m));
        methods.dedup();
        let mut groups = Vec::new();
        for s in &settings {
            for m in &methods {
                let mut rs: Vec<&Results> =
                    done.iter().copied().filter(|r| &setting_label(r) == s && &r.method == m).collect();
                rs.sort_by_key(|r| r.seed);
                if !rs.is_empty() {
                    groups.push(Group { setting: s.clone(), method: m.clone(), runs: rs });
                }
            }
        }
        Groups { settings, methods, groups }
    }

    fn find(&self, s: &str, m: &str) -> Option<&Group<'a>> {
        self.groups.iter().find(|g| g.setting == s && g.method == m)
    }

    /// A table of metrics `range` (indices into [`metric_values`]): a row per method, per setting
    /// a column per metric and one for the number of seeds.
    fn table(&self, md: &mut String, range: std::ops::Range<usize>, names: &[&str]) {
        md.push_str("| method |");
        for s in &self.settings {
            for (j, nm) in names.iter().enumerate() {
                md.push_str(&if j == 0 { format!(" {s} {nm} |") } else { format!(" {nm} |") });
            }
            md.push_str(" n |");
        }
        md.push_str("\n|---|");
        md.push_str(&"---|".repeat((names.len() + 1) * self.settings.len()));
        md.push('\n');
        for m in &self.methods {
            md.push_str(&format!("| {m} |"));
            for s in &self.settings {
                match self.find(s, m) {
                    Some(g) => {
                        for k in range.clone() {
                            md.push_str(&format!(" {} |", cell(g.estimate(k))));
                        }
                        md.push_str(&format!(" {} |", g.runs.len()));
                    }
                    None => md.push_str(&" - |".repeat(names.len() + 1)),
                }
            }
            md.push('\n');
        }
        if range == PAPER_METRICS {
            self.bound_rows(md, names.len());
        }
    }

    /// The joint runs (one stage) as upper bounds of the continual settings beside them, the
    /// paper's PerAct and GNFactor rows: per seed, the joint policy's success on the continual
    /// setting's base skills, its later skills and all of them (Base, Novel, All); Avg and For
    /// do not apply. A setting whose skills the joint run did not learn gets "-".
    fn bound_rows(&self, md: &mut String, columns: usize) {
        let is_joint = |g: &Group| g.runs.iter().all(|r| r.matrix.stage_of.iter().all(|&s| s == 0));
        for j in self.groups.iter().filter(|g| is_joint(g)) {
            let mut row = format!("| {} (bound: {}) |", j.method, j.setting);
            let mut any = false;
            for s in &self.settings {
                let cont = self.groups.iter().find(|g| &g.setting == s && !is_joint(g)).map(|g| g.runs[0]);
                let per_seed: Option<Vec<[f64; 3]>> =
                    cont.and_then(|c| j.runs.iter().map(|r| bound_values(r, c)).collect());
                match per_seed {
                    Some(v) if !v.is_empty() => {
                        any = true;
                        for k in 0..3 {
                            let e = Estimate::of(&v.iter().map(|x| x[k]).collect::<Vec<_>>());
                            // Base, Novel, All sit in the table's first, second and third columns
                            row.push_str(&format!(" {} |", cell(e)));
                        }
                        row.push_str(&" - |".repeat(columns.saturating_sub(3)));
                        row.push_str(&format!(" {} |", j.runs.len()));
                    }
                    _ => row.push_str(&" - |".repeat(columns + 1)),
                }
            }
            if any {
                md.push_str(&row);
                md.push('\n');
            }
        }
    }

    /// Each method's per-seed difference against `base` on the paper's five metrics.
    fn paired(&self, md: &mut String, base: &str) {
        md.push_str(&format!(
            "\nPaired difference against {base} (method minus {base}, per seed; the test episodes are the \
             same scenes for every method and seed): mean [95% interval]; * where the interval excludes 0.\n\n\
             | method | setting | Base | Novel | All | Avg | For | pairs |\n|---|---|---|---|---|---|---|---|\n"
        ));
        let mut any = false;
        for s in &self.settings {
            let Some(b) = self.find(s, base) else { continue };
            for m in self.methods.iter().filter(|m| *m != base) {
                let Some(g) = self.find(s, m) else { continue };
                any = true;
                md.push_str(&format!("| {m} | {s} |"));
                let mut pairs = 0;
                for k in PAPER_METRICS {
                    match paired(&g.values(k), &b.values(k)) {
                        Some(d) => {
                            pairs = pairs.max(d.n);
                            let star = if d.excludes_zero() { " *" } else { "" };
                            md.push_str(&format!(" {}{star} |", d.show_diff()));
                        }
                        None => md.push_str(" - |"),
                    }
                }
                md.push_str(&format!(" {pairs} |\n"));
            }
        }
        if !any {
            md.push_str(&format!("(no finished run of {base} to pair with)\n"));
        }
    }

    /// Per setting, each method's success on every skill after the last stage (mean over seeds).
    /// The training loss at the end of each stage, mean over seeds: PerAct's cross-entropy, and
    /// the method's own terms where it has them. Runs read without their log are left out.
    fn losses(&self, md: &mut String) {
        let with: Vec<&Group> =
            self.groups.iter().filter(|g| g.runs.iter().all(|r| !r.stage_losses.is_empty())).collect();
        if with.is_empty() {
            return;
        }
        md.push_str(
            "\nTraining loss at the end of each stage (the mean of its last tenth of logged iterations, mean over \
             seeds): PerAct's cross-entropy (translation + rotation + gripper + collision) over the whole batch, \
             memory samples included; `+ x` the method's own term, `+ ssr y` SSR's, both as weighted in the total.\n",
        );
        for s in &self.settings {
            let gs: Vec<&&Group> = with.iter().filter(|g| &g.setting == s).collect();
            let stages = gs.iter().flat_map(|g| g.runs.iter().map(|r| r.stage_losses.len())).max().unwrap_or(0);
            if gs.is_empty() || stages == 0 {
                continue;
            }
            md.push_str(&format!("\n{s}:\n\n| method | n |"));
            for m in 1..=stages {
                md.push_str(&format!(" stage {m} |"));
            }
            md.push_str(&format!("\n|---|---|{}\n", "---|".repeat(stages)));
            for g in gs {
                md.push_str(&format!("| {} | {} |", g.method, g.runs.len()));
                for m in 0..stages {
                    let at: Vec<&StageLoss> = g.runs.iter().filter_map(|r| r.stage_losses.get(m)).collect();
                    if at.len() < g.runs.len() {
                        md.push_str(" - |");
                        continue;
                    }
                    let mean = |f: fn(&StageLoss) -> f64| at.iter().map(|l| f(l)).sum::<f64>() / at.len() as f64;
                    let (b, x, r) = (mean(|l| l.behaviour), mean(|l| l.extra), mean(|l| l.ssr));
                    let mut c = format!(" {b:.3}");
                    if x != 0.0 {
                        c.push_str(&format!(" + {x:.3}"));
                    }
                    if r != 0.0 {
                        c.push_str(&format!(" + ssr {r:.3}"));
                    }
                    md.push_str(&c);
                    md.push_str(" |");
                }
                md.push('\n');
            }
        }
    }

    /// The paper's per-setting tables (its Tables II-V): per method, each skill's success after
    /// the last stage (mean over seeds), then Base, Novel and All over them; for a continual
    /// setting, the joint runs of its suite first as bound rows (their final success on the
    /// same skills), and the last column NBAgent's All minus the row's (the paper's "Imp."),
    /// where an `nbagent` run is among them.
    fn per_skill(&self, md: &mut String) {
        md.push_str("\nPer skill, after the last stage (success %, mean over seeds; the paper's Tables II-V):\n\n");
        let is_joint = |g: &Group| g.runs.iter().all(|r| r.matrix.stage_of.iter().all(|&s| s == 0));
        let final_of = |g: &Group, sk: &str| -> Option<f64> {
            let v: Vec<f64> = g
                .runs
                .iter()
                .filter_map(|r| {
                    let j = r.matrix.skills.iter().position(|x| x == sk)?;
                    r.matrix.rows.last().and_then(|row| row.get(j).copied())
                })
                .collect();
            (v.len() == g.runs.len() && !v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        };
        for s in &self.settings {
            let rs: Vec<&Group> = self.groups.iter().filter(|g| &g.setting == s).collect();
            let Some(first) = rs.first().map(|g| g.runs[0]) else { continue };
            let (skills, stage_of) = (&first.matrix.skills, &first.matrix.stage_of);
            let continual = stage_of.iter().any(|&m| m > 0);
            // rows: (label, group)
            let mut rows: Vec<(String, &Group)> = Vec::new();
            if continual {
                for j in self.groups.iter().filter(|g| &g.setting != s && is_joint(g)) {
                    if skills.iter().all(|sk| final_of(j, sk).is_some()) {
                        rows.push((format!("{} (bound: {})", j.method, j.setting), j));
                    }
                }
            }
            rows.extend(rs.iter().map(|g| (g.method.clone(), *g)));
            let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
            let summary = |g: &Group| -> [Option<f64>; 3] {
                let per: Vec<(f64, usize)> =
                    skills.iter().zip(stage_of).filter_map(|(sk, &m)| final_of(g, sk).map(|v| (v, m))).collect();
                let pick =
                    |f: &dyn Fn(usize) -> bool| per.iter().filter(|(_, m)| f(*m)).map(|(v, _)| *v).collect::<Vec<_>>();
                [mean(&pick(&|m| m == 0)), mean(&pick(&|m| m > 0)), mean(&pick(&|_| true))]
            };
            let nb = rs.iter().find(|g| g.method == "nbagent").and_then(|g| summary(g)[2]);
            md.push_str(&format!("{s}:\n\n| method | n |"));
            for sk in skills {
                md.push_str(&format!(" {sk} |"));
            }
            md.push_str(" Base | Novel | All |");
            if nb.is_some() {
                md.push_str(" NBAgent's All minus this |");
            }
            md.push_str("\n|---|---|");
            md.push_str(&"---|".repeat(skills.len() + 3 + nb.is_some() as usize));
            md.push('\n');
            let f = |v: Option<f64>| v.map(|v| format!("{:.1}", round1(v))).unwrap_or_else(|| "-".into());
            for (label, g) in rows {
                md.push_str(&format!("| {label} | {} |", g.runs.len()));
                for sk in skills {
                    md.push_str(&format!(" {} |", f(final_of(g, sk))));
                }
                let [b, n, a] = summary(g);
                let (b, n) = if continual { (b, n) } else { (None, None) };
                md.push_str(&format!(" {} | {} | {} |", f(b), f(n), f(a)));
                if let Some(nb) = nb {
                    let d = match (g.method.as_str(), a) {
                        ("nbagent", _) if !label.contains("bound") => "-".to_string(),
                        (_, Some(a)) => format!("{:+.1}", round1(nb - a)),
                        _ => "-".into(),
                    };
                    md.push_str(&format!(" {d} |"));
                }
                md.push('\n');
            }
            md.push('\n');
        }
    }
}

/// A joint run's final success averaged over continual run `cont`'s base skills (learned in its
/// first stage), its later skills and all of them; `None` when the joint run lacks one of them.
fn bound_values(joint: &Results, cont: &Results) -> Option<[f64; 3]> {
    let last = joint.matrix.rows.last()?;
    let (mut base, mut novel) = (Vec::new(), Vec::new());
    for (sk, &st) in cont.matrix.skills.iter().zip(&cont.matrix.stage_of) {
        let i = joint.matrix.skills.iter().position(|s| s == sk)?;
        if st == 0 {
            base.push(last[i]);
        } else {
            novel.push(last[i]);
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let all: Vec<f64> = base.iter().chain(&novel).copied().collect();
    if all.is_empty() || novel.is_empty() {
        return None;
    }
    Some([mean(&base), mean(&novel), mean(&all)])
}

fn cell(e: Option<Estimate>) -> String {
    e.map(|e| e.show()).unwrap_or_else(|| "-".into())
}

/// The unfinished runs, listed with the stages they have.
fn unfinished_list(unfinished: &[&Results]) -> String {
    if unfinished.is_empty() {
        return String::new();
    }
    let mut md = String::from(
        "\nUnfinished runs (left out of the tables; their metrics are those of their last finished stage):\n\n",
    );
    for r in unfinished {
        md.push_str(&format!(
            "- {} / {} seed {}: {} of {} stages, All {:.1}\n",
            setting_label(r),
            r.method,
            r.seed,
            r.matrix.rows.len(),
            r.stages_total,
            r.metrics.all
        ));
    }
    md
}

/// One CSV row per run: every metric, finished or not, and who computed it.
fn runs_csv(runs: &[Results]) -> String {
    let mut csv = String::from(
        "method,setting,order,seed,finished,base,novel,all,avg,for,fwt,nbt,auc,bwt,commit,cpu,simd,threads\n",
    );
    let opt = |x: Option<f64>| x.map(|v| format!("{v:.2}")).unwrap_or_default();
    for r in runs {
        let v = metric_values(r);
        let p = r.provenance.first();
        csv.push_str(&format!(
            "{},{},{},{},{},{},{},{},{}\n",
            r.method,
            r.setting,
            r.order.max(1),
            r.seed,
            r.finished(),
            v.iter().map(|(_, x)| opt(*x)).collect::<Vec<_>>().join(","),
            p.map(|p| p.commit.clone()).unwrap_or_default(),
            p.map(|p| csv_field(&p.cpu)).unwrap_or_default(),
            p.map(|p| format!("{},{}", p.simd, p.threads)).unwrap_or_else(|| ",".into()),
        ));
    }
    csv
}

/// The comparison over runs, as `nbagent report` prints it: per method and setting the mean
/// and 95% t-interval over seeds of Base / Novel / All / Avg / For (the paper's metrics) and of
/// FWT / NBT / AUC / BWT, the paired difference against `against` (e.g. "er") where given, which
/// commit, CPU and SIMD level computed the runs, the compute table, All and forgetting after each
/// stage, the stage losses and the per-skill means. Unfinished runs are listed and left out of
/// the means. Returns the markdown and a CSV of one row per run.
pub fn comparison(runs: &[Results], against: Option<&str>) -> (String, String) {
    let (done, unfinished): (Vec<&Results>, Vec<&Results>) = runs.iter().partition(|r| r.finished());
    let gs = Groups::of(&done);
    let mut md = String::from(
        "Mean ± half-width of the 95% interval over seeds (Student's t with n-1 degrees of freedom; \
         one seed: the mean alone); n = seeds.\n\n",
    );
    if done.is_empty() {
        md.push_str("No finished run.\n");
    } else {
        let names = |range: std::ops::Range<usize>| range.map(|k| metric_values(done[0])[k].0).collect::<Vec<_>>();
        gs.table(&mut md, PAPER_METRICS, &names(PAPER_METRICS));
        md.push_str(
            "\nTransfer (LIBERO's FWT, NBT, AUC and GEM's BWT over the same matrices; per skill, \
             see `eval::metrics::Transfer`):\n\n",
        );
        gs.table(&mut md, TRANSFER_METRICS, &names(TRANSFER_METRICS));
    }
    if let Some(base) = against {
        gs.paired(&mut md, base);
    }
    md.push_str(&unfinished_list(&unfinished));
    md.push_str(&provenance_note(runs));
    let done_owned: Vec<Results> = done.iter().map(|r| (*r).clone()).collect();
    md.push_str(&compute_table(&done_owned));
    gs.curves(&mut md);
    gs.losses(&mut md);
    gs.per_skill(&mut md);
    (md, runs_csv(runs))
}

/// Which commit, CPU, SIMD level and thread count computed the runs: one line when all agree,
/// each run's otherwise (other kernels give other bits for the same seed).
fn provenance_note(runs: &[Results]) -> String {
    let desc = |r: &Results| {
        let mut d = if r.provenance.is_empty() {
            "not recorded".to_string()
        } else {
            r.provenance.iter().map(|p| p.describe()).collect::<Vec<_>>().join(", then ")
        };
        if let Some(f) = &r.first_stage_from {
            d.push_str(&format!(
                " (its first stage taken from {}, {}, after {} iterations of the same bits)",
                f.from.display(),
                f.method,
                f.verified_iterations
            ));
        }
        d
    };
    let mut all: Vec<String> = runs.iter().map(desc).collect();
    all.sort();
    all.dedup();
    match all.len() {
        0 => String::new(),
        1 => format!("\nEvery run: {}.\n", all[0]),
        _ => {
            let mut s =
                String::from("\nThe runs differ in where they were computed (commit on CPU (SIMD, threads)):\n\n");
            for r in runs {
                s.push_str(&format!("- {} / {} seed {}: {}\n", setting_label(r), r.method, r.seed, desc(r)));
            }
            s
        }
    }
}

/// A CSV field, quoted when it holds a comma, a quote or a line break.
pub fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

#[cfg(test)]
#[path = "report_tests.rs"]
pub(crate) mod tests;
