//! A corpus of bad input: for each case the command, the exit code it must give (2), a fragment
//! its message must contain (the offending key, flag or file), and a check that every file that
//! existed before the command is unchanged after it (and that it wrote nothing new where a
//! refused command has no business writing).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::SystemTime;

fn nbagent(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_nbagent")).args(args).current_dir(cwd).output().expect("binary runs")
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

const SETTING: &str = r#"
name = "tiny-bad"
model = "tiny"
method = "er"
seed = 0
episodes = 2
memory = 1
skills = ["pick_up_cup", "open_grill", "turn_tap", "close_microwave"]
base = 2
step = 2
base_iterations = 4
step_iterations = 3

[train]
batch = 2
lr = 5e-4
log_every = 1
checkpoint_every = 2

[eval]
episodes = 1
max_actions = 2
"#;

/// Every file under `dir`: its length and modification time.
fn snapshot(dir: &Path) -> BTreeMap<PathBuf, (u64, SystemTime)> {
    fn walk(d: &Path, out: &mut BTreeMap<PathBuf, (u64, SystemTime)>) {
        for e in std::fs::read_dir(d).unwrap().flatten() {
            let p = e.path();
            let m = e.metadata().unwrap();
            if m.is_dir() {
                walk(&p, out);
            } else {
                out.insert(p, (m.len(), m.modified().unwrap()));
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(dir, &mut out);
    out
}

#[test]
fn bad_input_is_refused_by_name_and_changes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let skills = "pick_up_cup,open_grill,turn_tap,close_microwave";
    let o = nbagent(&["demos", "--suite", "kitchen", "--skills", skills, "--episodes", "2", "--out", "data"], dir);
    assert!(o.status.success(), "{}", text(&o));
    std::fs::write(dir.join("tiny.toml"), SETTING).unwrap();
    let o = nbagent(&["train", "--setting", "tiny.toml", "--run", "runs/ok", "--threads", "2"], dir);
    assert!(o.status.success(), "{}", text(&o));
    let ckpt = "runs/ok/checkpoints/stage1-iter0000003";
    assert!(dir.join(ckpt).join("model.safetensors").is_file());

    // runs stopped mid-stage (as if killed), each with one damaged file: a resume must refuse
    // before it cuts the log back or touches anything
    for (name, damage) in [("badopt", "optimizer"), ("badstate", "state"), ("badlatest", "latest"), ("badprov", "prov")]
    {
        let run = format!("runs/{name}");
        let o =
            nbagent(&["train", "--setting", "tiny.toml", "--run", &run, "--threads", "2", "--stop-after", "3"], dir);
        assert!(o.status.success(), "{}", text(&o));
        let ck = dir.join(&run).join("checkpoints/stage0-iter0000002");
        assert!(ck.join("optimizer.safetensors").is_file());
        match damage {
            "optimizer" => std::fs::write(ck.join("optimizer.safetensors"), b"not a safetensors file").unwrap(),
            "state" => std::fs::write(ck.join("state.json"), b"{\"format\": 3").unwrap(),
            "latest" => std::fs::write(dir.join(&run).join("checkpoints/LATEST"), b"stage5-iter0000009").unwrap(),
            _ => std::fs::write(dir.join(&run).join("provenance.json"), b"nope").unwrap(),
        }
    }

    // settings that are each wrong in one key
    let variant = |name: &str, from: &str, to: &str| {
        assert!(SETTING.contains(from), "{from}");
        std::fs::write(dir.join(name), SETTING.replace(from, to)).unwrap();
    };
    variant("neg_lambda.toml", "[eval]", "[srd]\nlambda = -0.5\n\n[eval]");
    variant("nan_lambda.toml", "[eval]", "[srd]\nlambda = nan\n\n[eval]");
    variant("inf_tau.toml", "[eval]", "[lwf]\ntau = inf\n\n[eval]");
    variant("top_key.toml", "memory = 1", "memory = 1\nmemroy = 1");
    variant("unknown_table.toml", "[eval]", "[lfw]\nlambda = 1\n\n[eval]");
    variant("lwf_typo.toml", "[eval]", "[lwf]\nlamda = 1\n\n[eval]");
    variant("clora_lambda.toml", "[eval]", "[clora]\nlambda = -1\n\n[eval]");
    variant("ssr_teacher.toml", "[eval]", "[ssr]\nteacher = \"clip\"\n\n[eval]");
    variant("ssr_rays.toml", "[eval]", "[ssr]\nrays = 0\n\n[eval]");
    variant("ssr_combine.toml", "[eval]", "[ssr]\nblocks = 2\ncombine = 3\n\n[eval]");
    variant("warmup.toml", "lr = 5e-4", "lr = 5e-4\nwarmup = 50");
    variant("unknown_key.toml", "lr = 5e-4", "lr = 5e-4\nlearning_rate = 1e-3");
    variant("no_skill.toml", "\"turn_tap\"", "\"turn_the_tap\"");
    variant("dup_skill.toml", "\"turn_tap\", \"close_microwave\"", "\"turn_tap\", \"turn_tap\"");
    variant("zero_batch.toml", "batch = 2", "batch = 0");
    variant("other_lr.toml", "lr = 5e-4", "lr = 6e-4");
    std::fs::write(dir.join("not_toml.toml"), "name = [unclosed").unwrap();
    std::fs::write(dir.join("big.csv"), "a,b,c\n100,20,3\n10,101,40\n").unwrap();
    std::fs::write(dir.join("neg.csv"), "a,b\n-1,2\n").unwrap();
    std::fs::write(dir.join("dup.csv"), "stage,a,b,a\n1,1,2,3\n").unwrap();
    std::fs::write(dir.join("nan.csv"), "a,b\nnan,2\n").unwrap();
    std::fs::write(dir.join("ok.csv"), "a,b\n10,20\n").unwrap();
    std::fs::write(dir.join("afile"), "a file where a folder is wanted").unwrap();
    std::fs::write(dir.join("ragged.csv"), "a,b\n1,2,3\n").unwrap();
    std::fs::write(dir.join("binary.csv"), [0xffu8, 0xfe, 0x00, 0x81]).unwrap();
    // a damaged run: results.json cut short, a checkpoint whose weights are cut short
    std::fs::create_dir_all(dir.join("runs/cut")).unwrap();
    let res = std::fs::read(dir.join("runs/ok/results.json")).unwrap();
    std::fs::write(dir.join("runs/cut/results.json"), &res[..res.len() / 2]).unwrap();
    let cut_ck = dir.join("runs/cutck/checkpoints/stage1-iter0000003");
    std::fs::create_dir_all(&cut_ck).unwrap();
    for f in ["state.json", "optimizer.safetensors"] {
        std::fs::copy(dir.join(ckpt).join(f), cut_ck.join(f)).unwrap();
    }
    let w = std::fs::read(dir.join(ckpt).join("model.safetensors")).unwrap();
    std::fs::write(cut_ck.join("model.safetensors"), &w[..w.len() - 100]).unwrap();
    // a checkpoint of another model size (the tiny model's weights under a cpu-model state)
    let other = dir.join("runs/other/checkpoints/stage1-iter0000003");
    std::fs::create_dir_all(&other).unwrap();
    for f in ["model.safetensors", "optimizer.safetensors"] {
        std::fs::copy(dir.join(ckpt).join(f), other.join(f)).unwrap();
    }
    let mut st: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join(ckpt).join("state.json")).unwrap()).unwrap();
    st["model"]["width"] = serde_json::json!(64);
    std::fs::write(other.join("state.json"), serde_json::to_vec(&st).unwrap()).unwrap();

    // (command, fragment the message must name)
    let cases: &[(&[&str], &str)] = &[
        // train: flags
        (&["train", "--setting", "tiny-9-9"], "no setting named \"tiny-9-9\""),
        (&["train", "--setting", "missing.toml"], "missing.toml"),
        (&["train", "--setting", "not_toml.toml"], "not_toml.toml"),
        (&["train", "--setting", "tiny.toml", "--threads", "0"], "--threads 0"),
        (&["train", "--setting", "tiny.toml", "--threads", "99999"], "--threads 99999"),
        (&["train", "--setting", "tiny.toml", "--iterations", "0"], "--iterations 0"),
        (&["train", "--setting", "tiny.toml", "--eval-episodes", "0"], "--eval-episodes 0"),
        (&["train", "--setting", "tiny.toml", "--eval-episodes", "123456"], "--eval-episodes 123456"),
        (&["train", "--setting", "tiny.toml", "--method", "er2"], "--method \"er2\""),
        (&["train", "--setting", "tiny.toml", "--method", "joint"], "--method joint"),
        (&["train", "--setting", "tiny.toml", "--order", "7"], "order"),
        (&["train", "--setting", "tiny.toml", "--seed", "-3"], "'-3'"),
        (&["train", "--setting", "tiny.toml", "--bogus"], "--bogus"),
        // train: device (a CPU-only build refuses cuda by the feature it lacks)
        (&["train", "--setting", "tiny.toml", "--device", "gpu"], "device `gpu`: allowed cpu, cuda or cuda:N"),
        (&["train", "--setting", "tiny.toml", "--device", "cuda:x"], "device `cuda:x`"),
        (&["train", "--setting", "tiny.toml", "--precision", "fp16"], "precision `fp16`: allowed f32, bf16"),
        (&["train", "--setting", "tiny.toml", "--precision", "bf16"], "precision `bf16`: only with a GPU"),
        (&["train", "--setting", "tiny.toml", "--gpus", "0"], "--gpus 0"),
        (&["eval", "--checkpoint", ckpt, "--device", "tpu"], "device `tpu`"),
        // train: keys
        (&["train", "--setting", "neg_lambda.toml"], "srd.lambda"),
        (&["train", "--setting", "nan_lambda.toml"], "srd.lambda"),
        (&["train", "--setting", "inf_tau.toml"], "lwf.tau"),
        (&["train", "--setting", "top_key.toml"], "memroy"),
        (&["train", "--setting", "unknown_table.toml"], "lfw"),
        (&["train", "--setting", "lwf_typo.toml"], "lamda"),
        (&["train", "--setting", "clora_lambda.toml"], "clora.lambda"),
        (&["train", "--setting", "ssr_teacher.toml"], "ssr.teacher"),
        (&["train", "--setting", "ssr_rays.toml"], "ssr.rays"),
        (&["train", "--setting", "ssr_combine.toml"], "ssr.combine"),
        (&["train", "--setting", "tiny.toml", "--method", "gnfactor"], "one stage"),
        (&["train", "--setting", "warmup.toml"], "train.warmup"),
        (&["train", "--setting", "unknown_key.toml"], "learning_rate"),
        (&["train", "--setting", "no_skill.toml"], "turn_the_tap"),
        (&["train", "--setting", "dup_skill.toml"], "turn_tap"),
        (&["train", "--setting", "zero_batch.toml"], "train.batch"),
        // train: resume
        (&["train", "--setting", "tiny.toml", "--run", "runs/none", "--resume", "--data", "fresh"], "runs/none"),
        (&["train", "--setting", "tiny.toml", "--run", "runs/ok", "--resume", "--threads", "1"], "--threads 2"),
        (&["train", "--setting", "other_lr.toml", "--run", "runs/ok", "--resume"], "another setting"),
        (&["train", "--setting", "tiny.toml", "--run", "runs/ok"], "already holds a run"),
        (&["train", "--setting", "tiny.toml", "--run", "runs/badopt", "--resume"], "optimizer.safetensors"),
        (&["train", "--setting", "tiny.toml", "--run", "runs/badstate", "--resume"], "state.json"),
        (&["train", "--setting", "tiny.toml", "--run", "runs/badlatest", "--resume"], "LATEST"),
        (&["train", "--setting", "tiny.toml", "--run", "runs/badprov", "--resume"], "provenance.json"),
        // eval
        (&["eval", "--checkpoint", ckpt, "--episodes", "0"], "--episodes 0"),
        (&["eval", "--checkpoint", ckpt, "--skills", "pick_up_mug"], "pick_up_mug"),
        (&["eval", "--checkpoint", ckpt, "--threads", "0"], "--threads 0"),
        (&["eval", "--checkpoint", "runs/ok/checkpoints/stage9-iter0000001"], "stage9-iter0000001"),
        (&["eval", "--checkpoint", "runs/cutck/checkpoints/stage1-iter0000003"], "model.safetensors"),
        (&["eval", "--checkpoint", "runs/other/checkpoints/stage1-iter0000003"], "runs/other"),
        (&["eval", "--run", "runs/ok", "--checkpoint", ckpt], "exactly one"),
        (&["eval", "--run", "runs/nothing"], "runs/nothing"),
        (&["eval", "--runs", "nowhere"], "nowhere"),
        (&["eval", "--checkpoint", ckpt, "--max-actions", "0"], "--max-actions 0"),
        (&["eval", "--checkpoint", ckpt, "--routing", "random"], "random"),
        (&["eval", "--run", "runs/ok", "--gif", "films"], "--gif"),
        (&["train", "--setting", "5-9"], "no setting named \"5-9\""),
        // demos
        (&["demos", "--suite", "kitchen", "--skills", skills, "--episodes", "0", "--out", "data"], "--episodes 0"),
        (&["demos", "--suite", "kitchen", "--episodes", "100000000", "--out", "data"], "--episodes 100000000"),
        (&["demos", "--suite", "kitchen", "--check", "--seeds", "10000000000"], "--seeds 10000000000"),
        (&["demos", "--suite", "kitchen", "--check", "--seeds", "0"], "--seeds 0"),
        (&["demos", "--suite", "kitchen", "--threads", "0", "--out", "data"], "--threads 0"),
        (&["demos", "--suite", "garage", "--out", "data"], "garage"),
        (&["demos", "--suite", "kitchen", "--skills", "lamp_on", "--out", "data"], "lamp_on"),
        (&["demos", "--suite", "kitchen", "--split", "val", "--out", "data"], "val"),
        (&["demos", "--suite", "kitchen", "--check", "--policy", "greedy"], "greedy"),
        // metrics and report
        (&["metrics", "--matrix", "big.csv", "--base", "1"], "\"101\""),
        (&["metrics", "--matrix", "neg.csv", "--base", "1"], "\"-1\""),
        (&["metrics", "--matrix", "nan.csv", "--base", "1"], "\"nan\""),
        (&["metrics", "--matrix", "dup.csv", "--base", "1"], "named twice"),
        (&["metrics", "--matrix", "nothing.csv", "--base", "1"], "nothing.csv"),
        (&["metrics", "--matrix", "ok.csv", "--base", "0"], "--base 0"),
        (&["metrics", "--matrix", "ragged.csv", "--base", "1"], "ragged.csv"),
        (&["metrics", "--matrix", "binary.csv", "--base", "1"], "binary.csv"),
        (&["report", "--runs", "runs/none", "--out", "rep"], "runs/none"),
        (&["report", "--runs", "runs/cut", "--out", "rep"], "runs/cut/results.json"),
        (&["report", "--runs", "runs/ok", "--against", "icarl", "--out", "rep"], "--against \"icarl\""),
        (&["compare", "--runs", "runs/none", "--with", "runs/ok"], "runs/none"),
        (&["compare", "--runs", "runs/ok", "--with", "runs/cut"], "runs/cut/results.json"),
        (&["compare", "--runs", "runs/ok", "runs/ok", "--with", "runs/ok"], "A holds two runs of seed"),
        // sweep
        (&["sweep", "--settings", "tiny.toml", "--seeds", "1,1"], "--seeds"),
        (&["sweep", "--settings", "tiny.toml", "--seeds", "5..2"], "--seeds"),
        (&["sweep", "--settings", "tiny.toml", "--seeds", "0..100000000"], "--seeds"),
        (&["sweep", "--settings", "tiny.toml", "--shard", "3/3"], "--shard"),
        (&["sweep", "--settings", "tiny.toml", "--methods", "er,er"], "twice"),
        (&["sweep", "--settings", "tiny.toml", "--methods", "er,sgd"], "sgd"),
        (&["sweep", "--settings", "tiny.toml,neg_lambda.toml"], "srd.lambda"),
        (&["sweep", "--settings", "tiny.toml", "--threads", "0"], "--threads 0"),
        (&["sweep", "--settings", "tiny.toml", "--keep-checkpoints", "some"], "--keep-checkpoints"),
        // sep
        (&["sep", "--suite", "attic"], "--suite \"attic\""),
        (&["sep", "--deltas", "0.8,1.5"], "--deltas"),
        (&["sep", "--test-episodes", "0"], "--test-episodes 0"),
        (&["sep", "--setting", "kitchen-9-9"], "kitchen-9-9"),
        (&["sep", "--instructions", "missing.tsv"], "missing.tsv"),
        (&["sep", "--instructions", "big.csv"], "line 1"),
        (&["sep", "--run", "runs/none", "--instructions", "big.csv"], "runs/none"),
        (&["sep", "--run", "runs/ok"], "--instructions"),
        (&["sep", "--figures", "afile"], "--figures afile"),
        // teacher
        (&["teacher", "--suite", "attic"], "attic"),
        (&["teacher", "--suite", "kitchen", "--skills", "open_fridge"], "open_fridge"),
        (&["teacher", "--suite", "kitchen", "--skills", "lamp_on"], "lamp_on"),
        (&["teacher", "--suite", "kitchen", "--episodes", "0"], "--episodes 0"),
        (&["teacher", "--suite", "kitchen", "--threads", "0"], "--threads 0"),
        (&["teacher", "--suite", "kitchen", "--views", "0"], "--views 0"),
        (&["teacher", "--suite", "kitchen", "--keyframes", "some"], "--keyframes \"some\""),
        (&["teacher", "--suite", "kitchen", "--data", "nowhere"], "nowhere"),
        (&["teacher", "--suite", "kitchen", "--data", "afile"], "--data afile"),
        // folder flags that name a file
        (&["train", "--setting", "tiny.toml", "--run", "afile"], "--run afile"),
        (&["train", "--setting", "tiny.toml", "--data", "afile/sub", "--run", "runs/new"], "afile"),
        (&["sweep", "--settings", "tiny.toml", "--runs", "afile"], "--runs afile"),
        (&["sweep", "--settings", "tiny.toml", "--results", "afile"], "--results afile"),
        (
            &["demos", "--suite", "kitchen", "--skills", "open_grill", "--episodes", "2", "--out", "afile"],
            "--out afile",
        ),
        (&["eval", "--checkpoint", ckpt, "--gif", "afile"], "--gif afile"),
        (&["report", "--runs", "runs/ok", "--out", "afile"], "--out afile"),
        (&["render", "--skill", "open_grill", "--out", "afile"], "--out afile"),
        // render
        (&["render", "--skill", "open_fridge", "--out", "pics"], "open_fridge"),
        (&["render", "--skill", "tabletop", "--sim-config", "missing_sim.toml", "--out", "pics"], "missing_sim.toml"),
    ];
    let mut failures = Vec::new();
    for (args, want) in cases {
        let before = snapshot(dir);
        let o = nbagent(args, dir);
        let t = text(&o);
        let after = snapshot(dir);
        let mut why = Vec::new();
        if o.status.code() != Some(2) {
            why.push(format!("exit {:?}", o.status.code()));
        }
        if !t.contains(want) {
            why.push(format!("message lacks {want:?}"));
        }
        if t.contains("panicked") || t.contains("memory allocation") {
            why.push("a panic or an abort".into());
        }
        let changed: Vec<String> = before
            .iter()
            .filter(|(p, v)| after.get(*p) != Some(v))
            .map(|(p, _)| p.strip_prefix(dir).unwrap().display().to_string())
            .collect();
        let added: Vec<String> = after
            .keys()
            .filter(|p| !before.contains_key(*p))
            .map(|p| p.strip_prefix(dir).unwrap().display().to_string())
            .collect();
        if !changed.is_empty() {
            why.push(format!("changed {changed:?}"));
        }
        if !added.is_empty() {
            why.push(format!("wrote {added:?}"));
        }
        if !why.is_empty() {
            failures.push(format!(
                "nbagent {}: {}\n    {}",
                args.join(" "),
                why.join("; "),
                t.trim().replace('\n', "\n    ")
            ));
        }
    }
    assert!(failures.is_empty(), "{} of {} cases failed:\n{}", failures.len(), cases.len(), failures.join("\n"));
}
