//! `nbagent sweep` on the tiny model, two seeds: stopped part way (twice, as if killed) and once
//! killed for real with SIGKILL, then started again, it ends with the same files as a sweep that
//! was never interrupted (timings aside), and with no temporary file left behind.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn nbagent(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_nbagent")).args(args).current_dir(cwd).output().expect("binary runs")
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

const SETTING: &str = r#"
name = "tiny-sweep"
model = "tiny"
method = "er"
seed = 0
episodes = 2
memory = 1
skills = ["pick_up_cup", "open_grill", "turn_tap", "close_microwave"]
base = 2
step = 2
base_iterations = 6
step_iterations = 5

[train]
batch = 2
lr = 5e-4
log_every = 1
checkpoint_every = 2

[eval]
episodes = 2
max_actions = 2
"#;

/// Every file under `dir` by relative path, with the parts that must not depend on the
/// interruption: timings and the process's provenance are dropped.
fn snapshot(dir: &Path) -> BTreeMap<PathBuf, String> {
    fn walk(root: &Path, d: &Path, out: &mut BTreeMap<PathBuf, String>) {
        for e in std::fs::read_dir(d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(root, &p, out);
                continue;
            }
            let rel = p.strip_prefix(root).unwrap().to_path_buf();
            let name = rel.file_name().unwrap().to_string_lossy().into_owned();
            let bytes = std::fs::read(&p).unwrap();
            let content = match name.as_str() {
                "results.json" => {
                    let mut v: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
                    v.as_object_mut().unwrap().remove("compute");
                    v.as_object_mut().unwrap().remove("provenance");
                    // named apart: `first_stage.json`
                    v.as_object_mut().unwrap().remove("first_stage_from");
                    v.to_string()
                }
                "train_log.jsonl" => String::from_utf8(bytes)
                    .unwrap()
                    .lines()
                    .map(|l| {
                        let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
                        v.as_object_mut().unwrap().remove("it_s");
                        v.to_string()
                    })
                    .collect::<Vec<_>>()
                    .join("\n"),
                // stage seconds and eval seconds live in the state; the weights must be equal
                "state.json" => {
                    let mut v: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
                    let o = v.as_object_mut().unwrap();
                    o.remove("train_seconds");
                    o.remove("extra");
                    v.to_string()
                }
                "metrics.md" => String::from_utf8(bytes)
                    .unwrap()
                    .lines()
                    .filter(|l| !l.starts_with("Trainable parameters"))
                    .collect::<Vec<_>>()
                    .join("\n"),
                "provenance.json" | "matrix.png" | "stages.png" => "(present)".into(),
                _ => format!("{:x?}", sha(&bytes)),
            };
            out.insert(rel, content);
        }
    }
    let mut out = BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

/// The sweep of `settings` x `method` twice, into `runs[0]` training every first stage and into
/// `runs[1]` sharing them: the second takes one first stage from the run planned before it.
fn sweep_alone_and_shared(dir: &Path, settings: &str, method: &str, runs: [&str; 2]) {
    for (to, share) in [(runs[0], false), (runs[1], true)] {
        let mut a = vec!["sweep", "--settings", settings, "--methods", method, "--runs", to];
        if !share {
            a.push("--no-share-first-stage");
        }
        let o = nbagent(&a, dir);
        assert!(o.status.success(), "{}", text(&o));
        assert_eq!(text(&o).matches("first stage taken from").count(), share as usize, "{to}: {}", text(&o));
    }
}

/// A run that took its first stage (`shared`) against one that trained it (`alone`): the same
/// files, but for the record of the donor and the stage's checkpoints before its last (the
/// donor's to keep).
fn assert_files_of_own_first_stage(shared: &Path, alone: &Path, what: &str) {
    let mut got = snapshot(shared);
    let mut want = snapshot(alone);
    assert!(got.remove(&PathBuf::from("first_stage.json")).is_some(), "{what}: no record of the donor");
    want.retain(|k, _| !k.to_string_lossy().contains("stage0-iter000000") || k.to_string_lossy().contains("0006"));
    assert_eq!(got, want, "{what}");
}

