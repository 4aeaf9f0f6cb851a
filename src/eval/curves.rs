//! The numbers of the report's per-stage figure (`<setting>-stages.png`, the paper's
//! forgetting-rate figure): All over the skills learned so far and forgetting after each stage,
//! per method the mean over its finished seeds with the 95% t-interval, as a table.

use super::plots::Series;
use super::report::{Group, Groups, Results};
use super::stats::Estimate;

/// What a per-stage curve reads of one run after stage `m`.
pub(super) type PerStage = dyn Fn(&Results, usize) -> Option<f64>;

/// All after stage `m` (a stage whose skills are all unevaluated has none).
pub(super) fn all_after(r: &Results, m: usize) -> Option<f64> {
    r.metrics.all_per_stage.get(m).copied().filter(|v| v.is_finite())
}

/// Forgetting after stage `m` (none after the first).
pub(super) fn forgetting_after(r: &Results, m: usize) -> Option<f64> {
    r.metrics.forgetting_per_stage.get(m).copied().flatten()
}

impl Group<'_> {
    /// `f` after each stage over the group's seeds: none where a seed lacks it.
    pub(super) fn per_stage(&self, f: &PerStage) -> Vec<Option<Estimate>> {
        let stages = self.runs.iter().map(|r| r.metrics.all_per_stage.len()).max().unwrap_or(0);
        (0..stages)
            .map(|m| {
                let v: Option<Vec<f64>> = self.runs.iter().map(|r| f(r, m)).collect();
                v.and_then(|v| Estimate::of(&v))
            })
            .collect()
    }

    /// The group's two lines of the stages figure: All and forgetting after each stage.
    pub(super) fn stage_series(&self) -> (Series, Series) {
        let label = format!("{} (n={})", self.method, self.runs.len());
        let all = Series { label: label.clone(), points: self.per_stage(&all_after) };
        (all, Series { label, points: self.per_stage(&forgetting_after) })
    }
}

impl Groups<'_> {
    /// Per setting of more than one stage, a row of All and one of forgetting per method, a
    /// column per stage.
    pub(super) fn curves(&self, md: &mut String) {
        let mut head = false;
        for s in &self.settings {
            let gs: Vec<&Group> = self.groups.iter().filter(|g| &g.setting == s).collect();
            let stages =
                gs.iter().flat_map(|g| g.runs.iter().map(|r| r.metrics.all_per_stage.len())).max().unwrap_or(0);
            if stages < 2 {
                continue;
            }
            if !head {
                md.push_str(
                    "\nAfter each stage (the numbers of the figure `<setting>-stages.png`): All over the skills \
                     learned so far, and forgetting, mean over seeds:\n",
                );
                head = true;
            }
            md.push_str(&format!("\n{s}:\n\n| method | n |"));
            for m in 1..=stages {
                md.push_str(&format!(" {m} |"));
            }
            md.push_str(&format!("\n|---|---|{}\n", "---|".repeat(stages)));
            for g in gs {
                for (what, f) in [("All", &all_after as &PerStage), ("For", &forgetting_after)] {
                    md.push_str(&format!("| {} {what} | {} |", g.method, g.runs.len()));
                    let mut cells = g.per_stage(f);
                    cells.resize(stages, None);
                    for e in cells {
                        md.push_str(&format!(" {} |", e.map(|e| e.show()).unwrap_or_else(|| "-".into())));
                    }
                    md.push('\n');
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::metrics::Matrix;
    use super::super::report::{comparison, tests::of_matrix};

    /// The table's cells are each stage's All and forgetting, averaged over seeds; a one-stage
    /// (joint) setting has none.
    #[test]
    fn the_stage_table_gives_all_and_forgetting_after_each_stage() {
        let m = |rows: Vec<Vec<f64>>| Matrix { skills: vec!["a".into(), "b".into()], stage_of: vec![0, 1], rows };
        let runs = vec![
            of_matrix("k-1-1", "er", 0, m(vec![vec![60.0, f64::NAN], vec![40.0, 20.0]]), Vec::new()),
            of_matrix("k-1-1", "er", 1, m(vec![vec![80.0, f64::NAN], vec![60.0, 40.0]]), Vec::new()),
            of_matrix("k-joint", "joint", 0, m(vec![vec![50.0, 50.0]]), Vec::new()),
        ];
        let (md, _) = comparison(&runs, None);
        let rows: Vec<&str> = md.lines().skip_while(|l| !l.starts_with("After each stage")).collect();
        let row = |start: &str| rows.iter().find(|l| l.starts_with(start)).unwrap_or_else(|| panic!("{start}: {md}"));
        // All: 70 after stage 1 (60, 80), 40 after stage 2 (30, 50); forgetting after stage 2 is
        // skill a's alone (b is learned in the last stage): 20 for both seeds
        let cells = |start: &str| -> Vec<String> {
            row(start).split('|').map(|c| c.trim().to_string()).filter(|c| !c.is_empty()).collect()
        };
        let all = cells("| er All |");
        assert_eq!(all[1], "2");
        assert!(all[2].starts_with("70.0 ±") && all[3].starts_with("40.0 ±"), "{all:?}");
        let forg = cells("| er For |");
        assert_eq!(forg[2], "-");
        assert!(forg[3].starts_with("20.0"), "{forg:?}");
        assert!(!rows.iter().any(|l| l.starts_with("| joint All")), "{md}");
    }
}
