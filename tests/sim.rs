//! Simulator core: grasping, joints, camera depth and point clouds, the executor, determinism.

use nbagent::config::SimConfig;
use nbagent::sim::executor::actuate;
use nbagent::sim::scene;
use nbagent::sim::{
    Camera, Control, ExecError, ExecOutcome, Executor, Frame, Intrinsics, KeyframeAction, Pose, Renderer, Rotation,
    Vector, World, TABLE_TOP_Z,
};
use rapier3d::prelude::*;
use std::f32::consts::{FRAC_PI_2, PI};

fn top_down(yaw: f32) -> Rotation {
    Rotation::from_rotation_z(yaw) * Rotation::from_rotation_x(PI)
}

fn run(world: &mut World, a: KeyframeAction) -> ExecOutcome {
    Executor::execute(world, &a, &mut |_| Control::Continue).expect("action executes")
}

fn add_box(world: &mut World, name: &str, center: Vector, half: Vector, graspable: bool) -> RigidBodyHandle {
    world.add_object(
        name,
        Pose::from_translation(center),
        ColliderBuilder::cuboid(half.x, half.y, half.z).density(400.0).friction(0.9),
        [200, 40, 40],
        graspable,
    )
}

#[test]
fn gripper_grasps_lifts_and_releases_a_box() {
    let cfg = SimConfig::default_preset();
    let mut world = World::new(&cfg);
    let half = Vector::new(0.02, 0.02, 0.03);
    let b = add_box(&mut world, "box", Vector::new(0.3, 0.1, TABLE_TOP_Z + half.z), half, true);
    for _ in 0..30 {
        world.step();
    }
    let z0 = world.body_pose(b).translation.z;
    let grasp_z = z0 + 0.01;
    run(&mut world, KeyframeAction::new(Vector::new(0.3, 0.1, grasp_z + 0.12), top_down(0.0), true, false));
    run(&mut world, KeyframeAction::new(Vector::new(0.3, 0.1, grasp_z), top_down(0.0), true, false));
    run(&mut world, KeyframeAction::new(Vector::new(0.3, 0.1, grasp_z), top_down(0.0), false, false));
    assert!(world.gripper.is_grasping(b), "box attached on close");
    // the fingers stop on the box's faces (2 cm half width), not fully closed
    assert!((world.gripper.opening - 0.02).abs() < 0.003, "finger opening {}", world.gripper.opening);
    run(&mut world, KeyframeAction::new(Vector::new(0.35, 0.0, grasp_z + 0.25), top_down(0.3), false, false));
    let lifted = world.body_pose(b).translation;
    assert!((lifted.z - (z0 + 0.25)).abs() < 0.01, "box lifted with the gripper: z {} vs {}", lifted.z, z0 + 0.25);
    assert!((lifted.x - 0.35).abs() < 0.01 && lifted.y.abs() < 0.01, "box carried along: {lifted:?}");
    run(&mut world, KeyframeAction::new(Vector::new(0.35, 0.0, grasp_z + 0.25), top_down(0.3), true, false));
    assert!(!world.gripper.is_grasping(b));
    for _ in 0..240 {
        world.step();
    }
    let dropped = world.body_pose(b).translation;
    assert!(dropped.z < TABLE_TOP_Z + 0.1, "released box fell back to the table: {dropped:?}");
    assert!(dropped.z > TABLE_TOP_Z, "and rests on it, not through it: {dropped:?}");
}

#[test]
fn closing_on_nothing_closes_fully_and_grasps_nothing() {
    let cfg = SimConfig::default_preset();
    let mut world = World::new(&cfg);
    assert_eq!(actuate(&mut world, false, &mut |_| Control::Continue), ExecOutcome::Completed);
    assert_eq!(world.gripper.opening, 0.0);
    assert!(world.gripper.grasps.is_empty());
}

