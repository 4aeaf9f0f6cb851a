//! N training steps (forward + backward + LAMB) of the peer config (`cpu` without the voxel
//! skip), batch 4, for `perf record`: `cargo run --release --example step_speed -- [steps] [workers]
//! [voxel_skip]`. Prints each step's time, then the median and the best. The profile shares in the
//! README's Benchmarks are from `perf record target/release/examples/step_speed 50 1`.
use nbagent::config::setting::load_model;
use nbagent::lang::Encoded;
use nbagent::model::policy::Policy;
use nbagent::train::data::Sample;
use nbagent::train::run::batch_grads;
use nbagent::train::{Lamb, LambConfig};
use nbagent::voxel::{DiscreteAction, CHANNELS};
use rand::Rng;
use std::sync::Arc;
use std::time::Instant;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let n: usize = args.get(1).map(|s| s.parse().unwrap()).unwrap_or(50);
    let workers: usize = args.get(2).map(|s| s.parse().unwrap()).unwrap_or(1);
    let skip: usize = args.get(3).map(|s| s.parse().unwrap()).unwrap_or(0);
    nbagent::util::set_compute_threads(1);
    nbagent::util::tune_allocator();
    let mut cfg = load_model("cpu").unwrap();
    cfg.voxel_skip = skip;
    let policy = Policy::new(&cfg, false, 0).unwrap();
    let mut opt = Lamb::new(&policy.map, LambConfig::default(), &|_| true).unwrap();
    opt.threads = workers;
    let mut rng = nbagent::util::rng_for(0, "bench-policy");
    let grid = cfg.grid;
    let batch: Vec<Sample> = (0..4)
        .map(|i| Sample {
            skill: i % 2,
            voxels: (0..CHANNELS * grid * grid * grid).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
            proprio: [1.0, 0.04, 0.04, 0.5],
            lang: Arc::new(Encoded {
                tokens: (0..cfg.lang_len * 384).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
                mask: vec![1.0; cfg.lang_len],
                sentence: vec![0.05; 384],
                n_tokens: cfg.lang_len,
            }),
            target: DiscreteAction {
                voxel: [i * 3 % grid, 5, 7],
                rotation: [0, 36, 71],
                gripper_open: i % 2 == 0,
                ignore_collisions: false,
            },
            memory: false,
            fine: None,
        })
        .collect();
    let mut times = vec![];
    for _ in 0..n {
        let t = Instant::now();
        let (grads, _) =
            batch_grads(&policy, &opt, batch.clone(), None, workers, &nbagent::strategy::joint::Joint, None).unwrap();
        opt.step_with(&grads, 5e-4, 10.0).unwrap();
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    println!("{:?}", times.iter().map(|t| *t as u32).collect::<Vec<_>>());
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    println!("median {:.1} ms, min {:.1} ms", times[n / 2], times[0]);
}
