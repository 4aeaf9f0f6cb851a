//! The paper's metrics ("Evaluation Metric") over the success matrix `I[m][i]` (stage m, skill i,
//! percent):
//! - Base / Novel / All: mean success after the last stage over the skills of the first stage,
//!   of the later stages, and of all of them;
//! - Avg `G = 1/M sum_m All_m`, with `All_m` the mean over the skills learned by stage m;
//! - For `F = mean_i max_{m < M} (I[m][i] - I[M][i])`, over the skills learned before the last
//!   stage, the max taken over the stages from the one that learned skill i to the one before
//!   last (Chaudhry et al.'s forgetting, which the paper's formula is).

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Stage x skill success (percent); `stage_of[i]` is the stage that learns skill i.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Matrix {
    pub skills: Vec<String>,
    pub stage_of: Vec<usize>,
    /// `rows[m][i]`; NaN where skill i was not evaluated after stage m.
    pub rows: Vec<Vec<f64>>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub base: f64,
    pub novel: Option<f64>,
    pub all: f64,
    /// Needs every stage's row.
    pub avg: Option<f64>,
    pub forgetting: Option<f64>,
    /// `All_m` and the forgetting after each stage (F computed as if stage m were the last).
    pub all_per_stage: Vec<f64>,
    pub forgetting_per_stage: Vec<Option<f64>>,
}

/// Transfer metrics of the same matrix, per skill (skill i learned in stage k_i, M the last
/// stage; LIBERO's definitions, with one evaluation at each stage's end and skills in place of
/// LIBERO's one-task stages):
/// - FWT = mean_i I[k_i][i], the success right after learning;
/// - NBT = mean_i mean_{t > k_i} (I[k_i][i] - I[t][i]) over skills learned before the last stage
///   (LIBERO's negative backward transfer: higher is more forgetting);
/// - AUC = mean_i (I[k_i][i] + sum_{t > k_i} I[t][i]) / (M - k_i + 1);
/// - BWT = mean_i (I[M][i] - I[k_i][i]) over skills learned before the last stage (GEM's backward
///   transfer: negative is forgetting).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Transfer {
    pub fwt: f64,
    pub nbt: Option<f64>,
    pub auc: f64,
    pub bwt: Option<f64>,
}