#[test]
fn drawer_on_prismatic_joint_opens_when_pulled() {
    let cfg = SimConfig::default_preset();
    let mut world = World::new(&cfg);
    let (cx, cz) = (0.05, TABLE_TOP_Z + 0.15);
    let cabinet = world.add_body(RigidBodyBuilder::fixed().translation(Vector::new(cx - 0.16, 0.0, cz)));
    world.add_part(cabinet, "cabinet/body", ColliderBuilder::cuboid(0.05, 0.16, 0.15), [90, 90, 140]);
    let drawer = world.add_body(RigidBodyBuilder::dynamic().translation(Vector::new(cx, 0.0, cz)));
    world.add_part(drawer, "cabinet/drawer", ColliderBuilder::cuboid(0.1, 0.15, 0.05).density(200.0), [150, 150, 200]);
    world.add_part(
        drawer,
        "cabinet/handle",
        ColliderBuilder::cuboid(0.01, 0.06, 0.01).translation(Vector::new(0.13, 0.0, 0.0)),
        [40, 40, 40],
    );
    world.graspable.push(drawer);
    let joint = PrismaticJointBuilder::new(Vector::X)
        .local_anchor1(Vector::new(0.16, 0.0, 0.0))
        .local_anchor2(Vector::ZERO)
        .limits([0.0, 0.25]);
    world.physics.insert_impulse_joint(cabinet, drawer, joint);
    world.step();
    let start_x = world.body_pose(drawer).translation.x;
    // facing the handle: local z -> world -x, fingers closing vertically (local y -> world z)
    let rot = Rotation::from_mat3(&rapier3d::glamx::Mat3::from_cols(-Vector::Y, Vector::Z, -Vector::X));
    let handle_x = cx + 0.13;
    run(&mut world, KeyframeAction::new(Vector::new(handle_x + 0.12, 0.0, cz), rot, true, false));
    run(&mut world, KeyframeAction::new(Vector::new(handle_x, 0.0, cz), rot, true, false));
    run(&mut world, KeyframeAction::new(Vector::new(handle_x, 0.0, cz), rot, false, false));
    assert!(world.gripper.is_grasping(drawer), "handle grasped");
    run(&mut world, KeyframeAction::new(Vector::new(handle_x + 0.2, 0.0, cz), rot, false, true));
    let opened = world.body_pose(drawer).translation.x - start_x;
    assert!(opened > 0.18 && opened < 0.21, "drawer slid out by {opened} m");
    // the joint keeps it on its axis
    let p = world.body_pose(drawer).translation;
    assert!(p.y.abs() < 0.005 && (p.z - cz).abs() < 0.005, "drawer left its axis: {p:?}");
    run(&mut world, KeyframeAction::new(Vector::new(handle_x + 0.2, 0.0, cz), rot, true, true));
    run(&mut world, KeyframeAction::new(Vector::new(handle_x + 0.5, 0.0, cz), rot, true, true));
    let limit = world.body_pose(drawer).translation.x - start_x;
    assert!(limit <= 0.2501, "joint limit holds: {limit}");
}

fn down_camera(height: f32, size: usize) -> Camera {
    Camera::look_at(
        "down",
        Vector::new(0.2, 0.0, TABLE_TOP_Z + height),
        Vector::new(0.2, 0.0, TABLE_TOP_Z),
        Intrinsics::from_fov(size, size, 60.0),
    )
}

#[test]
fn depth_of_a_plane_at_known_distance_is_exact() {
    let cfg = SimConfig::default_preset();
    let mut world = World::new(&cfg);
    // move the gripper out of the way
    world.gripper.target = Pose::from_translation(Vector::new(0.2, 0.0, 3.0));
    world.step();
    for d in [0.3f32, 0.5, 0.77] {
        let cam = down_camera(d, 64);
        let mut frame = Frame::new(64, 64);
        Renderer::new().render(&world, &cam, &mut frame);
        let table = world.part_by_name("table/top").unwrap().0;
        let mut n = 0;
        for (i, &z) in frame.depth.iter().enumerate() {
            assert_eq!(frame.seg[i], table, "pixel {i} sees the table top");
            assert!((z - d).abs() < 1e-3, "depth {z} at pixel {i}, expected {d}");
            n += 1;
        }
        assert_eq!(n, 64 * 64);
    }
}

