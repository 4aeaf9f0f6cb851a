//! Episode-paired comparison of two sets of runs (`nbagent compare`).
//!
//! Test episode `e` of a skill is the same scene for every method, seed and setting of a suite
//! (`eval::rollout`), so the last stage's evaluations of two runs of the same seed can be paired
//! episode by episode, even across settings (a lever's setting against the shipped one). Per pair
//! of runs: the episodes both succeed, the ones only A or only B succeeds, and the exact two-sided
//! sign test on those discordant episodes (McNemar's exact test): under "A and B succeed equally
//! often", each discordant episode is B's with probability 1/2. Over seeds: the pooled counts and
//! their sign test, and Student's t-interval of the per-seed differences in All (`eval::stats`).
//! The sign test reads the test episodes as the sample (it says whether these two trained
//! policies differ on these scenes); the t-interval reads the seeds as the sample (whether the
//! training recipes differ), and with few seeds it is the wider of the two.

use super::report::Results;
use super::stats::Estimate;
use anyhow::{bail, Result};

/// Outcomes of paired episodes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counts {
    pub both: usize,
    pub only_a: usize,
    pub only_b: usize,
    pub neither: usize,
}

impl Counts {
    fn add(&mut self, a: bool, b: bool) {
        match (a, b) {
            (true, true) => self.both += 1,
            (true, false) => self.only_a += 1,
            (false, true) => self.only_b += 1,
            (false, false) => self.neither += 1,
        }
    }

    fn plus(self, o: Counts) -> Counts {
        Counts {
            both: self.both + o.both,
            only_a: self.only_a + o.only_a,
            only_b: self.only_b + o.only_b,
            neither: self.neither + o.neither,
        }
    }

    pub fn episodes(&self) -> usize {
        self.both + self.only_a + self.only_b + self.neither
    }

    /// The exact two-sided sign test on the discordant episodes.
    pub fn p(&self) -> f64 {
        sign_test_p(self.only_b, self.only_a + self.only_b)
    }
}

/// Two-sided exact binomial test of `k` of `n` at probability 1/2: `min(1, 2 P(X <= min(k, n - k)))`
/// (1 when `n` is 0). The binomial coefficients are accumulated in logarithms, so `n` may be large.
pub fn sign_test_p(k: usize, n: usize) -> f64 {
    assert!(k <= n, "sign test of {k} of {n}");
    if n == 0 {
        return 1.0;
    }
    let m = k.min(n - k);
    let ln_half_n = n as f64 * 0.5f64.ln();
    let (mut ln_c, mut tail) = (0.0f64, 0.0f64);
    for i in 0..=m {
        if i > 0 {
            ln_c += ((n - i + 1) as f64).ln() - (i as f64).ln();
        }
        tail += (ln_c + ln_half_n).exp();
    }
    (2.0 * tail).min(1.0)
}

/// One pair of runs (the same seed and task order).
#[derive(Debug, Clone, PartialEq)]
pub struct RunPair {
    pub seed: u64,
    pub order: usize,
    /// Success % over the paired skills (their mean, as the paper's All).
    pub a_all: f64,
    pub b_all: f64,
    pub counts: Counts,
}

/// One skill over every pair.
#[derive(Debug, Clone, PartialEq)]
pub struct SkillRow {
    pub skill: String,
    /// Success %, the mean over the pairs.
    pub a: f64,
    pub b: f64,
    pub counts: Counts,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Comparison {
    pub a_label: String,
    pub b_label: String,
    /// The skills both sides evaluated at their last stage, in A's order.
    pub skills: Vec<String>,
    pub pairs: Vec<RunPair>,
    pub per_skill: Vec<SkillRow>,
    /// Runs left out, with the reason (unfinished, or no run of the same seed on the other side).
    pub left_out: Vec<String>,
}

fn label(runs: &[&Results]) -> String {
    let mut l: Vec<String> = runs.iter().map(|r| format!("{} / {}", r.setting, r.method)).collect();
    l.sort();
    l.dedup();
    l.join(", ")
}

fn describe(r: &Results) -> String {
    format!("{} / {} seed {} order {}", r.setting, r.method, r.seed, r.order)
}

/// The evaluations after a finished run's last stage.
fn last_stage(r: &Results) -> &[super::SkillEval] {
    r.evals.last().map_or(&[], |e| e.as_slice())
}

/// One skill's evaluation after a finished run's last stage.
fn skill_eval<'r>(r: &'r Results, skill: &str) -> Result<&'r super::SkillEval> {
    last_stage(r)
        .iter()
        .find(|s| s.skill == skill)
        .ok_or_else(|| anyhow::anyhow!("{} has no last-stage evaluation of {skill} (the first pair has)", describe(r)))
}

