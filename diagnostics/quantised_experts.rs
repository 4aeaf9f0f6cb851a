//! The action-space ceiling of every skill: the scripted expert acted out as a voxel policy would
//! (targets snapped to voxel centres at a random grid alignment per episode, rotations to
//! 5-degree bins), over test seeds, closed loop. Refusals are counted by keyframe and obstacle.
//!
//!     cargo run --release --example quantised_experts -- [grid] [episodes] [skill,skill,...]
//!
//! `grid` is the voxels per side over RLBench's 1 m workspace (default 32, the CPU default).
use nbagent::config::SimConfig;
use nbagent::sim::tasks::ALL;
use rand::{Rng, SeedableRng};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let grid: usize = args.get(1).map_or(32, |s| s.parse().expect("grid: a number of voxels"));
    let n: usize = args.get(2).map_or(40, |s| s.parse().expect("episodes: a number"));
    let only: Option<Vec<&str>> = args.get(3).map(|s| s.split(',').collect());
    let cfg = SimConfig::default_preset();
    let voxel = 1.0 / grid as f32;
    println!("| skill | success (%) of {n} at {grid}^3 | refusals (keyframe: obstacle) |\n|---|---|---|");
    for spec in ALL.iter().filter(|s| only.as_ref().is_none_or(|o| o.contains(&s.name))) {
        let mut ok = 0;
        let mut refusals = std::collections::BTreeMap::new();
        for e in 0..n {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(e as u64);
            let offset: [f32; 3] = std::array::from_fn(|_| rng.random_range(0.0..voxel));
            let mut ep = spec.episode(&cfg, 1_000_000 + e as u64, e % spec.variations).expect("episode");
            let r = nbagent::voxel::action::quantised_expert(&mut ep, voxel, offset);
            ok += r.success as usize;
            if let Some(err) = r.error {
                let s = err.to_string();
                if std::env::var("QX_VERBOSE").is_ok() {
                    eprintln!("episode {e}: {s}");
                }
                let what = s.split('`').nth(1).unwrap_or("workspace").to_string();
                *refusals.entry(format!("k{}: {what}", r.keyframes - 1)).or_insert(0) += 1;
            }
        }
        let refusals: Vec<String> = refusals.iter().map(|(k, v)| format!("{k} x{v}")).collect();
        println!("| {} | {:.0} | {} |", spec.name, 100.0 * ok as f64 / n as f64, refusals.join(", "));
    }
}