#[test]
fn point_cloud_of_the_table_lies_on_it() {
    let cfg = SimConfig::default_preset();
    let mut world = World::new(&cfg);
    world.gripper.target = Pose::from_translation(Vector::new(0.2, 0.0, 3.0));
    world.step();
    // an oblique view: the depth varies across the image, the points must not
    let cam = Camera::look_at(
        "oblique",
        Vector::new(1.0, 0.4, TABLE_TOP_Z + 0.6),
        Vector::new(0.2, 0.0, TABLE_TOP_Z),
        Intrinsics::from_fov(96, 96, 55.0),
    );
    let mut frame = Frame::new(96, 96);
    Renderer::new().render(&world, &cam, &mut frame);
    let table = world.part_by_name("table/top").unwrap().0;
    let points = cam.world_points(&frame);
    let mut on_table = 0;
    let (mut dmin, mut dmax) = (f32::MAX, 0.0f32);
    for (i, p) in points.iter().enumerate() {
        if frame.seg[i] == table {
            on_table += 1;
            assert!((p[2] - TABLE_TOP_Z).abs() < 1e-3, "point {p:?} off the table plane");
            dmin = dmin.min(frame.depth[i]);
            dmax = dmax.max(frame.depth[i]);
        }
    }
    assert!(on_table > 96 * 96 / 2, "most pixels see the table: {on_table}");
    assert!(dmax - dmin > 0.2, "the view is oblique: depth spans {dmin}..{dmax}");
}

#[test]
fn rasterised_depth_matches_rapier_ray_casts() {
    let cfg = SimConfig::default_preset();
    let mut world = World::new(&cfg);
    let spec = scene::lookup("tabletop").unwrap();
    spec.build_into(&mut world, &mut nbagent::util::rng_for(3, "test"), 0, 30).unwrap();
    let rig = nbagent::sim::CameraRig::from_config(&cfg.cameras);
    let cam = &rig.front;
    let mut frame = Frame::new(128, 128);
    Renderer::new().render(&world, cam, &mut frame);
    let qp = world.physics.query_pipeline_with_filter(QueryFilter::default().exclude_sensors());
    let optical = cam.pose.rotation * Vector::Z;
    let (mut agree, mut both) = (0, 0);
    for v in 0..128 {
        for u in 0..128 {
            let dir = cam.ray_dir(u, v);
            let ray = Ray::new(cam.pose.translation, dir);
            let Some((h, toi)) = qp.cast_ray(&ray, 20.0, true) else {
                continue;
            };
            let i = v * 128 + u;
            let ray_depth = toi * dir.dot(optical);
            let seg = world.physics.colliders[h].user_data as u16;
            both += 1;
            if (frame.depth[i] - ray_depth).abs() < 1e-3 && frame.seg[i] == seg {
                agree += 1;
            }
        }
    }
    assert!(both > 128 * 128 * 3 / 4, "rays hit the scene: {both}");
    let frac = agree as f32 / both as f32;
    // disagreements are silhouette pixels and the facets of balls and cylinders
    eprintln!("raster vs ray cast: {agree}/{both} pixels agree");
    assert!(frac > 0.97, "raster vs ray cast agreement {frac}");
}

#[test]
fn target_outside_workspace_is_refused() {
    let cfg = SimConfig::default_preset();
    let mut world = World::new(&cfg);
    let a = KeyframeAction::new(Vector::new(0.2, 0.0, 0.3), top_down(0.0), true, false);
    let err = Executor::execute(&mut world, &a, &mut |_| Control::Continue).unwrap_err();
    assert!(matches!(err, ExecError::OutOfWorkspace(_)), "{err}");
    assert!(err.to_string().contains("outside the workspace"));
}

