//! `nbagent train` end to end on the tiny model: a run that is killed and resumed ends with the
//! same bits as one that never stopped; bad input is refused with exit code 2 and leaves the run
//! directory as it was.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn nbagent(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_nbagent")).args(args).current_dir(cwd).output().expect("binary runs")
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

const SETTING: &str = r#"
name = "tiny-joint"
model = "tiny"
method = "joint"
seed = 3
episodes = 2

[train]
batch = 2
lr = 5e-4
warmup = 2
schedule = "cosine"
clip_norm = 10.0
log_every = 1
checkpoint_every = 3

[eval]
episodes = 2
max_actions = 3

[[stages]]
skills = ["pick_up_cup", "open_grill"]
iterations = 7
"#;

/// This machine's name, as the run lock records it.
fn host() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap().trim().to_string()
}

fn setup(dir: &Path) -> PathBuf {
    let data = dir.join("data");
    let o = nbagent(
        &[
            "demos",
            "--suite",
            "kitchen",
            "--skills",
            "pick_up_cup,open_grill",
            "--episodes",
            "2",
            "--out",
            data.to_str().unwrap(),
        ],
        dir,
    );
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let s = dir.join("tiny.toml");
    std::fs::write(&s, SETTING).unwrap();
    s
}

fn train(dir: &Path, setting: &Path, run: &str, extra: &[&str]) -> Output {
    let mut args =
        vec!["train", "--setting", setting.to_str().unwrap(), "--run", run, "--data", "data", "--threads", "2"];
    args.extend_from_slice(extra);
    nbagent(&args, dir)
}

fn final_weights(dir: &Path, run: &str) -> Vec<u8> {
    std::fs::read(dir.join(run).join("checkpoints/stage0-iter0000007/model.safetensors")).unwrap()
}

