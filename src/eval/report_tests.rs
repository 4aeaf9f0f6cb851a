//! Tests of `eval::report`: the Table-I rows, the bound rows, the per-skill tables, the stage losses.

use super::*;

/// A stage's end loss is the mean of its last tenth of lines (at least one), by hand: stage 0
/// has 20 lines (the last 2), stage 1 has 3 (the last 1); the terms are summed as the
/// cross-entropy and kept apart as the method's and SSR's.
#[test]
fn stage_losses_are_the_mean_of_each_stages_last_tenth() {
    let line = |stage: usize, iter: u64, t: f64, x: f64| {
        format!(
            "{{\"stage\":{stage},\"iter\":{iter},\"loss\":0,\"trans\":{t},\"rot\":1.0,\"grip\":0.5,\"coll\":0.25,\
             \"extra\":{x},\"ssr\":0.125,\"lr\":0.001,\"grad_norm\":1.0,\"it_s\":3.0}}"
        )
    };
    let mut log: Vec<String> = (1..=20).map(|i| line(0, i * 10, i as f64, 0.0)).collect();
    log.extend((1..=3).map(|i| line(1, i * 10, 10.0 * i as f64, 0.5)));
    log.push("not a line".into());
    let l = StageLoss::of_log(&log.join("\n"));
    assert_eq!(l.len(), 2);
    // stage 0: trans of lines 19 and 20, mean 19.5, plus 1 + 0.5 + 0.25
    assert_eq!(l[0], StageLoss { behaviour: 19.5 + 1.75, extra: 0.0, ssr: 0.125 });
    assert_eq!(l[1], StageLoss { behaviour: 30.0 + 1.75, extra: 0.5, ssr: 0.125 });
    assert!(StageLoss::of_log("").is_empty());
}

/// A finished run of `matrix` with nothing else recorded, for tests of what reads results.
pub(crate) fn of_matrix(setting: &str, method: &str, seed: u64, matrix: Matrix, evals: Vec<Vec<SkillEval>>) -> Results {
    let metrics = matrix.metrics().unwrap();
    Results {
        format: "test".into(),
        setting: setting.into(),
        method: method.into(),
        seed,
        order: 1,
        stages_total: matrix.rows.len(),
        matrix,
        metrics,
        evals,
        compute: Compute::default(),
        routing_accuracy: None,
        provenance: Vec::new(),
        first_stage_from: None,
        stage_losses: Vec::new(),
    }
}

fn run(setting: &str, method: &str, seed: u64, skills: &[&str], stage_of: Vec<usize>, rows: Vec<Vec<f64>>) -> Results {
    let matrix = Matrix { skills: skills.iter().map(|s| s.to_string()).collect(), stage_of, rows };
    of_matrix(setting, method, seed, matrix, Vec::new())
}

/// A joint run is a bound row of the continual setting beside it: its success on that
/// setting's base skills, later skills and all of them, averaged over its seeds.
#[test]
fn joint_runs_are_the_continual_tables_bound_rows() {
    let sk = ["a", "b", "c"];
    let runs = vec![
        run("k-2-1", "er", 0, &sk, vec![0, 0, 1], vec![vec![50.0, 30.0, f64::NAN], vec![40.0, 20.0, 10.0]]),
        run("k-joint", "joint", 0, &sk, vec![0, 0, 0], vec![vec![80.0, 40.0, 20.0]]),
        run("k-joint", "joint", 1, &sk, vec![0, 0, 0], vec![vec![60.0, 40.0, 30.0]]),
    ];
    let (md, _) = comparison(&runs, None);
    // base (80 + 40) / 2 = 60 and (60 + 40) / 2 = 50: 55; novel 20 and 30: 25; all 140/3 and 130/3: 45
    let row = md.lines().find(|l| l.starts_with("| joint (bound: k-joint) |")).expect("a bound row");
    let cells: Vec<&str> = row.split('|').map(str::trim).collect();
    assert!(
        cells[2].starts_with("55.0 ±") && cells[3].starts_with("25.0 ±") && cells[4].starts_with("45.0 ±"),
        "{row}"
    );
    assert_eq!((cells[5], cells[6], cells[7]), ("-", "-", "2"), "{row}");
    // the per-skill table (the paper's Tables II-V): the bound row first, each skill's mean over
    // seeds, Base / Novel / All over them, and NBAgent's All minus the row's
    let mut with_nb = runs.clone();
    with_nb.push(run(
        "k-2-1",
        "nbagent",
        0,
        &sk,
        vec![0, 0, 1],
        vec![vec![50.0, 30.0, f64::NAN], vec![50.0, 30.0, 20.0]],
    ));
    let (md, _) = comparison(&with_nb, None);
    let table: Vec<&str> = md.lines().skip_while(|l| !l.starts_with("Per skill")).collect();
    let cells = |start: &str| -> Vec<String> {
        let row = table.iter().find(|l| l.starts_with(start)).unwrap_or_else(|| panic!("{start}: {md}"));
        row.split('|').map(|c| c.trim().to_string()).filter(|c| !c.is_empty()).collect()
    };
    assert_eq!(
        cells("| joint (bound: k-joint) |")[1..],
        ["2", "70.0", "40.0", "25.0", "55.0", "25.0", "45.0", "-11.7"]
    );
    assert_eq!(cells("| er |")[1..], ["1", "40.0", "20.0", "10.0", "30.0", "10.0", "23.3", "+10.0"]);
    assert_eq!(cells("| nbagent |")[1..], ["1", "50.0", "30.0", "20.0", "40.0", "20.0", "33.3", "-"]);
    // the joint setting's own table: All alone
    assert!(table.iter().any(|l| l.starts_with("| joint | 2 | 70.0 | 40.0 | 25.0 | - | - | 45.0 |")), "{md}");

    // a continual setting whose skills the joint run lacks gets no bound
    let other = run("l-1-1", "er", 0, &["x", "y"], vec![0, 1], vec![vec![10.0, f64::NAN], vec![5.0, 5.0]]);
    assert!(bound_values(&runs[1], &other).is_none());
}