#[test]
fn blocked_straight_path_lifts_over_the_wall() {
    let cfg = SimConfig::default_preset();
    let mut world = World::new(&cfg);
    let wall = world.add_body(RigidBodyBuilder::fixed().translation(Vector::new(0.25, 0.0, TABLE_TOP_Z + 0.15)));
    world.add_part(wall, "wall", ColliderBuilder::cuboid(0.01, 0.3, 0.15), [100, 100, 100]);
    world.step();
    let z = TABLE_TOP_Z + 0.1;
    run(&mut world, KeyframeAction::new(Vector::new(0.1, 0.0, z), top_down(0.0), true, false));
    let wall_collider = world.part_by_name("wall").unwrap().1.collider;
    let fingers = world.gripper.fingers;
    let palm = world.gripper.palm;
    let mut touched = false;
    let out = Executor::execute(
        &mut world,
        &KeyframeAction::new(Vector::new(0.4, 0.0, z), top_down(0.0), true, false),
        &mut |w: &mut World| {
            let wc = &w.physics.colliders[wall_collider];
            for h in fingers.iter().chain(std::iter::once(&palm)) {
                let c = &w.physics.colliders[*h];
                if rapier3d::parry::query::intersection_test(c.position(), c.shape(), wc.position(), wc.shape())
                    .map(|i| i.intersecting)
                    .unwrap_or(false)
                {
                    touched = true;
                }
            }
            Control::Continue
        },
    )
    .unwrap();
    assert_eq!(out, ExecOutcome::Completed);
    assert!(!touched, "the gripper passed through the wall");
    let p = world.gripper.pose(&world.physics).translation;
    assert!((p - Vector::new(0.4, 0.0, z)).length() < 1e-4, "reached the target: {p:?}");
    // ignore_collisions = 1 goes straight through contact, but not through fixed geometry
    let err = Executor::execute(
        &mut world,
        &KeyframeAction::new(Vector::new(0.1, 0.0, z), top_down(0.0), true, true),
        &mut |_| Control::Continue,
    )
    .unwrap_err();
    assert!(matches!(&err, ExecError::Blocked { obstacle, .. } if obstacle == "wall"), "{err}");
}

#[test]
fn ignore_collisions_pushes_movable_objects_aside() {
    let cfg = SimConfig::default_preset();
    let mut world = World::new(&cfg);
    let half = Vector::new(0.03, 0.03, 0.03);
    let b = add_box(&mut world, "crate", Vector::new(0.3, 0.0, TABLE_TOP_Z + half.z), half, false);
    let z = TABLE_TOP_Z + 0.04;
    run(&mut world, KeyframeAction::new(Vector::new(0.15, 0.0, z), top_down(0.0), false, false));
    let before = world.body_pose(b).translation;
    // straight through the box's place: the planner would lift over it, ignore_collisions pushes it
    run(&mut world, KeyframeAction::new(Vector::new(0.45, 0.0, z), top_down(0.0), false, true));
    for _ in 0..60 {
        world.step();
    }
    let after = world.body_pose(b).translation;
    assert!(after.x > before.x + 0.1, "box pushed along: {before:?} -> {after:?}");
}