fn sha(b: &[u8]) -> u64 {
    // FNV-1a: enough to tell two files apart in a test
    b.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &x| (h ^ x as u64).wrapping_mul(0x0000_0100_0000_01b3))
}

/// A folder with the tiny setting (`tiny.toml`) and two demonstrations of each of its skills.
fn tiny_setting() -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    let skills = "pick_up_cup,open_grill,turn_tap,close_microwave";
    let o =
        nbagent(&["demos", "--suite", "kitchen", "--skills", skills, "--episodes", "2", "--out", "data"], tmp.path());
    assert!(o.status.success(), "{}", text(&o));
    std::fs::write(tmp.path().join("tiny.toml"), SETTING).unwrap();
    tmp
}

#[test]
fn an_interrupted_sweep_ends_as_an_uninterrupted_one() {
    let tmp = tiny_setting();
    let dir = tmp.path();
    let sweep = |runs: &str, extra: &[&str]| {
        let mut a =
            vec!["sweep", "--settings", "tiny.toml", "--methods", "er,nbagent", "--seeds", "0,1", "--runs", runs];
        a.extend_from_slice(extra);
        nbagent(&a, dir)
    };

    let o = sweep("whole", &["--results", "kept"]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("run 1/4") && t.contains("run 4/4") && t.contains("sweep: done"), "{t}");
    let whole = dir.join("whole");
    for seed in 0..2 {
        assert!(whole.join(format!("tiny-sweep-er-seed{seed}/episodes.csv")).is_file());
        let kept = dir.join(format!("kept/tiny-sweep-nbagent-seed{seed}"));
        assert!(kept.join("results.json").is_file() && kept.join("episodes.csv").is_file());
        assert!(!kept.join("checkpoints").exists(), "no weights in the kept files");
    }
    // the kept files are enough for the report, with intervals over the two seeds
    let kept: Vec<String> =
        ["er", "nbagent"].iter().flat_map(|m| (0..2).map(move |s| format!("kept/tiny-sweep-{m}-seed{s}"))).collect();
    let mut args = vec!["report", "--against", "er", "--out", "rep", "--runs"];
    args.extend(kept.iter().map(|s| s.as_str()));
    let o = nbagent(&args, dir);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("Paired difference against er") && t.contains("| nbagent | tiny-sweep |"), "{t}");
    assert!(t.contains("FWT") && t.contains("| 2 |"), "{t}");
    let episodes = std::fs::read_to_string(dir.join("rep/episodes.csv")).unwrap();
    // 4 runs x (2 stages x 4 skills x 2 episodes), plus the header
    assert_eq!(episodes.lines().count(), 1 + 4 * 2 * 4 * 2, "{episodes}");

    // stopped twice part way (in the first stage of each run, then across the stage boundary)
    for stop in ["3", "4"] {
        let o = sweep("stopped", &["--stop-after", stop]);
        assert!(o.status.success(), "{}", text(&o));
        assert!(text(&o).contains("stopped after"), "{}", text(&o));
    }
    let o = sweep("stopped", &["--dry-run"]);
    assert!(text(&o).contains("0 finished, 4 to resume, 0 new"), "{}", text(&o));
    // the plan counts what the checkpoints have not done: 4 runs of 6 + 5 iterations, some done
    let t = text(&o);
    let plan = t.lines().find(|l| l.starts_with("plan: ")).unwrap_or_else(|| panic!("{t}"));
    let left: u64 = plan["plan: ".len()..].split(' ').next().unwrap().parse().unwrap();
    assert!(plan.contains(" of 44 iterations to train (0 taken") && left > 0 && left < 44, "{t}");
    let o = sweep("stopped", &[]);
    assert!(o.status.success(), "{}", text(&o));
    // a finished sweep started again skips both runs
    let o = sweep("stopped", &[]);
    assert!(text(&o).contains("finished before, skipped") && !text(&o).contains("stage 1/2"), "{}", text(&o));

    // killed for real once the first checkpoint is on disk (mid-run, maybe mid-write)
    let mut child = Command::new(env!("CARGO_BIN_EXE_nbagent"))
        .args(["sweep", "--settings", "tiny.toml", "--methods", "er,nbagent", "--seeds", "0,1", "--runs", "killed"])
        .current_dir(dir)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let latest = dir.join("killed/tiny-sweep-er-seed0/checkpoints/LATEST");
    let t0 = std::time::Instant::now();
    while !latest.exists() && t0.elapsed().as_secs() < 300 {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let o = sweep("killed", &[]);
    assert!(o.status.success(), "{}", text(&o));

    let want = snapshot(&whole);
    for other in ["stopped", "killed"] {
        let got = snapshot(&dir.join(other));
        let names = |m: &BTreeMap<PathBuf, String>| m.keys().cloned().collect::<Vec<_>>();
        assert_eq!(names(&got), names(&want), "{other}: the same files, and no temporary one left");
        for (k, v) in &want {
            assert_eq!(&got[k], v, "{other}: {} differs", k.display());
        }
    }
}