#[test]
fn a_killed_run_resumes_to_the_same_bits() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let setting = setup(dir);

    let o = train(dir, &setting, "straight", &[]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    assert!(text(&o).contains("finished"), "{}", text(&o));

    // killed after 4 iterations (one checkpoint at 3), then resumed from it
    let o = train(dir, &setting, "killed", &["--stop-after", "4"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    assert!(text(&o).contains("stopped"));
    assert_eq!(std::fs::read_to_string(dir.join("killed/checkpoints/LATEST")).unwrap(), "stage0-iter0000003");
    let state_of = |ck: &str| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(dir.join("killed/checkpoints").join(ck).join("state.json")).unwrap())
            .unwrap()
    };
    let before_kill = state_of("stage0-iter0000003")["extra"]["stage_seconds"].as_f64().unwrap();
    assert!(before_kill > 0.0);
    let o = train(dir, &setting, "killed", &["--resume"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    assert!(text(&o).contains("resuming"), "{}", text(&o));
    // the resumed stage's time includes what the killed process had checkpointed
    let stage = &state_of("stage0-iter0000007")["extra"]["stages"][0];
    assert!(stage["seconds"].as_f64().unwrap() >= before_kill, "{stage}");

    assert_eq!(final_weights(dir, "straight"), final_weights(dir, "killed"), "resumed weights differ");
    let opt =
        |r: &str| std::fs::read(dir.join(r).join("checkpoints/stage0-iter0000007/optimizer.safetensors")).unwrap();
    assert_eq!(opt("straight"), opt("killed"));
    // the log has one line per iteration, and the same losses
    let losses = |r: &str| -> Vec<(u64, f64)> {
        std::fs::read_to_string(dir.join(r).join("train_log.jsonl"))
            .unwrap()
            .lines()
            .map(|l| {
                let v: serde_json::Value = serde_json::from_str(l).unwrap();
                (v["iter"].as_u64().unwrap(), v["loss"].as_f64().unwrap())
            })
            .collect()
    };
    let a = losses("straight");
    assert_eq!(a.iter().map(|x| x.0).collect::<Vec<_>>(), (1..=7).collect::<Vec<_>>());
    assert_eq!(a, losses("killed"));
    assert!(a.iter().all(|x| x.1.is_finite() && x.1 > 0.0));
    // the state records the stage as done, with the parameter count
    let st: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("straight/checkpoints/stage0-iter0000007/state.json")).unwrap())
            .unwrap();
    assert_eq!(st["stage_done"], true);
    assert_eq!(st["format"], "nbagent-checkpoint-1");

    // bad input: exit 2 and the run directory untouched
    let before = final_weights(dir, "straight");
    let o = train(dir, &setting, "straight", &[]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("already holds a run"), "{}", text(&o));
    let other = dir.join("other.toml");
    std::fs::write(&other, SETTING.replace("seed = 3", "seed = 4")).unwrap();
    let o = train(dir, &other, "straight", &["--resume"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("another setting"), "{}", text(&o));
    // another model size is another setting too (the weights check itself is a unit test)
    let bigger = dir.join("bigger.toml");
    std::fs::write(&bigger, SETTING.replace("model = \"tiny\"", "model = \"cpu\"")).unwrap();
    let o = train(dir, &bigger, "straight", &["--resume"]);
    assert_eq!(o.status.code(), Some(2));
    assert_eq!(final_weights(dir, "straight"), before);
    // a run another live process holds (this test's own pid stands for it) is refused, untouched;
    // the lock of a process that has ended is taken over
    let log = std::fs::read(dir.join("straight/train_log.jsonl")).unwrap();
    let held = serde_json::json!({ "pid": std::process::id(), "host": host(), "start": null });
    std::fs::write(dir.join("straight/lock"), held.to_string()).unwrap();
    let o = train(dir, &setting, "straight", &["--resume"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains(&format!("is being trained by process {}", std::process::id())), "{}", text(&o));
    assert_eq!(std::fs::read(dir.join("straight/train_log.jsonl")).unwrap(), log);
    let gone = serde_json::json!({ "pid": i32::MAX, "host": host(), "start": null });
    std::fs::write(dir.join("straight/lock"), gone.to_string()).unwrap();
    let o = train(dir, &setting, "straight", &["--resume", "--no-eval"]);
    assert!(text(&o).contains("taken over"), "{}", text(&o));
    assert!(!dir.join("straight/lock").exists(), "a finished process leaves no lock");
    assert_eq!(final_weights(dir, "straight"), before);

    // `eval` naming no run evaluates the most recent one (here "killed") and says which
    let o = nbagent(&["eval", "--runs", ".", "--episodes", "1"], dir);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    assert!(text(&o).contains("evaluating the most recent run: ./killed"), "{}", text(&o));
    assert!(dir.join("killed/reeval/matrix.csv").is_file());
}

#[test]
fn bad_settings_exit_2_naming_the_problem() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let o = nbagent(&["train", "--setting", "kitchen-9-9"], dir);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).contains("no setting named"), "{}", text(&o));
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, SETTING.replace("\"open_grill\"", "\"open_the_fridge\"")).unwrap();
    let o = nbagent(&["train", "--setting", bad.to_str().unwrap()], dir);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).contains("open_the_fridge"), "{}", text(&o));
    std::fs::write(&bad, SETTING.replace("batch = 2", "batch = 2\nbatchsize = 4")).unwrap();
    let o = nbagent(&["train", "--setting", bad.to_str().unwrap()], dir);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).contains("batchsize"), "{}", text(&o));
    // no demos recorded
    let good = dir.join("good.toml");
    std::fs::write(&good, SETTING).unwrap();
    let o =
        nbagent(&["train", "--setting", good.to_str().unwrap(), "--data", "nowhere", "--run", "r", "--no-record"], dir);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).contains("nbagent demos"), "{}", text(&o));
}

const SEP_SETTING: &str = r#"
name = "tiny-sep"
model = "tiny"
method = "nbagent"
seed = 5
episodes = 2
memory = 1

[train]
batch = 4
lr = 5e-4
log_every = 1
checkpoint_every = 100

[eval]
episodes = 1
max_actions = 1

[[stages]]
skills = ["pick_up_cup"]
iterations = 3