#[test]
fn enclosed_target_reports_blocked() {
    let cfg = SimConfig::default_preset();
    let mut world = World::new(&cfg);
    // a closed box on the table; the target is inside it
    let b = world.add_body(RigidBodyBuilder::fixed().translation(Vector::new(0.3, 0.0, TABLE_TOP_Z + 0.15)));
    for (name, half, off) in [
        ("crate/top", Vector::new(0.15, 0.15, 0.01), Vector::new(0.0, 0.0, 0.14)),
        ("crate/front", Vector::new(0.01, 0.15, 0.15), Vector::new(0.14, 0.0, 0.0)),
        ("crate/back", Vector::new(0.01, 0.15, 0.15), Vector::new(-0.14, 0.0, 0.0)),
        ("crate/left", Vector::new(0.15, 0.01, 0.15), Vector::new(0.0, 0.14, 0.0)),
        ("crate/right", Vector::new(0.15, 0.01, 0.15), Vector::new(0.0, -0.14, 0.0)),
    ] {
        world.add_part(b, name, ColliderBuilder::cuboid(half.x, half.y, half.z).translation(off), [90, 60, 30]);
    }
    world.step();
    let a = KeyframeAction::new(Vector::new(0.3, 0.0, TABLE_TOP_Z + 0.1), top_down(0.0), true, false);
    let err = Executor::execute(&mut world, &a, &mut |_| Control::Continue).unwrap_err();
    match &err {
        ExecError::Blocked { obstacle, .. } => assert!(obstacle.starts_with("crate/"), "{err}"),
        other => panic!("expected Blocked, got {other}"),
    }
    assert!(err.to_string().contains("blocked by `crate/"), "{err}");
}

#[test]
fn observer_stop_ends_the_motion_early() {
    let cfg = SimConfig::default_preset();
    let mut world = World::new(&cfg);
    let mut n = 0;
    let out = Executor::execute(
        &mut world,
        &KeyframeAction::new(Vector::new(0.5, 0.3, 1.0), top_down(FRAC_PI_2), true, false),
        &mut |_| {
            n += 1;
            if n == 5 {
                Control::Stop
            } else {
                Control::Continue
            }
        },
    )
    .unwrap();
    assert_eq!(out, ExecOutcome::Stopped);
    assert_eq!(n, 5);
}

fn episode_bits(seed: u64) -> (Vec<u32>, Vec<u8>, Vec<u32>) {
    let cfg = SimConfig::default_preset();
    let mut world = World::new(&cfg);
    let spec = scene::lookup("tabletop").unwrap();
    spec.build_into(&mut world, &mut nbagent::util::rng_for(seed, "scene/tabletop"), 0, 20).unwrap();
    // sweep the gripper through the clutter so that it pushes things
    for (x, y) in [(0.0, -0.3), (0.5, 0.3), (0.1, 0.2)] {
        let a = KeyframeAction::new(Vector::new(x, y, TABLE_TOP_Z + 0.03), top_down(x), true, true);
        Executor::execute(&mut world, &a, &mut |_| Control::Continue).unwrap();
    }
    let rig = nbagent::sim::CameraRig::from_config(&cfg.cameras);
    let mut frame = Frame::new(128, 128);
    Renderer::new().render(&world, &rig.front, &mut frame);
    (world.state_bits(), frame.rgb, frame.depth.iter().map(|d| d.to_bits()).collect())
}

#[test]
fn same_seed_gives_bit_identical_states_and_images() {
    let a = episode_bits(11);
    let b = episode_bits(11);
    assert_eq!(a.0, b.0, "physics state bits");
    assert_eq!(a.1, b.1, "rgb bytes");
    assert_eq!(a.2, b.2, "depth bits");
    let c = episode_bits(12);
    assert_ne!(a.0, c.0, "another seed gives another scene");
}

/// Every expert of both suites, quantised as a 32^3 voxel policy would act (voxel-centre targets
/// at a random grid alignment, 5-degree rotation bins), still succeeds on at least 10 of 12 test
/// seeds: the tasks leave more clearance than half a voxel (1.6 cm) wherever a target meets
/// geometry. (Measured over 40 seeds with `diagnostics/quantised_experts.rs`: 85-100% per skill,
/// docs/simulator.md.)
#[test]
fn every_expert_survives_32_cubed_quantisation() {
    use rand::{Rng, SeedableRng};
    let cfg = nbagent::config::SimConfig::default_preset();
    let voxel = 1.0 / 32.0;
    let mut report = Vec::new();
    for spec in nbagent::sim::tasks::ALL.iter() {
        let mut ok = 0;
        for e in 0..12u64 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(e);
            let offset: [f32; 3] = std::array::from_fn(|_| rng.random_range(0.0..voxel));
            let mut ep = spec.episode(&cfg, 1_000_000 + e, e as usize % spec.variations).unwrap();
            ok += nbagent::voxel::action::quantised_expert(&mut ep, voxel, offset).success as usize;
        }
        report.push((spec.name, ok));
    }
    assert_eq!(report.len(), 22);
    assert!(report.iter().all(|&(_, ok)| ok >= 10), "quantised expert successes of 12: {report:?}");
}

