//! Voxelising one 128x128 front-camera frame of a typical scene (16,384 points) into 32^3 and
//! 100^3 grids. `cargo bench --bench voxel`. Peer (stack-notes): numpy's best scatter-mean,
//! 2.7 ms into 32^3 and 3.9 ms into 100^3 on this machine.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
mod common;

use common::front_cloud;
use nbagent::voxel::{GridSpec, VoxelGrid};
use std::hint::black_box;

fn voxelize(c: &mut Criterion) {
    let (points, rgb) = front_cloud();
    let mut g = c.benchmark_group("voxelize");
    g.throughput(Throughput::Elements(points.len() as u64));
    for size in [32usize, 100] {
        let mut grid = VoxelGrid::new(GridSpec::rlbench(size).expect("grid"));
        grid.voxelize(&points, &rgb).expect("voxelizes");
        eprintln!(
            "{size}^3: {} of {} points land in {} voxels",
            points.iter().filter(|p| !p[0].is_nan()).count(),
            points.len(),
            grid.occupied()
        );
        g.bench_function(format!("front_128x128_into_{size}^3"), |b| {
            b.iter(|| {
                let out = grid.voxelize(&points, &rgb).expect("voxelizes");
                black_box(out.len());
            })
        });
    }
    g.finish();
}

/// A training batch of 4: augment each sample's cloud and action (PerAct's SE(3) draw), then
/// voxelise it into a fresh-looking grid; the policy consumes a batch in tens of milliseconds.
fn augmented_batch(c: &mut Criterion) {
    use nbagent::sim::{KeyframeAction, Rotation, Vector};
    let (points, rgb) = front_cloud();
    let spec = GridSpec::rlbench(32).expect("grid");
    let mut grids: Vec<VoxelGrid> = (0..4).map(|_| VoxelGrid::new(spec)).collect();
    let action =
        KeyframeAction::new(Vector::new(0.2, 0.0, 0.9), Rotation::from_rotation_x(std::f32::consts::PI), true, false);
    let mut rng = nbagent::util::rng_for(0, "bench-augment");
    let mut cloud = points.clone();
    c.bench_function("batch/augment_and_voxelize_4_samples_32^3", |b| {
        b.iter(|| {
            for g in grids.iter_mut() {
                cloud.copy_from_slice(&points);
                let (a, _) = nbagent::data::augment::augment(&mut rng, &spec, &mut cloud, &action);
                black_box(a);
                black_box(g.voxelize(&cloud, &rgb).expect("voxelizes").len());
            }
        })
    });
}

criterion_group!(benches, voxelize, augmented_batch);
criterion_main!(benches);