/// A side's finished runs, at most one a seed and task order; the unfinished go to `left_out`.
fn finished<'r>(side: &str, runs: &'r [Results], left_out: &mut Vec<String>) -> Result<Vec<&'r Results>> {
    let mut kept: Vec<&Results> = Vec::new();
    for r in runs {
        if !r.finished() || r.evals.is_empty() {
            left_out.push(format!("{} ({side}): unfinished", describe(r)));
        } else if let Some(o) = kept.iter().find(|o| o.seed == r.seed && o.order == r.order) {
            bail!(
                "{side} holds two runs of seed {} and task order {} ({} and {}): give one run per seed a side",
                r.seed,
                r.order,
                describe(o),
                describe(r)
            );
        } else {
            kept.push(r);
        }
    }
    Ok(kept)
}

/// Pairs the finished runs of `a` and `b` by seed and task order and compares their last stage's
/// test episodes on the skills both evaluated. Errors (exit code 2 at the command) when a side
/// holds two runs of one seed and order, when no pair or no common skill is found, or when two
/// paired episodes are not the same scene.
pub fn compare(a: &[Results], b: &[Results]) -> Result<Comparison> {
    let mut left_out = Vec::new();
    let (fa, fb) = (finished("A", a, &mut left_out)?, finished("B", b, &mut left_out)?);
    let mut matched = Vec::new();
    for r in &fa {
        match fb.iter().find(|o| o.seed == r.seed && o.order == r.order) {
            Some(o) => matched.push((*r, *o)),
            None => left_out.push(format!("{} (A): no run of that seed and order in B", describe(r))),
        }
    }
    for o in &fb {
        if !fa.iter().any(|r| r.seed == o.seed && r.order == o.order) {
            left_out.push(format!("{} (B): no run of that seed and order in A", describe(o)));
        }
    }
    if matched.is_empty() {
        bail!("no pair of finished runs with the same seed and task order in --runs and --with");
    }
    let skills: Vec<String> = {
        let (ea, eb) = (last_stage(matched[0].0), last_stage(matched[0].1));
        ea.iter().filter(|s| eb.iter().any(|t| t.skill == s.skill)).map(|s| s.skill.clone()).collect()
    };
    if skills.is_empty() {
        bail!(
            "{} and {} evaluated no skill in common at their last stage",
            describe(matched[0].0),
            describe(matched[0].1)
        );
    }
    let mut per_skill: Vec<SkillRow> =
        skills.iter().map(|s| SkillRow { skill: s.clone(), a: 0.0, b: 0.0, counts: Counts::default() }).collect();
    let mut pairs = Vec::new();
    for (ra, rb) in &matched {
        let mut counts = Counts::default();
        let (mut sum_a, mut sum_b) = (0.0, 0.0);
        for (k, skill) in skills.iter().enumerate() {
            let (sa, sb) = (skill_eval(ra, skill)?, skill_eval(rb, skill)?);
            if sa.episodes.len() != sb.episodes.len() || sa.episodes.is_empty() {
                bail!(
                    "{skill}: {} has {} test episodes and {} has {}: pair runs evaluated on the same episodes",
                    describe(ra),
                    sa.episodes.len(),
                    describe(rb),
                    sb.episodes.len()
                );
            }
            let mut c = Counts::default();
            for (e, (x, y)) in sa.episodes.iter().zip(&sb.episodes).enumerate() {
                if (x.seed, x.variation) != (y.seed, y.variation) {
                    bail!(
                        "{skill} episode {e}: scene {} variation {} in {} but scene {} variation {} in {}",
                        x.seed,
                        x.variation,
                        describe(ra),
                        y.seed,
                        y.variation,
                        describe(rb)
                    );
                }
                c.add(x.success, y.success);
            }
            let n = c.episodes() as f64;
            let (pa, pb) = (100.0 * (c.both + c.only_a) as f64 / n, 100.0 * (c.both + c.only_b) as f64 / n);
            sum_a += pa;
            sum_b += pb;
            per_skill[k].a += pa / matched.len() as f64;
            per_skill[k].b += pb / matched.len() as f64;
            per_skill[k].counts = per_skill[k].counts.plus(c);
            counts = counts.plus(c);
        }
        let n = skills.len() as f64;
        pairs.push(RunPair { seed: ra.seed, order: ra.order, a_all: sum_a / n, b_all: sum_b / n, counts });
    }
    let (la, lb): (Vec<&Results>, Vec<&Results>) = matched.iter().copied().unzip();
    Ok(Comparison { a_label: label(&la), b_label: label(&lb), skills, pairs, per_skill, left_out })
}