/// A compliant part (a broom's bristles) passes through fixed geometry but not through movable
/// things: dropped on the table it falls through it; dropped on a resting box it lands on the box.
/// The executor's path check agrees with the simulation: the bristles do not block a path into
/// the table.
#[test]
fn compliant_parts_pass_fixed_geometry_only() {
    let cfg = SimConfig::default_preset();
    let mut world = World::new(&cfg);
    let half = 0.02;
    let compliant_cube = |world: &mut World, name: &str, at: Vector| {
        let b = world.add_body(RigidBodyBuilder::dynamic().pose(Pose::from_translation(at)));
        world.add_compliant_part(b, name, ColliderBuilder::cuboid(half, half, half).density(300.0), [200, 200, 100]);
        b
    };
    let free = compliant_cube(&mut world, "free", Vector::new(0.3, -0.2, TABLE_TOP_Z + 0.05));
    let base = add_box(&mut world, "base", Vector::new(0.3, 0.2, TABLE_TOP_Z + half), Vector::splat(half), false);
    let on_box = compliant_cube(&mut world, "on_box", Vector::new(0.3, 0.2, TABLE_TOP_Z + 4.0 * half));
    for _ in 0..120 {
        world.step();
    }
    let z_free = world.body_pose(free).translation.z;
    assert!(z_free < TABLE_TOP_Z - half, "the compliant cube fell through the table: z {z_free}");
    let z_base = world.body_pose(base).translation.z;
    let z_on = world.body_pose(on_box).translation.z;
    assert!((z_on - (z_base + 2.0 * half)).abs() < 0.005, "it rests on the box: {z_on} vs box {z_base}");
    // held by the gripper (picked off a box), the compliant cube does not block a path that
    // takes it 5 mm into the table: the executor's check follows the simulation's groups
    let mut w2 = World::new(&cfg);
    add_box(&mut w2, "support", Vector::new(0.3, 0.0, TABLE_TOP_Z + half), Vector::splat(half), false);
    let held = compliant_cube(&mut w2, "held", Vector::new(0.3, 0.0, TABLE_TOP_Z + 3.0 * half + 0.002));
    w2.graspable.push(held);
    for _ in 0..30 {
        w2.step();
    }
    let z0 = w2.body_pose(held).translation.z;
    let grasp = Vector::new(0.3, 0.0, z0 + 0.01);
    run(&mut w2, KeyframeAction::new(grasp + Vector::new(0.0, 0.0, 0.12), top_down(0.0), true, false));
    run(&mut w2, KeyframeAction::new(grasp, top_down(0.0), true, false));
    run(&mut w2, KeyframeAction::new(grasp, top_down(0.0), false, false));
    assert!(w2.gripper.is_grasping(held), "the compliant cube is held");
    let over = Vector::new(0.3, -0.15, grasp.z + 0.1);
    run(&mut w2, KeyframeAction::new(over, top_down(0.0), false, false));
    let tcp_above_cube = over.z - w2.body_pose(held).translation.z;
    let down = Vector::new(0.3, -0.15, TABLE_TOP_Z + half - 0.005 + tcp_above_cube);
    let r =
        Executor::execute(&mut w2, &KeyframeAction::new(down, top_down(0.0), false, false), &mut |_| Control::Continue);
    assert!(r.is_ok(), "the held compliant cube does not block the path: {r:?}");
    let z = w2.body_pose(held).translation.z;
    assert!(z < TABLE_TOP_Z + half - 0.003, "and it went into the table: z {z}");
}
