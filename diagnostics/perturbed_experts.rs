//! How much error each skill tolerates: the scripted expert acted out as a voxel policy would
//! (targets snapped to voxel centres at a random grid alignment, rotations to 5-degree bins),
//! with every keyframe then moved by `shift` voxels along one random axis and its yaw by `yaw`
//! bins either way, over test seeds, closed loop. `shift = 0, yaw = 0` is `quantised_experts`.
//!
//!     cargo run --release --example perturbed_experts -- [grid] [episodes] [shift] [yaw] [skill,...]
use nbagent::config::SimConfig;
use nbagent::sim::tasks::ALL;
use nbagent::voxel::action::quantised;
use nbagent::voxel::action::{rotation_bins, rotation_of_bins};
use rand::{Rng, SeedableRng};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let grid: usize = args.get(1).map_or(32, |s| s.parse().expect("grid"));
    let n: usize = args.get(2).map_or(40, |s| s.parse().expect("episodes"));
    let shift: i64 = args.get(3).map_or(1, |s| s.parse().expect("shift"));
    let yaw: i64 = args.get(4).map_or(0, |s| s.parse().expect("yaw"));
    let only: Option<Vec<&str>> = args.get(5).map(|s| s.split(',').collect());
    let cfg = SimConfig::default_preset();
    let voxel = 1.0 / grid as f32;
    println!("| skill | success (%) of {n}, shift {shift} voxel(s), yaw +-{yaw} bins |\n|---|---|");
    for spec in ALL.iter().filter(|s| only.as_ref().is_none_or(|o| o.contains(&s.name))) {
        let mut ok = 0;
        for e in 0..n {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(e as u64);
            let offset: [f32; 3] = std::array::from_fn(|_| rng.random_range(0.0..voxel));
            let mut ep = spec.episode(&cfg, 1_000_000 + e as u64, e % spec.variations).expect("episode");
            let actions: Vec<_> = ep
                .task
                .expert(&ep.world)
                .into_iter()
                .map(|a| {
                    let mut a = quantised(a, voxel, offset);
                    if shift != 0 {
                        let axis = rng.random_range(0..3);
                        let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                        a.position[axis] += sign * shift as f32 * voxel;
                    }
                    let mut b = rotation_bins(a.rotation);
                    if yaw != 0 {
                        let d = if rng.random_bool(0.5) { yaw } else { -yaw };
                        b[2] = (b[2] as i64 + d).rem_euclid(72) as usize;
                    }
                    a.rotation = rotation_of_bins(b);
                    a
                })
                .collect();
            ok += ep.run_actions(&actions, true, &mut |_, _| {}).success as usize;
        }
        println!("| {} | {:.0} |", spec.name, 100.0 * ok as f64 / n as f64);
    }
}