[[stages]]
skills = ["open_grill"]
iterations = 3

[sep]
trains = "RULE"
"#;

/// NBAgent's second stage changes exactly what its `[sep] trains` rule names: the trunk is
/// bit-equal before and after it, no slot outside the rule moves, and the rule's slots and the
/// shared I/O layers train.
#[test]
fn a_later_stage_changes_only_what_its_slot_rule_trains() {
    use nbagent::model::perceiver::Group;
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    setup(dir);
    let mut allowed_slots = Vec::new();
    for rule in ["routed", "routed-and-memory", "opened"] {
        let s = dir.join(format!("sep-{rule}.toml"));
        std::fs::write(&s, SEP_SETTING.replace("RULE", rule)).unwrap();
        let run = format!("sep-{rule}");
        let o = train(dir, &s, &run, &["--no-eval"]);
        assert_eq!(o.status.code(), Some(0), "{}", text(&o));
        let ck = |stage: usize| dir.join(&run).join(format!("checkpoints/stage{stage}-iter0000003"));
        let w = |stage: usize| {
            candle_core::safetensors::load(ck(stage).join("model.safetensors"), &candle_core::Device::Cpu).unwrap()
        };
        let (before, after) = (w(0), w(1));
        let state: serde_json::Value =
            serde_json::from_slice(&std::fs::read(ck(1).join("state.json")).unwrap()).unwrap();
        let bank = &state["bank"];
        let opened: Vec<u64> = bank["opened"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
        let routed: Vec<(u64, u64, bool)> = bank["routed"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| (r[0].as_u64().unwrap(), r[1].as_u64().unwrap(), r[2].as_bool().unwrap()))
            .collect();
        let allowed = |h: usize| {
            let h = h as u64;
            let opened_now = opened.get(h as usize) == Some(&1);
            let by_new = routed.iter().any(|&(s, m, mem)| s == h && m == 1 && !mem);
            let by_memory = routed.iter().any(|&(s, m, mem)| s == h && m == 1 && mem);
            match rule {
                "opened" => opened_now,
                "routed" => opened_now || by_new,
                _ => opened_now || by_new || by_memory,
            }
        };
        let (mut slots_moved, mut io_moved) = (0, 0);
        for (name, t0) in &before {
            let same = t0.flatten_all().unwrap().to_vec1::<f32>().unwrap()
                == after[name].flatten_all().unwrap().to_vec1::<f32>().unwrap();
            match Group::of(name) {
                Group::Trunk => assert!(same, "{rule}: trunk weight {name} changed in stage 1"),
                Group::Slot(h) if !allowed(h) => assert!(same, "{rule}: slot {h} ({name}) changed in stage 1"),
                Group::Slot(_) => slots_moved += usize::from(!same),
                Group::Io => io_moved += usize::from(!same),
                Group::CLora => panic!("NBAgent has no C-LoRA adapter: {name}"),
            }
        }
        assert!(slots_moved > 0 && io_moved > 0, "{rule}: {slots_moved} slot and {io_moved} I/O weights trained");
        allowed_slots.push((0..opened.len()).filter(|&h| allowed(h)).collect::<Vec<_>>());
    }
    // the rules differ here: the memory's pick_up_cup samples reach its stage-0 slot
    assert!(allowed_slots[1].len() > allowed_slots[2].len(), "{allowed_slots:?}");
}

/// NBAgent with the routed slot rule, killed in the middle of its second stage and resumed,
/// ends with the bits of a run that never stopped: the slots a batch reaches for the first time
/// join the optimiser mid-stage, and the resumed run rebuilds the same set from its checkpoint.
#[test]
fn a_routed_sep_run_resumes_mid_stage_to_the_same_bits() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    setup(dir);
    let s = dir.join("sep.toml");
    let toml = SEP_SETTING.replace("RULE", "routed").replace("checkpoint_every = 100", "checkpoint_every = 2");
    std::fs::write(&s, toml.replace("iterations = 3\n\n[sep]", "iterations = 5\n\n[sep]")).unwrap();
    let o = train(dir, &s, "straight", &["--no-eval"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    // stage 0 has 3 iterations; stopping after 6 leaves stage 1 at iteration 3, checkpointed at 2
    let o = train(dir, &s, "killed", &["--no-eval", "--stop-after", "6"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let latest = std::fs::read_to_string(dir.join("killed/checkpoints/LATEST")).unwrap();
    assert!(latest.starts_with("stage1-"), "{latest}");
    let o = train(dir, &s, "killed", &["--no-eval", "--resume"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let w = |r: &str| std::fs::read(dir.join(r).join("checkpoints/stage1-iter0000005/model.safetensors")).unwrap();
    assert_eq!(w("straight"), w("killed"), "resumed weights differ");
    let opt =
        |r: &str| std::fs::read(dir.join(r).join("checkpoints/stage1-iter0000005/optimizer.safetensors")).unwrap();
    assert_eq!(opt("straight"), opt("killed"));
    // the same kill and resume keeping only the stage ends: after the kill, stage 0's end and stage
    // 1's newest checkpoint; at the end, the two stage ends, with the same bits
    let lean = ["--no-eval", "--keep-checkpoints", "stage-ends"];
    let o = train(dir, &s, "lean", &[&lean[..], &["--stop-after", "6"]].concat());
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let names = |r: &str| {
        let mut v: Vec<String> = std::fs::read_dir(dir.join(r).join("checkpoints"))
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    };
    assert_eq!(names("lean"), ["LATEST", "stage0-iter0000003", "stage1-iter0000002"]);
    assert!(names("straight").len() > 3, "{:?}", names("straight"));
    let o = train(dir, &s, "lean", &[&lean[..], &["--resume"]].concat());
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    assert_eq!(names("lean"), ["LATEST", "stage0-iter0000003", "stage1-iter0000005"]);
    assert_eq!(w("straight"), w("lean"));
    assert_eq!(opt("straight"), opt("lean"));
}

const CLORA_SETTING: &str = r#"
name = "tiny-clora"
model = "tiny"
method = "clora"
seed = 6
episodes = 2
memory = 1

[train]
batch = 4
lr = 5e-4
log_every = 1
checkpoint_every = 2

[eval]
episodes = 1
max_actions = 1

[[stages]]
skills = ["pick_up_cup"]
iterations = 3

[[stages]]
skills = ["open_grill"]
iterations = 3

[[stages]]
skills = ["turn_tap"]
iterations = 3
"#;

/// C-LoRA over three stages: after the first, the trunk never changes again while the adapters
/// and the I/O layers train; each stage boundary moves the finished stage's `B A` into the anchor
/// (zero until then), so the self-regularisation is zero in the first C-LoRA stage and positive in
/// the next; and a run killed just after a boundary (resumed from the stage's last checkpoint, so
/// the boundary runs again) or mid-stage ends with the bits of one that never stopped.
#[test]
fn clora_freezes_the_trunk_fills_its_anchors_and_resumes_to_the_same_bits() {
    use nbagent::model::perceiver::Group;
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    setup(dir);
    let o = nbagent(&["demos", "--suite", "kitchen", "--skills", "turn_tap", "--episodes", "2", "--out", "data"], dir);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let s = dir.join("clora.toml");
    std::fs::write(&s, CLORA_SETTING).unwrap();
    let o = train(dir, &s, "straight", &["--no-eval"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let w = |run: &str, stage: usize| {
        let p = dir.join(run).join(format!("checkpoints/stage{stage}-iter0000003/model.safetensors"));
        candle_core::safetensors::load(p, &candle_core::Device::Cpu).unwrap()
    };
    let vals = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let (w0, w1, w2) = (w("straight", 0), w("straight", 1), w("straight", 2));
    let (mut adapters, mut io, mut anchors) = (0, 0, 0);
    for (name, t0) in &w0 {
        let (v0, v1, v2) = (vals(t0), vals(&w1[name]), vals(&w2[name]));
        match Group::of(name) {
            Group::Trunk => assert!(v0 == v1 && v1 == v2, "trunk weight {name} changed after stage 0"),
            Group::Io => io += usize::from(v1 != v0),
            Group::CLora if name.ends_with(".anchor") => {
                assert!(v0.iter().chain(&v1).all(|&x| x == 0.0), "{name} is not zero before stage 2");
                // stage 2's anchor is stage 1's B A
                let stem = name.strip_suffix(".anchor").unwrap();
                let ba = w1[&format!("{stem}.b")].matmul(&w1[&format!("{stem}.a")]).unwrap();
                let err = (ba - &w2[name]).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
                assert!(err < 1e-6, "{name}: anchor vs stage 1's B A differ by {err}");
                anchors += usize::from(v2.iter().any(|&x| x != 0.0));
            }
            Group::CLora => adapters += usize::from(v1 != v0),
            Group::Slot(_) => panic!("C-LoRA has no SEP slot: {name}"),
        }
    }
    assert!(adapters > 0 && io > 0 && anchors > 0, "{adapters} adapters, {io} I/O weights, {anchors} anchors moved");
    let log = std::fs::read_to_string(dir.join("straight/train_log.jsonl")).unwrap();
    let extra = |stage: u64| -> Vec<f64> {
        log.lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
            .filter(|v| v["stage"] == stage)
            .map(|v| v["extra"].as_f64().unwrap())
            .collect()
    };
    assert!(extra(1).iter().all(|&e| e == 0.0), "{:?}", extra(1));
    // in stage 2, zero at its first step (B = 0), positive once B A is not
    let e2 = extra(2);
    assert!(e2[0] == 0.0 && e2[1..].iter().all(|&e| e > 0.0), "{e2:?}");
    // killed after 7 iterations: stage 2 at iteration 1, resumed from stage 1's last checkpoint
    // (the boundary runs again); after 8: stage 2 checkpointed at iteration 2
    for stop in ["7", "8"] {
        let run = format!("killed{stop}");
        let o = train(dir, &s, &run, &["--no-eval", "--stop-after", stop]);
        assert_eq!(o.status.code(), Some(0), "{}", text(&o));
        let o = train(dir, &s, &run, &["--no-eval", "--resume"]);
        assert_eq!(o.status.code(), Some(0), "{}", text(&o));
        let bytes =
            |r: &str| std::fs::read(dir.join(r).join("checkpoints/stage2-iter0000003/model.safetensors")).unwrap();
        assert_eq!(bytes("straight"), bytes(&run), "stopped after {stop}: resumed weights differ");
    }
}

/// NBAgent with SSR (on by default, the teacher's semantic term included): every logged iteration
/// carries SSR's loss and its semantic part, the teacher's maps are cached next to the episodes
/// (and read, not rebuilt, by the next run), the NeRF head's weights (`nerf.*`, 112 semantic
/// channels) and the checkpoint's record of it are there and train in both stages, and a run
/// killed mid-stage resumes to the same bits. `teacher = "none"` logs no semantic term.
#[test]
fn an_ssr_run_renders_trains_its_nerf_and_resumes_to_the_same_bits() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    setup(dir);
    let s = dir.join("ssr.toml");
    let toml = SEP_SETTING.replace("RULE", "routed").replace("checkpoint_every = 100", "checkpoint_every = 2")
        + "\n[ssr]\nenabled = true\nrays = 8\nsamples = 6\nwidth = 8\nblocks = 2\ncombine = 1\n";
    std::fs::write(&s, toml.replace("iterations = 3\n\n[sep]", "iterations = 4\n\n[sep]")).unwrap();
    let o = train(dir, &s, "straight", &["--no-eval"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    assert!(text(&o).contains("teacher: computed the feature maps of 2 episode(s) of pick_up_cup"), "{}", text(&o));
    let cached = dir.join("data/kitchen/pick_up_cup/train/teacher/efficientnet-lite0-b10/ep_0000.safetensors");
    assert!(cached.exists(), "no cache at {}", cached.display());
    let log = std::fs::read_to_string(dir.join("straight/train_log.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = log.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 7);
    assert!(lines.iter().all(|l| l["ssr"].as_f64().is_some_and(|x| x > 0.0)), "{log}");
    // the semantic part is inside the SSR term
    assert!(
        lines.iter().all(|l| l["ssr_sem"].as_f64().is_some_and(|x| x > 0.0 && x < l["ssr"].as_f64().unwrap())),
        "{log}"
    );
    let ck = |stage: usize, it: usize| dir.join(format!("straight/checkpoints/stage{stage}-iter{it:07}"));
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ck(1, 4).join("state.json")).unwrap()).unwrap();
    assert_eq!(state["ssr"]["samples"], 6, "{state}");
    assert_eq!(state["ssr"]["semantic"], 112, "{state}");
    let w = |d: std::path::PathBuf| {
        candle_core::safetensors::load(d.join("model.safetensors"), &candle_core::Device::Cpu).unwrap()
    };
    let (w0, w1) = (w(ck(0, 3)), w(ck(1, 4)));
    let head: Vec<&String> = w0.keys().filter(|k| k.starts_with("nerf.")).collect();
    assert!(head.len() >= 8, "{head:?}");
    let moved = head.iter().filter(|k| {
        w0[**k].flatten_all().unwrap().to_vec1::<f32>().unwrap()
            != w1[**k].flatten_all().unwrap().to_vec1::<f32>().unwrap()
    });
    assert!(moved.count() > 0, "the NeRF head did not train in stage 1");
    // stopped after 5 iterations: stage 1 at iteration 2, checkpointed there
    let o = train(dir, &s, "killed", &["--no-eval", "--stop-after", "5"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    assert!(!text(&o).contains("teacher: computed"), "the caches were current: {}", text(&o));
    let o = train(dir, &s, "killed", &["--no-eval", "--resume"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let bytes = |r: &str| std::fs::read(dir.join(r).join("checkpoints/stage1-iter0000004/model.safetensors")).unwrap();
    assert_eq!(bytes("straight"), bytes("killed"), "resumed weights differ");
    // the NeRF-only ablation: no semantic term, one unused semantic channel
    let none = dir.join("none.toml");
    std::fs::write(&none, std::fs::read_to_string(&s).unwrap() + "teacher = \"none\"\n").unwrap();
    let o = train(dir, &none, "nerf-only", &["--no-eval"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let log = std::fs::read_to_string(dir.join("nerf-only/train_log.jsonl")).unwrap();
    assert!(log.lines().all(|l| l.contains("\"ssr\":") && !l.contains("ssr_sem")), "{log}");
    // the rendering figure from the trained head: three ring views, rasterised | rendered
    let ck = dir.join("straight/checkpoints/stage1-iter0000004");
    let args = ["render", "--skill", "pick_up_cup", "--front-only", "--out", "fig", "--nerf", ck.to_str().unwrap()];
    let o = nbagent(&args, dir);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    for v in ["view00", "view10", "view20"] {
        let png = std::fs::read(dir.join(format!("fig/nerf_{v}.png"))).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        // four 64-pixel panels: recorded, rendered, the teacher's features, the rendered ones
        let width = u32::from_be_bytes(png[16..20].try_into().unwrap());
        assert_eq!(width, 4 * 64, "{v}");
    }
    let o = nbagent(&["render", "--skill", "pick_up_cup", "--out", "fig2", "--nerf", "nowhere"], dir);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("--nerf nowhere") && !dir.join("fig2").exists(), "{}", text(&o));
    // GNFactor: the joint setting with SSR on (its [ssr] defaults), labelled as its own method
    let o = train(dir, &dir.join("tiny.toml"), "gnfactor", &["--no-eval", "--method", "gnfactor"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let log = std::fs::read_to_string(dir.join("gnfactor/train_log.jsonl")).unwrap();
    assert!(log.lines().all(|l| l.contains("\"ssr\":")), "{log}");
    let o = train(dir, &s, "gnf-staged", &["--no-eval", "--method", "gnfactor"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("one stage"), "{}", text(&o));
}