/// The six methods whose first stage is PerAct's plain training give it the same bits, and a run
/// that takes it from another (`experiment::share`) ends with the files of a run that trained it
/// itself, its first-stage checkpoints before the last and the record of the donor aside. A
/// donor whose logged bits differ is not taken; one of another setting, or of a method with
/// another first-stage key, is refused by name before anything is written. C-LoRA's runs share
/// a key of their own.
#[test]
fn a_shared_first_stage_gives_the_files_of_one_trained_again() {
    let tmp = tiny_setting();
    let dir = tmp.path();
    let methods = ["ft", "er", "lwf", "icarl", "podnet", "m2distill"];
    let sweep = |runs: &str, extra: &[&str]| {
        let list = methods.join(",");
        let mut a = vec!["sweep", "--settings", "tiny.toml", "--methods", &list, "--seeds", "0", "--runs", runs];
        a.extend_from_slice(extra);
        nbagent(&a, dir)
    };
    // planned before anything is on disk: the first run trains its first stage (6 iterations),
    // each of the five after it takes it from the plan's runs before it and trains only the 3
    // that check the bits; every run evaluates 4 skills x 2 episodes after each of its 2 stages
    let o = sweep("shared", &["--dry-run"]);
    let t = text(&o);
    assert!(t.contains("tiny-sweep-ft-seed0 (New): 11 of 11 iterations to train, 16 test episodes"), "{t}");
    assert!(t.contains("tiny-sweep-ft-seed0, planned before it): 8 of 11 iterations to train"), "{t}");
    assert!(
        t.contains("plan: 51 of 66 iterations to train (15 taken with shared first stages), 96 test episodes"),
        "{t}"
    );
    assert!(!dir.join("shared").exists(), "a dry run writes nothing");
    let o = sweep("alone", &["--no-share-first-stage"]);
    assert!(o.status.success() && !text(&o).contains("first stage taken"), "{}", text(&o));
    let t = text(&sweep("alone", &["--dry-run", "--no-share-first-stage"]));
    assert!(t.contains("plan: 0 of 66 iterations to train (0 taken with shared first stages), 0 test episodes"), "{t}");
    let o = sweep("shared", &["--results", "kept"]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert_eq!(t.matches("first stage taken from").count(), 5, "{t}");
    // runs finished only in `--results` (their run directories gone with a machine) are skipped,
    // not trained again; one whose kept setting is not the planned one is reported by name
    let o = sweep("elsewhere", &["--results", "kept", "--dry-run"]);
    let t = text(&o);
    assert!(t.contains("0 finished, 0 to resume, 0 new, 6 finished in kept only"), "{t}");
    assert!(t.contains("plan: 0 of 66 iterations to train"), "{t}");
    let o = sweep("elsewhere", &["--results", "kept"]);
    let t = text(&o);
    assert!(o.status.success() && t.matches("finished before (its small files in kept/").count() == 6, "{t}");
    assert!(!dir.join("elsewhere").exists(), "nothing trained: {t}");
    let o = sweep("elsewhere", &["--results", "kept", "--eval-episodes", "1"]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(1), "{t}");
    assert!(t.contains("kept/tiny-sweep-ft-seed0 holds a finished run of another setting"), "{t}");
    assert!(!dir.join("elsewhere").exists(), "nothing trained over it: {t}");
    // every method's first-stage weights and moments: one set of bits
    let ck = |runs: &str, m: &str, f: &str| {
        sha(&std::fs::read(dir.join(format!("{runs}/tiny-sweep-{m}-seed0/checkpoints/stage0-iter0000006/{f}")))
            .unwrap())
    };
    for m in methods {
        for f in ["model.safetensors", "optimizer.safetensors"] {
            assert_eq!(ck("alone", m, f), ck("alone", "ft", f), "{m}: {f} of its own first stage");
        }
    }
    for m in methods {
        let run = format!("tiny-sweep-{m}-seed0");
        let mut got = snapshot(&dir.join("shared").join(&run));
        let mut want = snapshot(&dir.join("alone").join(&run));
        let shared = got.remove(&PathBuf::from("first_stage.json")).is_some();
        assert_eq!(shared, m != "ft", "{m}: the first run trains its own first stage, the others take it");
        if shared {
            let record = std::fs::read_to_string(dir.join(format!("kept/{run}/first_stage.json"))).unwrap();
            assert!(record.contains("\"verified_iterations\": 3"), "{record}");
            let results = std::fs::read_to_string(dir.join(format!("kept/{run}/results.json"))).unwrap();
            assert!(results.contains("\"first_stage_from\""), "results.json names the donor");
            // the stage's checkpoints before its last are the donor's to keep
            want.retain(|k, _| {
                !k.to_string_lossy().contains("stage0-iter000000") || k.to_string_lossy().contains("0006")
            });
        }
        let names = |m: &BTreeMap<PathBuf, String>| m.keys().cloned().collect::<Vec<_>>();
        assert_eq!(names(&got), names(&want), "{m}: the same files");
        for (k, v) in &want {
            assert_eq!(&got[k], v, "{m}: {} differs", k.display());
        }
    }

    // NBAgent's SRD variant takes the shipped run's first stage; ER with another memory size takes
    // FT's (neither reads the memory before the second stage)
    std::fs::write(dir.join("no-srd.toml"), format!("{SETTING}\n[srd]\nlambda = 0.0\n")).unwrap();
    std::fs::write(dir.join("mem2.toml"), SETTING.replace("memory = 1", "memory = 2")).unwrap();
    sweep_alone_and_shared(dir, "tiny.toml,no-srd.toml", "nbagent", ["nb-alone", "nb-shared"]);
    for (alone, shared) in [
        ("nb-alone/tiny-sweep-nbagent-no-srd-seed0", "nb-shared/tiny-sweep-nbagent-no-srd-seed0"),
        ("mem2-alone", "mem2-shared"),
    ] {
        if alone == "mem2-alone" {
            let train = |run: &str, from: Option<&str>| {
                let mut a = vec!["train", "--setting", "mem2.toml", "--method", "er", "--run", run];
                a.extend(from.iter().flat_map(|f| ["--first-stage-from", *f]));
                let o = nbagent(&a, dir);
                assert!(o.status.success(), "{}", text(&o));
                o
            };
            train(alone, None);
            let o = train(shared, Some("alone/tiny-sweep-ft-seed0"));
            assert!(text(&o).contains("first stage taken from"), "{}", text(&o));
        }
        assert_files_of_own_first_stage(
            &dir.join(shared),
            &dir.join(alone),
            &format!("{shared}: the files of {alone}"),
        );
    }

    // a setting whose later stages differ (as kitchen-5-5 beside kitchen-5-1) trains the same first
    // stage: a sweep beside tiny-sweep's runs takes it and ends with the files of a run that
    // trained it itself
    let later = SETTING
        .replace("name = \"tiny-sweep\"", "name = \"tiny-later\"")
        .replace("step = 2", "step = 1")
        .replace("step_iterations = 5", "step_iterations = 4");
    std::fs::write(dir.join("later.toml"), later).unwrap();
    let o = nbagent(
        &["sweep", "--settings", "later.toml", "--methods", "er", "--runs", "later-alone", "--no-share-first-stage"],
        dir,
    );
    assert!(o.status.success() && !text(&o).contains("first stage taken"), "{}", text(&o));
    let o = nbagent(&["sweep", "--settings", "later.toml", "--methods", "er", "--runs", "alone"], dir);
    assert!(o.status.success() && text(&o).contains("first stage taken from"), "{}", text(&o));
    assert_files_of_own_first_stage(
        &dir.join("alone/tiny-later-er-seed0"),
        &dir.join("later-alone/tiny-later-er-seed0"),
        "tiny-later: the files of the run that trained its own first stage",
    );

    // C-LoRA's runs share a first stage of their own (the model with zero adapters): planned in
    // one sweep, tiny-later's C-LoRA run takes tiny-sweep's and ends with the files of one that
    // trained it itself
    sweep_alone_and_shared(dir, "tiny.toml,later.toml", "clora", ["clora-alone", "clora-shared"]);
    assert_eq!(
        snapshot(&dir.join("clora-shared/tiny-sweep-clora-seed0")),
        snapshot(&dir.join("clora-alone/tiny-sweep-clora-seed0"))
    );
    assert_files_of_own_first_stage(
        &dir.join("clora-shared/tiny-later-clora-seed0"),
        &dir.join("clora-alone/tiny-later-clora-seed0"),
        "tiny-later C-LoRA: the files of the run that trained its own first stage",
    );

    // a donor whose bits differ (its logged loss changed) is compared and not taken
    let bad = dir.join("tampered/tiny-sweep-er-seed0");
    std::fs::create_dir_all(&bad).unwrap();
    let src = dir.join("alone/tiny-sweep-er-seed0");
    Command::new("cp").arg("-r").arg(src.join(".")).arg(&bad).status().unwrap();
    let log = std::fs::read_to_string(bad.join("train_log.jsonl")).unwrap();
    // the first line's loss with its last digit changed
    let at = log.find("\"trans\"").unwrap() - 2;
    let digit = log.as_bytes()[at];
    let changed = format!("{}{}{}", &log[..at], if digit == b'1' { '2' } else { '1' }, &log[at + 1..]);
    assert_ne!(changed, log);
    std::fs::write(bad.join("train_log.jsonl"), changed).unwrap();
    let train = |run: &str, method: &str, from: &str| {
        nbagent(&["train", "--setting", "tiny.toml", "--method", method, "--run", run, "--first-stage-from", from], dir)
    };
    let o = train("tampered/ft", "ft", "tampered/tiny-sweep-er-seed0");
    let t = text(&o);
    assert!(o.status.success() && t.contains("first stage not taken") && t.contains("iteration 1"), "{t}");
    assert!(!dir.join("tampered/ft/first_stage.json").exists());
    let (got, want) = (snapshot(&dir.join("tampered/ft")), snapshot(&dir.join("alone/tiny-sweep-ft-seed0")));
    assert_eq!(got, want, "a run that trained its own first stage");

    // refused before anything is written: another setting, a method that does not share, no run
    std::fs::write(dir.join("other.toml"), SETTING.replace("lr = 5e-4", "lr = 1e-3")).unwrap();
    for (setting, method, from, want) in [
        ("other.toml", "er", "alone/tiny-sweep-ft-seed0", "differs in [\"train\"]"),
        ("tiny.toml", "nbagent", "alone/tiny-sweep-ft-seed0", "not shared with this one's"),
        ("tiny.toml", "clora", "alone/tiny-sweep-ft-seed0", "not shared with this one's (C-LoRA's first stage"),
        ("tiny.toml", "er", "alone/none", "not a run directory"),
    ] {
        let o = nbagent(
            &["train", "--setting", setting, "--method", method, "--run", "refused", "--first-stage-from", from],
            dir,
        );
        let t = text(&o);
        assert_eq!(o.status.code(), Some(2), "{t}");
        assert!(t.contains("--first-stage-from") && t.contains(want), "{want}: {t}");
        assert!(!dir.join("refused").exists(), "nothing written");
    }
}
