//! Training-step speed of the CPU default policy (`configs/model/cpu.toml`: 32^3 voxels in 512
//! patch tokens of 64, 77 language tokens, 128 latents x 128, 1 cross + 4 self-attention blocks of
//! 4 heads, decoder back to the 512 tokens), batch 4: forward + backward + LAMB, as
//! `nbagent train` runs it (data-parallel workers over single-threaded candle ops).
//! `cargo bench --bench policy`. Peer (stack-notes): PyTorch 2.15 (MKL) on this machine, the same
//! architecture with AdamW: 16.2 it/s on 2 threads, 10.6 on 1.
//!
//! `cpu_shipped_*` is the shipped preset (voxel skip, voxel convolution, local heads) on the
//! synthetic grid, where every voxel is occupied (the sparse convolution's worst case);
//! `cpu_shipped_scene_*` is the same on a real scene's grid; `cpu_shipped_scene_ssr_*` adds SSR's
//! loss at its `[ssr]` defaults (64 rays of one 64 x 64 ring view a sample, 24 samples a ray, the
//! head of width 64 and 3 blocks, the teacher's 112-channel semantic targets, GNFactor's joint
//! strategy): its time against `cpu_shipped_scene_*` is SSR's cost (the bar: at most +50%). The
//! teacher's maps are cached before training, so their cost is not in a step.
//!
//! Also times one forward pass of the paper-size model (100^3, 2048 x 512 latents, depth 6).
//!
//! On a GPU (a `--features cuda` build): criterion owns the command line, so the device comes
//! from the environment, `NBAGENT_DEVICE=cuda[:N]` (and `NBAGENT_PRECISION=bf16` for bf16
//! matmuls), as `--device` and `--precision` give it to `train` and `eval`. Then `device_step`
//! times a training step (forward, backward, LAMB) of the shipped CPU preset at batch 4 and of
//! the paper preset at batch 2 (the paper's batch, docs/gpu.md) on that
//! device; without the variable it is skipped.

mod common;

use criterion::{criterion_group, criterion_main, BatchSize, Criterion};
use nbagent::config::setting::load_model;
use nbagent::model::policy::Policy;
use nbagent::train::data::synthetic_samples;
use nbagent::train::step::batch_grads;
use nbagent::train::{Lamb, LambConfig};
use std::time::Instant;

fn train_step(c: &mut Criterion) {
    nbagent::util::set_compute_threads(1);
    nbagent::util::tune_allocator();
    let shipped = load_model("cpu").expect("cpu model");
    // `cpu_default_*` is the peer's architecture exactly, which has no per-voxel skip; the shipped
    // preset adds one with its convolution and the local heads, timed as `cpu_shipped_*` (on the
    // synthetic grid every voxel is occupied, the sparse convolution's worst case)
    let peer = shipped.peer();
    let scene = scene_grid(shipped.grid);
    let mut g = c.benchmark_group("train_step");
    g.sample_size(20);
    // `cpu_shipped_scene_*` is the shipped preset on a real scene's grid (a few percent of the
    // voxels occupied, as in training), the figure that training time follows
    let cases = [
        ("cpu_default", &peer, None, false),
        ("cpu_shipped", &shipped, None, false),
        ("cpu_shipped_scene", &shipped, Some(&scene), false),
        ("cpu_shipped_scene_ssr", &shipped, Some(&scene), true),
    ];
    let gnfactor = nbagent::strategy::gnfactor::GnFactor(nbagent::strategy::ssr::SsrOptions::default());
    for (name, cfg, grid, ssr) in cases {
        let mut policy = Policy::new(cfg, nbagent::model::perceiver::ModelKind::Plain, 0).expect("builds");
        if ssr {
            let nerf = nbagent::strategy::ssr::SsrOptions::default().nerf();
            policy = policy.with_ssr(nerf, 0).expect("a NeRF head");
        }
        eprintln!("{name}: {} parameters", policy.total_params());
        let mut opt = Lamb::new(&policy.map, LambConfig::default(), &|_| true).expect("optimiser");
        let mut batch = synthetic_samples(cfg.grid, cfg.lang_len, 4);
        if let Some(grid) = grid {
            for s in batch.iter_mut() {
                s.obs.voxels.copy_from_slice(grid);
            }
        }
        if ssr {
            let picks = ring_pixels(nbagent::strategy::ssr::SsrOptions::default().rays);
            for s in batch.iter_mut() {
                s.rays = Some(picks.clone());
            }
        }
        for workers in [1usize, 2] {
            g.bench_function(format!("{name}_batch4_threads{workers}"), |b| {
                opt.threads = workers;
                // the samples' copy (the harness's, as the peer's input tensors are made once)
                // is set up outside the timing; stacking them into the batch's tensors is timed
                b.iter_batched(
                    || batch.clone(),
                    |samples| {
                        let (grads, _) = batch_grads(
                            &policy,
                            &opt,
                            samples,
                            None,
                            workers,
                            if ssr { &gnfactor } else { &nbagent::strategy::joint::Joint },
                            None,
                            0,
                        )
                        .expect("step");
                        opt.step_with(&grads, 5e-4, 10.0).expect("lamb");
                    },
                    BatchSize::PerIteration,
                )
            });
        }
    }
    g.finish();
}

