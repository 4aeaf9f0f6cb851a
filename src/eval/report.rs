//! Per-run results (`results.json`, `matrix.csv`, `metrics.md`, `matrix.png`, `stages.png`) and
//! the cross-run comparison table of `nbagent report`.

use super::metrics::{round1, Matrix, Metrics};
use super::SkillEval;
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const RESULTS_FORMAT: &str = "nbagent-results-1";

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
    pub matrix: Matrix,
    pub metrics: Metrics,
    /// Evaluations after every stage (the episodes' outcomes included).
    pub evals: Vec<Vec<SkillEval>>,
    pub compute: Compute,
    /// Routing: share of evaluated episodes of each skill whose instruction went to a slot opened
    /// for that skill (SEP only).
    #[serde(default)]
    pub routing_accuracy: Option<f64>,
}

impl Results {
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

    /// Write results.json, matrix.csv, metrics.md and the two plots into `dir`.
    pub fn write(&self, dir: &Path) -> Result<()> {
        crate::util::write_atomic(&dir.join("results.json"), &serde_json::to_vec_pretty(self)?)?;
        crate::util::write_atomic(&dir.join("matrix.csv"), self.matrix.to_csv().as_bytes())?;
        crate::util::write_atomic(&dir.join("metrics.md"), self.metrics_markdown().as_bytes())?;
        heat_map(&self.matrix, &dir.join("matrix.png"))?;
        stage_plot(&self.metrics, &dir.join("stages.png"))?;
        Ok(())
    }
}

/// The success matrix as a heat map: one cell per (stage, skill), black where not evaluated,
/// a white frame on the diagonal cells (the stage that learned the skill).
pub fn heat_map(m: &Matrix, path: &Path) -> Result<()> {
    let (cw, ch) = (24usize, 24usize);
    let (w, h) = (m.skills.len() * cw, m.stages() * ch);
    let mut img = vec![0u8; w * h * 3];
    for (r, row) in m.rows.iter().enumerate() {
        for (c, v) in row.iter().enumerate() {
            let col = if v.is_finite() { crate::viz::colormap((*v / 100.0) as f32) } else { [0, 0, 0] };
            for y in 0..ch {
                for x in 0..cw {
                    let edge = x == 0 || y == 0 || x == cw - 1 || y == ch - 1;
                    let px = if edge && m.stage_of[c] == r { [255, 255, 255] } else { col };
                    let i = ((r * ch + y) * w + c * cw + x) * 3;
                    img[i..i + 3].copy_from_slice(&px);
                }
            }
        }
    }
    crate::viz::write_png(path, w, h, &img)?;
    Ok(())
}

