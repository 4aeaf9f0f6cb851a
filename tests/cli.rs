//! The binary, driven as a user would: outputs, bad input, exit codes.

use std::path::Path;
use std::process::{Command, Output};

fn nbagent(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_nbagent")).args(args).current_dir(cwd).output().expect("binary runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn render_writes_every_camera() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pics");
    let o = nbagent(&["render", "--skill", "tabletop", "--seed", "4", "--out", out.to_str().unwrap()], dir.path());
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let listed = String::from_utf8_lossy(&o.stdout);
    // front + 21 NeRF views, three pictures each, and the metadata
    assert_eq!(listed.lines().count(), 22 * 3 + 1, "{listed}");
    for name in ["front_rgb.png", "front_depth.png", "front_seg.png", "view20_rgb.png", "scene.json"] {
        assert!(out.join(name).is_file(), "{name} written");
    }
    let png = std::fs::read(out.join("front_rgb.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    let meta: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("scene.json")).unwrap()).unwrap();
    let seg = meta["segmentation"].as_array().unwrap();
    assert_eq!(seg[0], "background");
    assert!(seg.iter().any(|s| s == "table/top"));
    assert!(seg.iter().any(|s| s == "gripper/finger_left"));
    assert_eq!(meta["cameras"].as_array().unwrap().len(), 22);
}

#[test]
fn unknown_skill_is_rejected_with_exit_code_2() {
    let dir = tempfile::tempdir().unwrap();
    let o = nbagent(&["render", "--skill", "open_the_fridge", "--out", "x"], dir.path());
    assert_eq!(o.status.code(), Some(2));
    let e = stderr(&o);
    assert!(e.contains("unknown skill `open_the_fridge`"), "{e}");
    assert!(e.contains("tabletop"), "lists the known skills: {e}");
    assert!(!dir.path().join("x").exists(), "nothing written on bad input");
}

#[test]
fn bad_variation_is_rejected_with_exit_code_2() {
    let dir = tempfile::tempdir().unwrap();
    let o = nbagent(&["render", "--skill", "tabletop", "--variation", "7", "--out", "x"], dir.path());
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("variation 7 does not exist"), "{}", stderr(&o));
}

#[test]
fn bad_config_key_is_named_with_exit_code_2() {
    let dir = tempfile::tempdir().unwrap();
    let preset = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/sim.toml")).unwrap();
    let bad = dir.path().join("sim.toml");
    std::fs::write(&bad, preset.replace("[cameras]", "[cameras]\nresolution = 256")).unwrap();
    let o =
        nbagent(&["render", "--skill", "tabletop", "--sim-config", bad.to_str().unwrap(), "--out", "x"], dir.path());
    assert_eq!(o.status.code(), Some(2));
    let e = stderr(&o);
    assert!(e.contains("sim.toml"), "names the file: {e}");
    assert!(e.contains("resolution"), "names the key: {e}");
    assert!(e.contains("width"), "says what is allowed: {e}");
}

#[test]
fn out_of_range_config_value_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let preset = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/sim.toml")).unwrap();
    let bad = dir.path().join("sim.toml");
    std::fs::write(&bad, preset.replace("fov_deg = 50.0", "fov_deg = 500.0")).unwrap();
    let o =
        nbagent(&["render", "--skill", "tabletop", "--sim-config", bad.to_str().unwrap(), "--out", "x"], dir.path());
    assert_eq!(o.status.code(), Some(2));
    let e = stderr(&o);
    assert!(e.contains("cameras.fov_deg") && e.contains("500") && e.contains("between 5 and 150"), "{e}");
}

#[test]
fn missing_config_file_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let o = nbagent(&["render", "--skill", "tabletop", "--sim-config", "nope.toml", "--out", "x"], dir.path());
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("cannot read config file nope.toml"), "{}", stderr(&o));
}

/// A default (CPU-only) build names the cargo feature a GPU flag needs, exits 2 and writes nothing.
#[test]
fn a_cpu_build_refuses_gpu_flags_by_the_feature_they_need() {
    let dir = tempfile::tempdir().unwrap();
    let cases: &[(&[&str], &str, bool)] = &[
        (&["train", "--setting", "kitchen-joint", "--device", "cuda"], "`cuda` feature", cfg!(feature = "cuda")),
        (&["eval", "--runs", "runs", "--device", "cuda:1"], "`cuda` feature", cfg!(feature = "cuda")),
        (
            &["sweep", "--settings", "kitchen-joint", "--methods", "joint", "--seeds", "0", "--device", "cuda"],
            "`cuda` feature",
            cfg!(feature = "cuda"),
        ),
        (&["train", "--setting", "kitchen-joint", "--gpus", "2"], "`nccl` feature", cfg!(feature = "nccl")),
    ];
    for (args, want, built) in cases {
        if *built {
            continue;
        }
        let o = nbagent(args, dir.path());
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(want), "{args:?}: {}", stderr(&o));
    }
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0, "a refused command wrote files");
}

