//! How many of PerAct's discovered keyframes are rests (issue 28's first lever): each training
//! seed's expert demonstration is recorded as `nbagent demos` records it (no views), and each
//! discovered keyframe is compared with the one before it (the first with the scene's start): a
//! **move** if the gripper's pose changed (more than 5 mm or 2 degrees), **gripper** if only the
//! fingers' open state changed (a grasp or release in place), a **rest** if neither did (the
//! executor paused, or the fingers finished moving). Also prints the expert's commanded actions
//! and the paper's keyframe count, and the success of a perfect keyframe policy: the episode's
//! own keyframe targets (as training pairs name them) snapped as a 32^3 voxel policy would
//! (`quantised`, a random grid alignment per episode), replayed closed loop on the same seed,
//! with every keyframe and with the rests left out; and the training pairs an episode with every
//! keyframe and without the rests (`[train] keyframes = "no-rests"`).
//!
//!     cargo run --release --example keyframe_rests -- [kitchen|living_room] [episodes]
use nbagent::config::SimConfig;
use nbagent::data::record::record_expert;
use nbagent::sim::executor::KeyframeAction;
use nbagent::sim::tasks::{suite, Suite};
use rand::{Rng, SeedableRng};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let which = Suite::parse(args.get(1).map_or("kitchen", |s| s.as_str())).expect("suite: kitchen or living_room");
    let n: u64 = args.get(2).map_or(20, |s| s.parse().expect("episodes: a number"));
    let cfg = SimConfig::default_preset();
    println!("| skill | episodes | expert actions | keyframes | moves | gripper only | rests | paper | replayed, all (%) | replayed, no rests (%) |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    let voxel = 1.0 / 32.0;
    let (mut all_k, mut all_r, mut all_e) = (0usize, 0usize, 0usize);
    // training pairs (PerAct's chains from every start frame) with every keyframe and without rests
    let (mut pairs_all, mut pairs_kept) = (0usize, 0usize);
    for spec in suite(which) {
        let (mut keys, mut moves, mut grip, mut rests, mut actions, mut eps) = (0, 0, 0, 0, 0, 0usize);
        let (mut ok_all, mut ok_kept) = (0usize, 0usize);
        for s in 0..n {
            let v = s as usize % spec.variations;
            let Ok((ep, result)) = record_expert(spec, &cfg, s, v, false) else { continue };
            if !result.success {
                continue;
            }
            eps += 1;
            actions += spec.episode(&cfg, s, v).map(|e| e.expert_actions().len()).unwrap_or(0);
            pairs_all += nbagent::data::training_pairs(&ep).len();
            let kept_keys = nbagent::data::keyframes::without_rests(&ep.states, &ep.keyframes);
            pairs_kept += nbagent::data::training_pairs_of(&ep, &kept_keys).len();
            let mut prev = ep.states[0];
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(s);
            let offset: [f32; 3] = std::array::from_fn(|_| rng.random_range(0.0..voxel));
            let (mut all, mut kept) = (Vec::new(), Vec::new());
            for &k in &ep.keyframes {
                let cur = ep.states[k];
                use nbagent::data::keyframes::{is_rest, REST_ANGLE_DEG, REST_DISTANCE};
                let moved = (cur.position - prev.position).length() > REST_DISTANCE
                    || cur.rotation.angle_between(prev.rotation) > REST_ANGLE_DEG.to_radians();
                // what `[train] keyframes = "no-rests"` leaves out
                let rest = is_rest(&prev, &cur);
                if moved {
                    moves += 1;
                } else if !rest {
                    grip += 1;
                } else {
                    rests += 1;
                }
                keys += 1;
                let a = KeyframeAction::new(
                    cur.position,
                    cur.rotation,
                    cur.gripper_open(),
                    ep.states[k.saturating_sub(1)].ignore_collisions,
                );
                let a = nbagent::voxel::action::quantised(a, voxel, offset);
                all.push(a);
                if !rest {
                    kept.push(a);
                }
                prev = cur;
            }
            for (list, ok) in [(&all, &mut ok_all), (&kept, &mut ok_kept)] {
                if let Ok(mut replay) = spec.episode(&cfg, s, v) {
                    *ok += replay.run_actions(list, true, &mut |_, _| {}).success as usize;
                }
            }
        }
        let per = |x: usize| x as f64 / eps.max(1) as f64;
        println!(
            "| {} | {eps} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.0} | {:.0} |",
            spec.name,
            per(actions),
            per(keys),
            per(moves),
            per(grip),
            per(rests),
            spec.paper_keyframes,
            100.0 * per(ok_all),
            100.0 * per(ok_kept)
        );
        all_k += keys;
        all_r += rests;
        all_e += eps;
    }
    println!(
        "\n{} episodes: {:.2} keyframes an episode, {:.2} of them rests ({:.1}%)",
        all_e,
        all_k as f64 / all_e.max(1) as f64,
        all_r as f64 / all_e.max(1) as f64,
        100.0 * all_r as f64 / all_k.max(1) as f64
    );
    println!(
        "training pairs an episode: {:.1} with every keyframe, {:.1} without the rests (`[train] keyframes = \"no-rests\"`, {:.1}% fewer)",
        pairs_all as f64 / all_e.max(1) as f64,
        pairs_kept as f64 / all_e.max(1) as f64,
        100.0 * (1.0 - pairs_kept as f64 / pairs_all.max(1) as f64)
    );
}