fn mean(v: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

impl Matrix {
    pub fn stages(&self) -> usize {
        self.rows.len()
    }

    fn check(&self) -> Result<()> {
        if self.rows.is_empty() || self.skills.is_empty() {
            bail!("an empty success matrix");
        }
        for (m, r) in self.rows.iter().enumerate() {
            if r.len() != self.skills.len() {
                bail!("row {m} has {} values for {} skills", r.len(), self.skills.len());
            }
        }
        if self.stage_of.len() != self.skills.len() {
            bail!("stage_of has {} entries for {} skills", self.stage_of.len(), self.skills.len());
        }
        Ok(())
    }

    /// All_m and F as if `last` were the final stage.
    fn forgetting_at(&self, last: usize) -> Option<f64> {
        mean((0..self.skills.len()).filter(|&i| self.stage_of[i] < last).filter_map(|i| {
            let fin = self.rows[last][i];
            (self.stage_of[i]..last).map(|m| self.rows[m][i] - fin).filter(|d| d.is_finite()).reduce(f64::max)
        }))
    }

    fn all_at(&self, m: usize) -> f64 {
        mean((0..self.skills.len()).filter(|&i| self.stage_of[i] <= m).map(|i| self.rows[m][i])).unwrap_or(f64::NAN)
    }

    /// The matrix as it stands after stage `m`: rows `0..=m` and the skills learned by then (the
    /// metrics of an unfinished run are this matrix's).
    pub fn learned_by(&self, m: usize) -> Matrix {
        let keep: Vec<usize> = (0..self.skills.len()).filter(|&i| self.stage_of[i] <= m).collect();
        Matrix {
            skills: keep.iter().map(|&i| self.skills[i].clone()).collect(),
            stage_of: keep.iter().map(|&i| self.stage_of[i]).collect(),
            rows: self.rows.iter().take(m + 1).map(|r| keep.iter().map(|&i| r[i]).collect()).collect(),
        }
    }

    /// FWT, NBT, AUC and BWT (see [`Transfer`]); `None` unless every stage's row holds every
    /// skill learned by then.
    pub fn transfer(&self) -> Option<Transfer> {
        self.check().ok()?;
        let last = self.stages() - 1;
        if self.stage_of.iter().any(|&k| k > last) {
            return None;
        }
        let at = |m: usize, i: usize| Some(self.rows[m][i]).filter(|v| v.is_finite());
        let n = self.skills.len();
        let mut fwt = Vec::with_capacity(n);
        let (mut nbt, mut auc, mut bwt) = (Vec::new(), Vec::new(), Vec::new());
        for i in 0..n {
            let k = self.stage_of[i];
            let first = at(k, i)?;
            let later: Vec<f64> = (k + 1..=last).map(|m| at(m, i)).collect::<Option<_>>()?;
            fwt.push(first);
            auc.push((first + later.iter().sum::<f64>()) / (later.len() + 1) as f64);
            if let Some(&fin) = later.last() {
                nbt.push(later.iter().map(|x| first - x).sum::<f64>() / later.len() as f64);
                bwt.push(fin - first);
            }
        }
        Some(Transfer {
            fwt: mean(fwt.into_iter())?,
            nbt: mean(nbt.into_iter()),
            auc: mean(auc.into_iter())?,
            bwt: mean(bwt.into_iter()),
        })
    }

    pub fn metrics(&self) -> Result<Metrics> {
        self.check()?;
        let last = self.stages() - 1;
        let fin = &self.rows[last];
        let base = mean((0..fin.len()).filter(|&i| self.stage_of[i] == 0).map(|i| fin[i]))
            .context("no skill is learned in the first stage")?;
        let novel = mean((0..fin.len()).filter(|&i| self.stage_of[i] > 0).map(|i| fin[i]));
        let all = mean(fin.iter().copied()).unwrap_or(f64::NAN);
        if !fin.iter().all(|x| x.is_finite()) {
            bail!("the last row of the matrix must hold every skill's success");
        }
        // a matrix with fewer rows than stages (e.g. a published final row) has no per-stage figures
        let stages_needed = self.stage_of.iter().max().map_or(1, |m| m + 1);
        if self.stages() < stages_needed {
            return Ok(Metrics {
                base,
                novel,
                all,
                avg: None,
                forgetting: None,
                all_per_stage: vec![all],
                forgetting_per_stage: vec![None],
            });
        }
        let all_per_stage: Vec<f64> = (0..self.stages()).map(|m| self.all_at(m)).collect();
        let complete = all_per_stage.iter().all(|x| x.is_finite());
        let forgetting_per_stage: Vec<Option<f64>> = (0..self.stages()).map(|m| self.forgetting_at(m)).collect();
        Ok(Metrics {
            base,
            novel,
            all,
            avg: complete.then(|| all_per_stage.iter().sum::<f64>() / all_per_stage.len() as f64),
            forgetting: if complete { forgetting_per_stage[last] } else { None },
            all_per_stage,
            forgetting_per_stage,
        })
    }

    /// CSV: a header `stage,<skill>,...` and one row per stage (`stage` is 1-based); empty cells
    /// are skills not evaluated.
    pub fn to_csv(&self) -> String {
        let mut s = format!("stage,{}\n", self.skills.join(","));
        for (m, r) in self.rows.iter().enumerate() {
            let cells: Vec<String> =
                r.iter().map(|v| if v.is_finite() { format!("{v:.1}") } else { String::new() }).collect();
            s.push_str(&format!("{},{}\n", m + 1, cells.join(",")));
        }
        s
    }

    /// Read a matrix a user brings (e.g. a published table). With `base` skills in the first
    /// stage, the others are spread over the later rows in equal steps; a single row (the final
    /// one) gives Base / Novel / All only.
    pub fn from_csv(text: &str, base: usize, origin: &Path) -> Result<Matrix> {
        let mut lines = text.lines().filter(|l| !l.trim().is_empty());
        let header = lines.next().with_context(|| format!("{}: empty file", origin.display()))?;
        let mut cols: Vec<&str> = header.split(',').map(|c| c.trim()).collect();
        let has_stage = cols.first().is_some_and(|c| c.eq_ignore_ascii_case("stage"));
        if has_stage {
            cols.remove(0);
        }
        let skills: Vec<String> = cols.iter().map(|c| c.to_string()).collect();
        for (i, sk) in skills.iter().enumerate() {
            if sk.is_empty() {
                bail!("{}: header column {} has no skill name", origin.display(), i + 1 + usize::from(has_stage));
            }
            if skills[..i].contains(sk) {
                bail!("{}: skill {sk:?} is named twice in the header (each skill once)", origin.display());
            }
        }
        let mut rows = Vec::new();
        for (ln, l) in lines.enumerate() {
            let mut cells: Vec<&str> = l.split(',').map(|c| c.trim()).collect();
            if has_stage {
                cells.remove(0);
            }
            if cells.len() != skills.len() {
                bail!("{}: line {}: {} values for {} skills", origin.display(), ln + 2, cells.len(), skills.len());
            }
            let row = cells
                .iter()
                .map(|c| {
                    if c.is_empty() {
                        Ok(f64::NAN)
                    } else {
                        let v = c
                            .parse::<f64>()
                            .with_context(|| format!("{}: line {}: {c:?} is not a number", origin.display(), ln + 2))?;
                        if !(0.0..=100.0).contains(&v) {
                            bail!(
                                "{}: line {}: {c:?} is not a success rate (a percentage in [0, 100])",
                                origin.display(),
                                ln + 2
                            );
                        }
                        Ok(v)
                    }
                })
                .collect::<Result<Vec<f64>>>()?;
            rows.push(row);
        }
        if rows.is_empty() {
            bail!("{}: no rows after the header", origin.display());
        }
        let k = skills.len();
        if base == 0 || base > k {
            bail!("--base {base}: must be between 1 and the {k} skills of {}", origin.display());
        }
        let later = rows.len().saturating_sub(1);
        let novel = k - base;
        let stage_of: Vec<usize> = if rows.len() == 1 {
            (0..k).map(|i| usize::from(i >= base)).collect()
        } else {
            if novel % later != 0 {
                bail!("{}: {novel} novel skills do not split evenly over {later} later stages", origin.display());
            }
            let step = novel / later;
            (0..k).map(|i| if i < base { 0 } else { 1 + (i - base) / step }).collect()
        };
        let m = Matrix { skills, stage_of, rows };
        m.check()?;
        Ok(m)
    }
}

/// One decimal, as the paper's tables print, rounding the binary value (as Python's `round`
/// does): the paper's per-skill figures are themselves rounded, so a mean of exactly .x5 on
/// paper, e.g. 44.95 for Kitchen 5-5 "Ours", is 44.9499... in floating point and prints 44.9.
pub fn round1(x: f64) -> f64 {
    (x * 10.0).round() / 10.0
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Kitchen 5-5, "Ours" row of the paper: the final row, 5 base skills.
    #[test]
    fn base_novel_all_match_the_paper_row() {
        let csv = "s1,s2,s3,s4,s5,s6,s7,s8,s9,s10\n94.7,52.0,38.7,44.0,38.7,64.0,2.7,34.7,9.3,70.7\n";
        let m = Matrix::from_csv(csv, 5, Path::new("paper.csv")).unwrap();
        let x = m.metrics().unwrap();
        assert_eq!(round1(x.base), 53.6);
        assert_eq!(round1(x.novel.unwrap()), 36.3);
        assert_eq!(round1(x.all), 44.9);
        assert_eq!((x.avg, x.forgetting), (None, None), "a final row alone has no per-stage figures");
    }

    #[test]
    fn avg_and_forgetting_by_hand() {
        // stage 0 learns a, b; stage 1 learns c; stage 2 learns d
        let m = Matrix {
            skills: vec!["a".into(), "b".into(), "c".into(), "d".into()],
            stage_of: vec![0, 0, 1, 2],
            rows: vec![
                vec![80.0, 60.0, f64::NAN, f64::NAN],
                vec![50.0, 70.0, 90.0, f64::NAN],
                vec![40.0, 20.0, 30.0, 100.0],
            ],
        };
        let x = m.metrics().unwrap();
        assert_eq!(x.base, 30.0);
        assert_eq!(x.novel, Some(65.0));
        assert_eq!(x.all, 47.5);
        // All_m: 70, 70, 47.5
        assert!((x.avg.unwrap() - (70.0 + 70.0 + 47.5) / 3.0).abs() < 1e-12);
        // F: a max(80,50)-40 = 40; b max(60,70)-20 = 50; c 90-30 = 60; d not counted
        assert_eq!(x.forgetting, Some(50.0));
        assert_eq!(x.forgetting_per_stage[1], Some((30.0 + (-10.0)) / 2.0));
        // FWT: a 80, b 60, c 90, d 100 -> 82.5; BWT: a 40-80, b 20-60, c 30-90 -> -140/3;
        // NBT: a ((80-50)+(80-40))/2 = 35, b ((60-70)+(60-20))/2 = 15, c 90-30 = 60 -> 110/3;
        // AUC: a (80+50+40)/3, b (60+70+20)/3, c (90+30)/2, d 100
        let t = m.transfer().unwrap();
        assert_eq!(t.fwt, 82.5);
        assert!((t.bwt.unwrap() + 140.0 / 3.0).abs() < 1e-12);
        assert!((t.nbt.unwrap() - 110.0 / 3.0).abs() < 1e-12);
        let auc = (170.0 / 3.0 + 150.0 / 3.0 + 60.0 + 100.0) / 4.0;
        assert!((t.auc - auc).abs() < 1e-12);
        // CSV round trip
        let back = Matrix::from_csv(&m.to_csv(), 2, Path::new("m.csv")).unwrap();
        assert_eq!(back.stage_of, m.stage_of);
        assert_eq!(back.metrics().unwrap().forgetting, Some(50.0));
    }

    /// After stage 2 of a run whose later skills are evaluated too, the metrics are over the
    /// skills learned so far: not-yet-learned skills count neither in All nor in Novel.
    #[test]
    fn an_unfinished_run_reports_its_last_finished_stage() {
        let m = Matrix {
            skills: vec!["a".into(), "b".into(), "c".into(), "d".into()],
            stage_of: vec![0, 0, 1, 2],
            rows: vec![vec![80.0, 60.0, 0.0, 4.0], vec![50.0, 70.0, 90.0, 0.0]],
        };
        let sub = m.learned_by(1);
        assert_eq!(sub.skills, vec!["a", "b", "c"]);
        let x = sub.metrics().unwrap();
        assert_eq!(x.all, (50.0 + 70.0 + 90.0) / 3.0);
        assert_eq!(x.novel, Some(90.0));
        assert_eq!(x.base, 60.0);
        // F after stage 2: a 80-50 = 30, b 60-70 = -10
        assert_eq!(x.forgetting, Some(10.0));
        assert_eq!(x.avg, Some((70.0 + 70.0) / 2.0));
    }

    #[test]
    fn bad_matrices_are_named() {
        let err = Matrix::from_csv("a,b\n1,x\n", 1, Path::new("t.csv")).unwrap_err().to_string();
        assert!(err.contains("t.csv") && err.contains("\"x\""), "{err}");
        let err = Matrix::from_csv("a,b\n1,2\n", 3, Path::new("t.csv")).unwrap_err().to_string();
        assert!(err.contains("--base 3"), "{err}");
        let err = Matrix::from_csv("a,b,c\n1,2,3\n1,2\n", 1, Path::new("t.csv")).unwrap_err().to_string();
        assert!(err.contains("line 3"), "{err}");
        for (csv, want) in [
            ("a,b\n150,2\n", "\"150\""),
            ("a,b\n-50,2\n", "\"-50\""),
            ("a,b\ninf,2\n", "\"inf\""),
            ("a,b\nNaN,2\n", "\"NaN\""),
            ("a,a\n1,2\n", "named twice"),
            ("a,\n1,2\n", "no skill name"),
        ] {
            let err = Matrix::from_csv(csv, 1, Path::new("t.csv")).unwrap_err().to_string();
            assert!(err.contains(want) && err.contains("t.csv"), "{csv:?}: {err}");
        }
    }
}