#[test]
fn unknown_flag_is_a_usage_error() {
    let dir = tempfile::tempdir().unwrap();
    let o = nbagent(&["render", "--skill", "tabletop", "--bogus"], dir.path());
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn demos_write_episode_files_and_keep_good_ones() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("data");
    let args =
        ["demos", "--suite", "kitchen", "--skills", "pick_up_cup", "--episodes", "2", "--out", out.to_str().unwrap()];
    let o = nbagent(&args, dir.path());
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let ep0 = out.join("kitchen/pick_up_cup/train/ep_0000.safetensors");
    let ep1 = out.join("kitchen/pick_up_cup/train/ep_0001.safetensors");
    assert!(ep0.is_file() && ep1.is_file());
    let index: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("kitchen/index_train.json")).unwrap()).unwrap();
    assert_eq!(index.as_array().unwrap().len(), 2);
    assert!(index[0]["bytes"].as_u64().unwrap() > 10_000);
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(stdout.contains("bytes per episode") && stdout.contains("2 episodes"), "{stdout}");
    // a truncated file (an interrupted writer that did not go through the atomic rename) is
    // recorded again; the good one is kept
    let good = std::fs::read(&ep1).unwrap();
    let bytes = std::fs::read(&ep0).unwrap();
    std::fs::write(&ep0, &bytes[..bytes.len() / 3]).unwrap();
    let o = nbagent(&args, dir.path());
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(stdout.contains("1 kept from an earlier run"), "{stdout}");
    assert_eq!(std::fs::read(&ep0).unwrap(), bytes, "re-recorded bit for bit");
    assert_eq!(std::fs::read(&ep1).unwrap(), good);
}

#[test]
fn demos_reject_an_unknown_suite_and_split() {
    let dir = tempfile::tempdir().unwrap();
    let o = nbagent(&["demos", "--suite", "garage"], dir.path());
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("unknown suite `garage`"), "{}", stderr(&o));
    let o = nbagent(&["demos", "--suite", "kitchen", "--split", "val"], dir.path());
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("unknown split `val`"), "{}", stderr(&o));
}

/// `sep` before any training: the similarity summary and per-skill table, a row of the delta table
/// per threshold, the routes of an instruction file and the figure.
#[test]
fn sep_prints_similarity_the_delta_table_and_routes() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("p.tsv"),
        "# two\nopen_grill\tlift the lid of the grill\nturn_tap\ttwist the left faucet\n",
    )
    .unwrap();
    let o = nbagent(
        &[
            "sep",
            "--suite",
            "kitchen",
            "--deltas",
            "0.7,0.8",
            "--test-episodes",
            "2",
            "--instructions",
            "p.tsv",
            "--figures",
            "figs",
        ],
        dir.path(),
    );
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    for want in
        ["same-skill pairs", "| pick_up_cup | 60 |", "| 0.7 |", "| 0.8 |", "| open_grill | lift the lid of the grill |"]
    {
        assert!(out.contains(want), "{want}: {out}");
    }
    assert!(out.contains("of 2 instructions"), "{out}");
    assert!(dir.path().join("figs/kitchen-similarity.png").is_file());
    assert!(dir.path().join("figs/kitchen-similarity.svg").is_file());
}

/// Every setting file the repository ships (the paper's settings, the ablations, the levers of
/// issue 28) reads, checks and plans as a sweep.
#[test]
fn every_shipped_setting_file_plans() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut n = 0;
    for dir in ["configs/settings", "configs/ablations", "configs/levers"] {
        for e in std::fs::read_dir(root.join(dir)).unwrap().flatten() {
            let p = e.path();
            if p.extension().is_some_and(|x| x == "toml") {
                let tmp = tempfile::tempdir().unwrap();
                let o = nbagent(&["sweep", "--settings", p.to_str().unwrap(), "--dry-run"], tmp.path());
                assert_eq!(o.status.code(), Some(0), "{}: {}", p.display(), stderr(&o));
                assert!(String::from_utf8_lossy(&o.stdout).contains("1 new"), "{}", p.display());
                n += 1;
            }
        }
    }
    assert!(n >= 22, "{n} files");
}
