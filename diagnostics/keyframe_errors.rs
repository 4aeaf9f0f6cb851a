//! Per-keyframe accuracy of a checkpoint along the expert's own trajectory (teacher forcing): each
//! test episode is recorded as a demo is, and its first chain of training pairs (the scene before
//! the first action, then keyframe to keyframe) is predicted from the recorded observations, no
//! augmentation; the prediction is compared with the pair's target as training sees it. The last
//! argument 0 reads the training seeds instead.
//! Prints, per skill and keyframe index, how often the voxel is within 0 / 1 voxels (Chebyshev),
//! all three rotation bins within 1 bin, and both flags right, and per skill the median distance
//! from the demonstrated position. A coarse-to-fine policy's final position is read in the
//! voxels of its workspace action grid, so the columns compare with a one-pass policy's.
//! The pairs follow the keyframe rule the checkpoint's run trained with (`[train] keyframes` in
//! the run's `setting.json`, two folders up; PerAct's rule when there is none).
//!
//!     cargo run --release --example keyframe_errors -- <checkpoint dir> [kitchen|living_room] [episodes] [first seed]
use nbagent::config::SimConfig;
use nbagent::data::record::record_expert;
use nbagent::sim::tasks::{suite, Suite};
use nbagent::train::checkpoint;
use nbagent::train::data::TrainEpisode;
use nbagent::voxel::{ActionBins, GridSpec};
use std::path::Path;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let dir = args.get(1).expect("usage: keyframe_errors <checkpoint dir> [suite] [episodes]").clone();
    let which = Suite::parse(args.get(2).map_or("kitchen", |s| s.as_str())).expect("suite: kitchen or living_room");
    let episodes: usize = args.get(3).map_or(12, |s| s.parse().expect("episodes: a number"));
    let first_seed: u64 =
        args.get(4).map_or(nbagent::eval::TEST_SEED_BASE, |s| s.parse().expect("first seed: a number"));
    let cache = nbagent::lang::cache_dir(None);
    let (p, _) = checkpoint::open_policy(Path::new(&dir)).unwrap();
    // a model that lifts the teacher's features into its voxels reads the front map of every frame
    let p = p.with_lifter(&cache).unwrap();
    let enc = nbagent::lang::TextEncoder::load(&cache, p.cfg.lang_len).unwrap();
    let sim = SimConfig::default_preset();
    let bins = ActionBins::new(GridSpec::rlbench(p.cfg.action_grid()).unwrap());
    let mut observer = nbagent::model::input::Observer::for_model(&p.cfg).unwrap();
    let rule = run_rule(Path::new(&dir));
    println!("keyframes: {rule:?} (the run's `[train] keyframes`)");
    let mut dists_all: Vec<f32> = Vec::new();
    for spec in suite(which) {
        let mut dists: Vec<f32> = Vec::new();
        // per keyframe index: [count, voxel exact, voxel <= 1, rotation <= 1 bin, flags, all of (<=1, rot, flags)]
        let mut stats: Vec<[usize; 6]> = Vec::new();
        let mut all_ok_eps = 0;
        for e in 0..episodes {
            let seed = first_seed + e as u64;
            let (rec, _) = record_expert(spec, &sim, seed, e % spec.variations, false).unwrap();
            if !rec.success {
                continue;
            }
            let te = TrainEpisode::from_episode_with(&rec, Path::new("test"), 0, None, None, rule).unwrap();
            let chain = nbagent::data::keyframes::kept(rule, &rec.states, &rec.keyframes).len();
            let lang = enc.encode(&te.instruction).unwrap();
            let slot = nbagent::eval::slot_for(&p, nbagent::config::setting::Routing::Bank, &lang.sentence, None);
            let mut ep_ok = true;
            // the first chain: the scene before the first action, then keyframe to keyframe
            for (t, pair) in te.pairs.iter().take(chain).enumerate() {
                let o = te.obs.iter().find(|o| o.step == pair.obs_step).unwrap();
                let (width, height) = (te.camera.intrinsics.width, te.camera.intrinsics.height);
                let frame =
                    nbagent::sim::Frame { width, height, rgb: o.rgb.clone(), depth: Vec::new(), seg: Vec::new() };
                let obs = p
                    .observe_frame(&mut observer, &frame, &te.points(o), pair.open_amount, pair.t, lang.clone())
                    .unwrap();
                let acted = p.act(&obs, slot).unwrap();
                let d = acted.discrete;
                dists.push((acted.action.position - pair.action.position).length());
                let want = bins.discretize(&pair.action).unwrap();
                let dist = (0..3).map(|i| (d.voxel[i] as i64 - want.voxel[i] as i64).abs()).max().unwrap();
                let rd = (0..3)
                    .map(|i| {
                        let x = (d.rotation[i] as i64 - want.rotation[i] as i64).rem_euclid(72);
                        x.min(72 - x)
                    })
                    .max()
                    .unwrap();
                if std::env::var("VERBOSE").is_ok() {
                    println!(
                        "    ep {e} kf {t}: voxel {:?} want {:?}, rotation {:?} want {:?}",
                        d.voxel, want.voxel, d.rotation, want.rotation
                    );
                }
                let flags = d.gripper_open == want.gripper_open && d.ignore_collisions == want.ignore_collisions;
                if stats.len() <= t {
                    stats.push([0; 6]);
                }
                let s = &mut stats[t];
                s[0] += 1;
                s[1] += (dist == 0) as usize;
                s[2] += (dist <= 1) as usize;
                s[3] += (rd <= 1) as usize;
                s[4] += flags as usize;
                let ok = dist <= 1 && rd <= 1 && flags;
                s[5] += ok as usize;
                ep_ok &= ok;
            }
            all_ok_eps += ep_ok as usize;
        }
        dists.sort_by(f32::total_cmp);
        let median = dists.get(dists.len() / 2).copied().unwrap_or(f32::NAN);
        dists_all.extend(&dists);
        println!(
            "{} ({} of {} episodes right at every keyframe; median position error {:.1} cm)",
            spec.name,
            all_ok_eps,
            episodes,
            100.0 * median
        );
        for (t, s) in stats.iter().enumerate() {
            println!(
                "  keyframe {t}: voxel exact {:2}/{n}, <=1 {:2}/{n}, rotation <=1 bin {:2}/{n}, flags {:2}/{n}, all {:2}/{n}",
                s[1],
                s[2],
                s[3],
                s[4],
                s[5],
                n = s[0]
            );
        }
    }
    dists_all.sort_by(f32::total_cmp);
    if let Some(m) = dists_all.get(dists_all.len() / 2) {
        println!("all skills: median position error {:.1} cm over {} keyframes", 100.0 * m, dists_all.len());
    }
}

/// The keyframe rule of the run that wrote checkpoint `dir` (`<run>/checkpoints/<dir>`): its stored
/// setting's `train.keyframes`, PerAct's rule when the run has no setting file or the key.
fn run_rule(dir: &Path) -> nbagent::data::KeyframeRule {
    let Some(file) = dir.parent().and_then(Path::parent).map(|r| r.join("setting.json")) else {
        return nbagent::data::KeyframeRule::All;
    };
    let Ok(text) = std::fs::read_to_string(&file) else { return nbagent::data::KeyframeRule::All };
    let v: serde_json::Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
    match v.pointer("/train/keyframes") {
        None => nbagent::data::KeyframeRule::All,
        Some(k) => {
            serde_json::from_value(k.clone()).unwrap_or_else(|e| panic!("{}: train.keyframes: {e}", file.display()))
        }
    }
}