/// All (blue) and forgetting (red) per stage, 0-100 on the y axis.
pub fn stage_plot(x: &Metrics, path: &Path) -> Result<()> {
    let (w, h, pad) = (320usize, 200usize, 16usize);
    let mut img = vec![255u8; w * h * 3];
    let mut put = |px: usize, py: usize, c: [u8; 3]| {
        if px < w && py < h {
            let i = (py * w + px) * 3;
            img[i..i + 3].copy_from_slice(&c);
        }
    };
    for px in pad..w - pad {
        put(px, h - pad, [0, 0, 0]);
    }
    for py in pad..h - pad {
        put(pad, py, [0, 0, 0]);
    }
    let n = x.all_per_stage.len();
    let xs = |m: usize| pad + if n > 1 { m * (w - 2 * pad) / (n - 1) } else { (w - 2 * pad) / 2 };
    let ys = |v: f64| h - pad - ((v.clamp(0.0, 100.0) / 100.0) * (h - 2 * pad) as f64) as usize;
    let series: [(Vec<Option<f64>>, [u8; 3]); 2] = [
        (x.all_per_stage.iter().map(|v| v.is_finite().then_some(*v)).collect(), [30, 90, 200]),
        (x.forgetting_per_stage.clone(), [200, 40, 40]),
    ];
    for (vals, c) in series {
        let pts: Vec<(usize, usize)> = vals.iter().enumerate().filter_map(|(m, v)| v.map(|v| (xs(m), ys(v)))).collect();
        for p in &pts {
            for dx in 0..5 {
                for dy in 0..5 {
                    put(p.0 + dx - 2, p.1 + dy - 2, c);
                }
            }
        }
        for win in pts.windows(2) {
            let (a, b) = (win[0], win[1]);
            let steps = a.0.abs_diff(b.0).max(a.1.abs_diff(b.1)).max(1);
            for s in 0..=steps {
                let t = s as f64 / steps as f64;
                put(
                    (a.0 as f64 + t * (b.0 as f64 - a.0 as f64)) as usize,
                    (a.1 as f64 + t * (b.1 as f64 - a.1 as f64)) as usize,
                    c,
                );
            }
        }
    }
    crate::viz::write_png(path, w, h, &img)?;
    Ok(())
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

/// The paper's comparison table over runs: one row per method, one column group per setting
/// (Base / Novel / All / Avg / For), and the per-skill table of each run's last stage.
pub fn comparison(runs: &[Results]) -> (String, String) {
    let mut settings: Vec<String> = runs.iter().map(|r| r.setting.clone()).collect();
    settings.sort();
    settings.dedup();
    let mut methods: Vec<String> = runs.iter().map(|r| r.method.clone()).collect();
    methods.sort();
    methods.dedup();
    let f = |x: Option<f64>| x.map(|v| format!("{:.1}", round1(v))).unwrap_or_else(|| "-".into());
    let mut md = String::from("| method |");
    let mut csv = String::from("method,setting,seed,base,novel,all,avg,for\n");
    for s in &settings {
        md.push_str(&format!(" {s} Base | Novel | All | Avg | For |"));
    }
    md.push_str("\n|---|");
    md.push_str(&"---|".repeat(5 * settings.len()));
    md.push('\n');
    for m in &methods {
        md.push_str(&format!("| {m} |"));
        for s in &settings {
            match runs.iter().find(|r| &r.method == m && &r.setting == s) {
                Some(r) => {
                    let x = &r.metrics;
                    md.push_str(&format!(
                        " {:.1} | {} | {:.1} | {} | {} |",
                        round1(x.base),
                        f(x.novel),
                        round1(x.all),
                        f(x.avg),
                        f(x.forgetting)
                    ));
                }
                None => md.push_str(&" - |".repeat(5)),
            }
        }
        md.push('\n');
    }
    for r in runs {
        let x = &r.metrics;
        csv.push_str(&format!(
            "{},{},{},{:.2},{},{:.2},{},{}\n",
            r.method,
            r.setting,
            r.seed,
            x.base,
            x.novel.map(|v| format!("{v:.2}")).unwrap_or_default(),
            x.all,
            x.avg.map(|v| format!("{v:.2}")).unwrap_or_default(),
            x.forgetting.map(|v| format!("{v:.2}")).unwrap_or_default()
        ));
    }
    md.push_str(&compute_table(runs));
    md.push_str("\nPer skill, after the last stage (success %):\n\n");
    for s in &settings {
        let rs: Vec<&Results> = runs.iter().filter(|r| &r.setting == s).collect();
        let Some(first) = rs.first() else { continue };
        md.push_str(&format!("{s}:\n\n| method |"));
        for sk in &first.matrix.skills {
            md.push_str(&format!(" {sk} |"));
        }
        md.push_str("\n|---|");
        md.push_str(&"---|".repeat(first.matrix.skills.len()));
        md.push('\n');
        for r in rs {
            md.push_str(&format!("| {} |", r.method));
            let last = r.matrix.rows.last().cloned().unwrap_or_default();
            for v in last {
                md.push_str(&format!(" {v:.1} |"));
            }
            md.push('\n');
        }
        md.push('\n');
    }
    (md, csv)
}