fn p_cell(p: f64) -> String {
    if p < 0.001 {
        "< 0.001".into()
    } else {
        format!("{p:.3}")
    }
}

fn counts_cells(c: &Counts) -> String {
    format!("{} | {} | {} | {} | {}", c.both, c.only_a, c.only_b, c.neither, p_cell(c.p()))
}

impl Comparison {
    /// The markdown `nbagent compare` prints.
    pub fn markdown(&self) -> String {
        let mut md = format!(
            "A: {}. B: {}. Paired by seed and task order: the last stage's test episodes of {} skill(s) both \
             evaluated, the same scenes on both sides (checked).\n\n",
            self.a_label,
            self.b_label,
            self.skills.len()
        );
        md.push_str(
            "| seed | A All | B All | B - A | both succeed | only A | only B | neither | p |\n|---|---|---|---|---|---|---|---|---|\n",
        );
        for p in &self.pairs {
            let seed = if p.order > 1 { format!("{} (order {})", p.seed, p.order) } else { p.seed.to_string() };
            md.push_str(&format!(
                "| {seed} | {:.1} | {:.1} | {:+.1} | {} |\n",
                p.a_all,
                p.b_all,
                p.b_all - p.a_all,
                counts_cells(&p.counts)
            ));
        }
        if self.pairs.len() > 1 {
            let est = |f: &dyn Fn(&RunPair) -> f64| Estimate::of(&self.pairs.iter().map(f).collect::<Vec<_>>());
            let show = |e: Option<Estimate>| e.map(|e| e.show()).unwrap_or_else(|| "-".into());
            let diff = est(&|p| p.b_all - p.a_all).map(|e| e.show_diff()).unwrap_or_else(|| "-".into());
            let pooled = self.pairs.iter().fold(Counts::default(), |c, p| c.plus(p.counts));
            md.push_str(&format!(
                "| all {} pairs | {} | {} | {diff} | {} |\n",
                self.pairs.len(),
                show(est(&|p| p.a_all)),
                show(est(&|p| p.b_all)),
                counts_cells(&pooled)
            ));
        }
        md.push_str(
            "\np: the exact two-sided sign test (McNemar's) on the episodes only one side succeeds; the last \
             row pools the pairs' episodes, and its B - A interval is Student's t over the pairs' differences \
             (the seeds as the sample).\n\nPer skill (success %, the mean over the pairs; episodes pooled):\n\n\
             | skill | A | B | B - A | both succeed | only A | only B | neither | p |\n|---|---|---|---|---|---|---|---|---|\n",
        );
        for s in &self.per_skill {
            md.push_str(&format!(
                "| {} | {:.1} | {:.1} | {:+.1} | {} |\n",
                s.skill,
                s.a,
                s.b,
                s.b - s.a,
                counts_cells(&s.counts)
            ));
        }
        if !self.left_out.is_empty() {
            md.push_str("\nLeft out:\n\n");
            for l in &self.left_out {
                md.push_str(&format!("- {l}\n"));
            }
        }
        md
    }
}

#[cfg(test)]
#[path = "paired_tests.rs"]
mod tests;