/// `n` pixels of the shipped ring's middle view (seeded), with grey colour targets and made-up
/// semantic ones: SSR's work per sample.
fn ring_pixels(n: usize) -> nbagent::train::data::RayPicks {
    use rand::Rng;
    let sim = nbagent::config::SimConfig::default_preset();
    let rig = nbagent::sim::CameraRig::from_config(&sim.cameras);
    let cam = &rig.views[rig.views.len() / 2];
    let view = nbagent::model::render::View {
        k: cam.intrinsics.matrix().concat().try_into().expect("3x3"),
        c2w: cam.pose.to_mat4().to_cols_array(),
    };
    let s = cam.intrinsics.width;
    let mut rng = nbagent::util::rng_for(0, "bench-ssr");
    let pixels = (0..n).map(|_| (rng.random_range(0..s) as u16, rng.random_range(0..s) as u16, [128u8; 3])).collect();
    let sem = (0..n * nbagent::teacher::cache::CHANNELS).map(|i| (i % 7) as f32 * 0.1).collect();
    nbagent::train::data::RayPicks { view, pixels, jitter: 1, sem }
}

/// The tabletop scene (table, gripper, 20 objects) as the front camera sees it, voxelised into
/// the workspace's `n`^3 grid (at 32^3, 1,133 of 32,768 voxels occupied).
fn scene_grid(n: usize) -> Vec<f32> {
    let (points, rgb) = common::front_cloud();
    let mut grid = nbagent::voxel::VoxelGrid::new(nbagent::voxel::GridSpec::rlbench(n).expect("grid"));
    let out = grid.voxelize(&points, &rgb).expect("voxelizes").to_vec();
    eprintln!("scene grid: {} of {} voxels occupied", grid.occupied(), n * n * n);
    out
}

fn paper_forward(_c: &mut Criterion) {
    let cfg = load_model("paper").expect("paper model");
    let t = Instant::now();
    let policy = Policy::new(&cfg, nbagent::model::perceiver::ModelKind::Plain, 0).expect("builds");
    let built = t.elapsed().as_secs_f64();
    let s = synthetic_samples(cfg.grid, cfg.lang_len, 1);
    let batch = nbagent::train::data::to_batch(s, &cfg, &candle_core::Device::Cpu).expect("batch");
    let t = Instant::now();
    let out = policy.forward(&batch.input, None, None).expect("forward");
    let fwd = t.elapsed().as_secs_f64();
    assert_eq!(out.translation.dims(), &[1, 100 * 100 * 100]);
    eprintln!(
        "paper model: {} parameters, built in {built:.1} s, one forward pass (batch 1, 100^3) in {fwd:.2} s",
        policy.total_params()
    );
}

/// A training step on `NBAGENT_DEVICE` (skipped when unset or `cpu`): the shipped preset at batch
/// 4 and the paper's at batch 2.
fn device_step(c: &mut Criterion) {
    let Ok(name) = std::env::var("NBAGENT_DEVICE") else { return };
    let spec: nbagent::device::DeviceSpec = name.parse().expect("NBAGENT_DEVICE");
    if spec == nbagent::device::DeviceSpec::Cpu {
        return;
    }
    let precision: nbagent::device::Precision =
        std::env::var("NBAGENT_PRECISION").unwrap_or_else(|_| "f32".into()).parse().expect("NBAGENT_PRECISION");
    nbagent::device::select(spec, precision).expect("the device opens");
    let mut g = c.benchmark_group("device_step");
    g.sample_size(10);
    for (preset, b) in [("cpu", 4usize), ("paper", 2)] {
        let cfg = load_model(preset).expect("preset");
        let policy = Policy::new(&cfg, nbagent::model::perceiver::ModelKind::Plain, 0).expect("builds");
        let mut opt = Lamb::new(&policy.map, LambConfig::default(), &|_| true).expect("optimiser");
        let batch = synthetic_samples(cfg.grid, cfg.lang_len, b);
        eprintln!("{preset} on {name} ({precision:?}): {} parameters, batch {b}", policy.total_params());
        g.bench_function(format!("{preset}_batch{b}_{name}_{precision:?}"), |bn| {
            bn.iter_batched(
                || batch.clone(),
                |samples| {
                    let (grads, _) =
                        batch_grads(&policy, &opt, samples, None, 1, &nbagent::strategy::joint::Joint, None, 0)
                            .expect("step");
                    opt.step_with(&grads, 5e-4, 10.0).expect("lamb");
                    // the step's kernels have run when its weights can be read back
                    policy.vars()[0].1.as_tensor().sum_all().and_then(|s| s.to_scalar::<f32>()).expect("sync");
                },
                BatchSize::PerIteration,
            )
        });
    }
    g.finish();
}

criterion_group!(benches, train_step, paper_forward, device_step);
criterion_main!(benches);
