//! Tests of `eval::paired`: the sign test against exact binomial sums, the pairing and its counts
//! by hand, and the refusals.

use super::*;
use crate::eval::metrics::Matrix;
use crate::eval::{EpisodeOutcome, SkillEval};

/// A one-stage run whose last evaluation has the given outcomes per skill; test episode `e` is
/// scene `1,000,000 + e` with variation `e mod 3` unless `shift` moves the scenes.
fn run(setting: &str, seed: u64, skills: &[(&str, &[bool])], shift: u64) -> Results {
    let evals: Vec<SkillEval> = skills
        .iter()
        .map(|(s, out)| SkillEval {
            skill: s.to_string(),
            success: 100.0 * out.iter().filter(|x| **x).count() as f64 / out.len() as f64,
            episodes: out
                .iter()
                .enumerate()
                .map(|(e, &success)| EpisodeOutcome {
                    seed: 1_000_000 + e as u64 + shift,
                    variation: e % 3,
                    instruction: format!("do {s}"),
                    success,
                    actions: 3,
                    error: None,
                    slot: None,
                })
                .collect(),
        })
        .collect();
    let matrix = Matrix {
        skills: skills.iter().map(|(s, _)| s.to_string()).collect(),
        stage_of: vec![0; skills.len()],
        rows: vec![evals.iter().map(|e| e.success).collect()],
    };
    crate::eval::report::tests::of_matrix(setting, "joint", seed, matrix, vec![evals])
}

/// Against the exact binomial sums (Python's `math.comb`, to 1e-12): 2 P(X <= 20) for n = 53 is
/// 0.0983706484404918, for n = 40 and 16 it is 0.2681872510547690, and for n = 2000 and 950
/// 0.0268241462402807; by hand, 0 of 10 is 2 / 1024, 1 of 4 is 2 (1 + 4) / 16, and a balanced
/// split or no discordant pair is 1.
#[test]
fn the_sign_test_is_the_exact_binomial_tail() {
    assert!((sign_test_p(33, 53) - 0.098_370_648_440_491_8).abs() < 1e-12, "{}", sign_test_p(33, 53));
    assert_eq!(sign_test_p(20, 53), sign_test_p(33, 53));
    assert!((sign_test_p(16, 40) - 0.268_187_251_054_769).abs() < 1e-12);
    assert!((sign_test_p(950, 2000) - 0.026_824_146_240_280_7).abs() < 1e-10, "{}", sign_test_p(950, 2000));
    assert!((sign_test_p(0, 10) - 2.0 / 1024.0).abs() < 1e-15);
    assert!((sign_test_p(1, 4) - 0.625).abs() < 1e-15);
    assert_eq!(sign_test_p(5, 10), 1.0);
    assert_eq!(sign_test_p(0, 0), 1.0);
}

/// Two seeds a side, counted by hand. Seed 0: skill x (A: T T F F, B: T F T T) gives both 1, only
/// A 1, only B 2, neither 0; skill y (A: F F, B: T F) gives only B 1, neither 1. Seed 1: x (A: T T
/// T T, B: T T T T) both 4; y (A: T F, B: F F) only A 1, neither 1. All of A on seed 0 is (50 + 0)
/// / 2 = 25, of B (75 + 50) / 2 = 62.5; on seed 1 A (100 + 50) / 2 = 75, B (100 + 0) / 2 = 50.
#[test]
fn pairs_are_counted_by_seed_and_skill() {
    let (t, f) = (true, false);
    let a = vec![
        run("k", 0, &[("x", &[t, t, f, f]), ("y", &[f, f])], 0),
        run("k", 1, &[("x", &[t, t, t, t]), ("y", &[t, f])], 0),
    ];
    let mut b = vec![
        run("k-lever", 1, &[("x", &[t, t, t, t]), ("y", &[f, f]), ("z", &[t])], 0),
        run("k-lever", 0, &[("x", &[t, f, t, t]), ("y", &[t, f]), ("z", &[f])], 0),
    ];
    let mut unfinished = run("k-lever", 2, &[("x", &[t])], 0);
    unfinished.stages_total = 2;
    b.push(unfinished);
    let c = compare(&a, &b).unwrap();
    assert_eq!(c.skills, ["x", "y"], "z is B's alone");
    assert_eq!((c.a_label.as_str(), c.b_label.as_str()), ("k / joint", "k-lever / joint"));
    assert_eq!(c.pairs.len(), 2);
    let p0 = &c.pairs[0];
    assert_eq!((p0.seed, p0.a_all, p0.b_all), (0, 25.0, 62.5));
    assert_eq!(p0.counts, Counts { both: 1, only_a: 1, only_b: 3, neither: 1 });
    let p1 = &c.pairs[1];
    assert_eq!((p1.seed, p1.a_all, p1.b_all), (1, 75.0, 50.0));
    assert_eq!(p1.counts, Counts { both: 4, only_a: 1, only_b: 0, neither: 1 });
    // per skill: x pools both 5, only A 1, only B 2; A (50 + 100) / 2 = 75, B (75 + 100) / 2 = 87.5
    assert_eq!(c.per_skill[0].counts, Counts { both: 5, only_a: 1, only_b: 2, neither: 0 });
    assert_eq!((c.per_skill[0].a, c.per_skill[0].b), (75.0, 87.5));
    assert_eq!(c.per_skill[1].counts, Counts { both: 0, only_a: 1, only_b: 1, neither: 2 });
    assert_eq!(c.left_out, ["k-lever / joint seed 2 order 1 (B): unfinished"]);
    let md = c.markdown();
    // the pooled row: only A 2, only B 3 of 5 discordant: p = 2 (1 + 5 + 10) / 32 = 1, capped
    assert!(md.contains("| 0 | 25.0 | 62.5 | +37.5 | 1 | 1 | 3 | 1 | 0.625 |"), "{md}");
    // differences +37.5 and -25: mean 6.25, t(0.975, 1) * |d1 - d2| / 2 = 12.7062 * 31.25
    assert!(
        md.contains("| all 2 pairs | 50.0 ± 317.7 | 56.2 ± 79.4 | +6.2 [-390.8, +403.3] | 5 | 2 | 3 | 2 | 1.000 |"),
        "{md}"
    );
    assert!(md.contains("| x | 75.0 | 87.5 | +12.5 | 5 | 1 | 2 | 0 | 1.000 |"), "{md}");
}

#[test]
fn other_scenes_duplicate_seeds_and_no_pair_are_refused() {
    let t = true;
    let a = vec![run("k", 0, &[("x", &[t, t])], 0)];
    let err = compare(&a, &[run("k2", 0, &[("x", &[t, t])], 7)]).unwrap_err().to_string();
    assert!(err.contains("x episode 0") && err.contains("1000000") && err.contains("1000007"), "{err}");
    let err = compare(&a, &[run("k2", 0, &[("x", &[t, t, t])], 0)]).unwrap_err().to_string();
    assert!(err.contains("2 test episodes") && err.contains("has 3"), "{err}");
    let two = vec![run("k", 0, &[("x", &[t])], 0), run("k3", 0, &[("x", &[t])], 0)];
    let err = compare(&two, &a).unwrap_err().to_string();
    assert!(err.contains("A holds two runs of seed 0"), "{err}");
    let err = compare(&a, &[run("k2", 1, &[("x", &[t, t])], 0)]).unwrap_err().to_string();
    assert!(err.contains("no pair of finished runs"), "{err}");
    let err = compare(&a, &[run("k2", 0, &[("w", &[t, t])], 0)]).unwrap_err().to_string();
    assert!(err.contains("no skill in common"), "{err}");
}
