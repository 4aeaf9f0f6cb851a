//! The two passes of a coarse-to-fine checkpoint (`c2f_extent`) apart, on the first chain of
//! keyframes of test episodes recorded as demos are (teacher forcing, as `keyframe_errors`): the
//! first pass's distance from the demonstrated position (its cell centre), and the second pass's
//! when its crop is centred on the demonstrated position itself moved by up to `j` along each
//! axis (uniform; `j` = 0, 2, 4, 8 cm), so the second pass is read without the first one's error.
//!
//!     cargo run --release --example c2f_errors -- <checkpoint dir> [episodes per skill, 6]
use nbagent::config::SimConfig;
use nbagent::data::record::record_expert;
use nbagent::sim::tasks::{suite, Suite};
use nbagent::train::checkpoint;
use nbagent::train::data::TrainEpisode;
use nbagent::voxel::{ActionBins, GridSpec, VoxelGrid};
use rand::Rng;
use std::path::Path;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let (p, _) = checkpoint::open_policy(Path::new(&args[1])).unwrap();
    let episodes: usize = args.get(2).map_or(6, |s| s.parse().unwrap());
    let enc = nbagent::lang::TextEncoder::load(&nbagent::lang::cache_dir(None), p.cfg.lang_len).unwrap();
    let sim = SimConfig::default_preset();
    let bins = ActionBins::new(GridSpec::rlbench(p.cfg.action_grid()).unwrap());
    let mut g = VoxelGrid::new(GridSpec::rlbench(p.cfg.grid).unwrap());
    let mut fg = VoxelGrid::new(GridSpec::rlbench(p.cfg.grid).unwrap());
    let js = [0.0f32, 0.02, 0.04, 0.08];
    let mut rng = nbagent::util::rng_for(1, "probe");
    let mut coarse = Vec::new();
    let mut fine: Vec<Vec<f32>> = vec![Vec::new(); js.len()];
    for spec in suite(Suite::Kitchen) {
        for e in 0..episodes {
            let seed = nbagent::eval::TEST_SEED_BASE + e as u64;
            let (rec, _) = record_expert(spec, &sim, seed, e % spec.variations, false).unwrap();
            if !rec.success {
                continue;
            }
            let te = TrainEpisode::from_episode(&rec, Path::new("t")).unwrap();
            let lang = enc.encode(&te.instruction).unwrap();
            let slot = nbagent::eval::slot_for(&p, nbagent::config::setting::Routing::Bank, &lang.sentence, None);
            for pair in te.pairs.iter().take(rec.keyframes.len()) {
                let o = te.obs.iter().find(|o| o.step == pair.obs_step).unwrap();
                let pts = te.points(o);
                let v = g.voxelize(&pts, &o.rgb).unwrap().to_vec();
                let d = nbagent::eval::act(&p, &v, pair.proprio, &lang, slot).unwrap();
                coarse.push((bins.voxel_centre(d.voxel) - pair.action.position).length());
                for (k, &j) in js.iter().enumerate() {
                    let c = [0, 1, 2]
                        .map(|i| pair.action.position[i] + if j > 0.0 { rng.random_range(-j..j) } else { 0.0 });
                    let crop = GridSpec::around(c, p.cfg.c2f_extent as f32, p.cfg.grid).unwrap();
                    let fv = fg.voxelize_crop(crop, &pts, &o.rgb).unwrap().to_vec();
                    let d1 = nbagent::eval::act_level(&p, &fv, pair.proprio, &lang, slot, 1).unwrap();
                    let fb = ActionBins::new(GridSpec::new(crop.bounds, p.cfg.action_grid()).unwrap());
                    fine[k].push((fb.voxel_centre(d1.voxel) - pair.action.position).length());
                }
            }
        }
        println!("{} done", spec.name);
    }
    let med = |v: &mut Vec<f32>| {
        v.sort_by(f32::total_cmp);
        (v[v.len() / 2], v[v.len() * 3 / 4])
    };
    println!("coarse only: median/p75 {:?} cm over {}", med(&mut coarse), coarse.len());
    for (k, j) in js.iter().enumerate() {
        let (m, q) = med(&mut fine[k]);
        let within = |t: f32| fine[k].iter().filter(|&&x| x < t).count() as f32 / fine[k].len() as f32;
        println!(
            "fine, crop at target +- {j}: median {:.1} cm, p75 {:.1} cm, <1.5cm {:.2}, <3cm {:.2}",
            100.0 * m,
            100.0 * q,
            within(0.015),
            within(0.03)
        );
    }
}
