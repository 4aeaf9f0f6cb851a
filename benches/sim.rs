//! Simulator hot paths: rendering one front-camera frame and stepping physics, on the typical
//! scene (table, gripper, 20 objects). `cargo bench --bench sim`.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use nbagent::config::SimConfig;
use nbagent::sim::{scene, CameraRig, Frame, Pose, Renderer, Rotation, Vector, World, TABLE_TOP_Z};
use std::hint::black_box;

fn typical_world() -> (World, SimConfig) {
    let cfg = SimConfig::default_preset();
    let mut world = World::new(&cfg);
    let spec = scene::lookup("tabletop").expect("tabletop scene");
    spec.build_into(&mut world, &mut nbagent::util::rng_for(0, "bench"), 0, 60).expect("builds");
    (world, cfg)
}

fn render(c: &mut Criterion) {
    let (world, cfg) = typical_world();
    let rig = CameraRig::from_config(&cfg.cameras);
    let mut renderer = Renderer::new();
    let mut frame = Frame::new(cfg.cameras.width, cfg.cameras.height);
    let mut g = c.benchmark_group("render");
    g.throughput(Throughput::Elements((cfg.cameras.width * cfg.cameras.height) as u64));
    g.bench_function("front_128x128_rgb_depth_seg", |b| {
        b.iter(|| {
            renderer.render(&world, &rig.front, &mut frame);
            black_box(&frame.depth);
        })
    });
    g.finish();
}

fn physics(c: &mut Criterion) {
    let (mut world, _) = typical_world();
    let mut g = c.benchmark_group("physics");
    g.throughput(Throughput::Elements(1));
    let mut t = 0.0f32;
    g.bench_function("step_tabletop_gripper_moving", |b| {
        b.iter(|| {
            // the gripper sweeps a circle just above the table, pushing objects as it goes
            t += 1.0 / 120.0;
            let p = Vector::new(0.2 + 0.3 * (0.5 * t).cos(), 0.3 * (0.5 * t).sin(), TABLE_TOP_Z + 0.04);
            world.gripper.target = Pose::from_parts(p, Rotation::from_rotation_x(std::f32::consts::PI));
            world.step();
        })
    });
    g.finish();
}

criterion_group!(benches, render, physics);
criterion_main!(benches);
