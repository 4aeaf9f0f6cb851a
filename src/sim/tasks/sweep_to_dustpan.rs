//! sweep_to_dustpan_of_size (Living Room 10): five bits of dirt lie between two dustpans, a
//! tall one and a short one; sweep the dirt into the named pan with the broom. Success: all
//! five inside that pan's sensor (RLBench). Variations: tall, short. Expert: grasp the broom's
//! handle, lift it (turning it to face the pan), put its head down behind the dirt, sweep in
//! two strokes, lift away.
//!
//! Sized for a 32^3 voxel policy, whose keyframes land up to half a voxel (1.6 cm) from the
//! expert's: the broom stands on its head with the handle rising at 30 degrees (gripped 8 cm
//! above the table, not at it), the head sweeps 1.8 cm above the table with compliant
//! bristles below it that reach into the table and touch only movable things
//! (`World::add_compliant_part`), the dirt is 2.4 cm cubes on a jittered grid, and the pans are
//! wide and deep enough for the head and the dirt it pushes.

use super::common::{at, fill, fixed_boxes, place_base, top_down};
use super::Task;
use crate::sim::executor::KeyframeAction;
use crate::sim::world::World;
use crate::sim::{Pose, Rotation, Vector};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

const TEMPLATES: [&str; 4] = [
    "sweep dirt to the %s dustpan",
    "sweep the dirt up into the %s dustpan",
    "use the broom to brush the dirt into the %s dustpan",
    "clean up the dirt with the %s pan",
];
pub const SIZES: [&str; 2] = ["tall", "short"];
/// Pans along the base's y: tall at +y, short at -y; wall heights.
const PAN_Y: [f32; 2] = [0.2, -0.2];
const PAN_WALL: [f32; 2] = [0.08, 0.03];
const PAN_HX: f32 = 0.09;
const PAN_DEPTH: f32 = 0.12;
/// Broom head (half x, half y, half z), its bristles' half height below it, and the handle
/// (half length, half thickness, rise).
const HEAD: [f32; 3] = [0.065, 0.015, 0.012];
const BRISTLES: f32 = 0.017;
const HANDLE_HL: f32 = 0.1;
const HANDLE_HT: f32 = 0.006;
const HANDLE_RISE: f32 = std::f32::consts::FRAC_PI_6;
/// Where the hand holds the handle, along it from the head.
const GRIP_ALONG: f32 = 0.12;
/// The head's bottom above the table while sweeping.
const SWEEP_Z: f32 = 0.03;
const DIRT: f32 = 0.013;
/// The dirt's grid (base x, y): a row of three behind a row of two, 3.4 / 3.6 cm apart.
const DIRT_AT: [[f32; 2]; 5] = [[-0.034, -0.018], [0.0, -0.018], [0.034, -0.018], [-0.017, 0.018], [0.017, 0.018]];

pub struct SweepToDustpan {
    base: Pose,
    broom: RigidBodyHandle,
    dirt: Vec<RigidBodyHandle>,
    sensor: ColliderHandle,
    variation: usize,
}

fn add_pan(world: &mut World, base: &Pose, i: usize) -> ColliderHandle {
    // open towards the dirt (the base's origin), walls on the three other sides
    let s = PAN_Y[i].signum();
    let y0 = PAN_Y[i]; // the opening's y
    let back = y0 + s * PAN_DEPTH;
    let h = PAN_WALL[i];
    let mid = y0 + s * PAN_DEPTH / 2.0;
    let name = format!("{}_dustpan", SIZES[i]);
    let body = fixed_boxes(
        world,
        &name,
        *base,
        &[
            ("back", [PAN_HX + 0.005, 0.005, h / 2.0], [0.0, back, h / 2.0]),
            ("side_a", [0.005, PAN_DEPTH / 2.0, h / 2.0], [PAN_HX, mid, h / 2.0]),
            ("side_b", [0.005, PAN_DEPTH / 2.0, h / 2.0], [-PAN_HX, mid, h / 2.0]),
        ],
        if i == 0 { [40, 90, 170] } else { [200, 120, 30] },
    );
    world.add_sensor(
        body,
        &format!("{name}/success"),
        ColliderBuilder::cuboid(PAN_HX - 0.005, PAN_DEPTH / 2.0 - 0.005, 0.03).translation(Vector::new(0.0, mid, 0.03)),
    )
}

pub fn build(world: &mut World, rng: &mut ChaCha8Rng, variation: usize) -> Box<dyn Task> {
    let base = place_base(rng, (0.0, 0.2), (-0.05, 0.05), std::f32::consts::FRAC_PI_8);
    let sensors: Vec<_> = (0..2).map(|i| add_pan(world, &base, i)).collect();
    // the broom stands in front of the dirt (+x), head along x, handle rising towards +y
    let broom_pose = base * Pose::from_translation(Vector::new(0.2, -0.08, 0.0));
    let broom = world.add_body(RigidBodyBuilder::dynamic().pose(broom_pose));
    world.add_part(
        broom,
        "broom/head",
        ColliderBuilder::cuboid(HEAD[0], HEAD[1], HEAD[2])
            .translation(Vector::new(0.0, 0.0, HEAD[2]))
            .density(1500.0)
            .friction(0.6),
        [190, 150, 60],
    );
    world.add_compliant_part(
        broom,
        "broom/bristles",
        ColliderBuilder::cuboid(HEAD[0], HEAD[1] * 0.8, BRISTLES)
            .translation(Vector::new(0.0, 0.0, -BRISTLES))
            .density(100.0)
            .friction(0.4),
        [225, 200, 120],
    );
    let (c, sn) = (HANDLE_RISE.cos(), HANDLE_RISE.sin());
    world.add_part(
        broom,
        "broom/handle",
        ColliderBuilder::cuboid(HANDLE_HT, HANDLE_HL, HANDLE_HT)
            .translation(Vector::new(0.0, HEAD[1] + HANDLE_HL * c, 2.0 * HEAD[2] + HANDLE_HL * sn))
            .rotation(Vector::new(HANDLE_RISE, 0.0, 0.0))
            .density(200.0),
        [120, 80, 40],
    );
    world.graspable.push(broom);
    let mut dirt = Vec::new();
    for (i, [x, y]) in DIRT_AT.iter().enumerate() {
        let j = [rng.random_range(-0.0015..0.0015), rng.random_range(-0.0015..0.0015)];
        let p = at(&base, [x + j[0], y + j[1], DIRT + 0.0005]);
        let yaw = rng.random_range(-0.2..0.2f32);
        dirt.push(world.add_object(
            &format!("dirt{i}"),
            Pose::from_parts(p, Rotation::from_rotation_z(yaw)),
            ColliderBuilder::cuboid(DIRT, DIRT, DIRT).density(300.0).friction(0.5),
            [70, 50, 35],
            false,
        ));
    }
    Box::new(SweepToDustpan { base, broom, dirt, sensor: sensors[variation], variation })
}

impl Task for SweepToDustpan {
    fn instructions(&self) -> Vec<String> {
        fill(&TEMPLATES, SIZES[self.variation])
    }

    fn success(&mut self, world: &World) -> bool {
        self.dirt.iter().all(|d| world.detected(self.sensor, *d))
    }

    fn expert(&self, world: &World) -> Vec<KeyframeAction> {
        let b = world.body_pose(self.broom);
        // hold the handle GRIP_ALONG from the head, fingers across it (broom x)
        let (c, sn) = (HANDLE_RISE.cos(), HANDLE_RISE.sin());
        let grip_local = Vector::new(0.0, HEAD[1] + GRIP_ALONG * c, 2.0 * HEAD[2] + GRIP_ALONG * sn);
        let grip = b.transform_point(grip_local);
        let broom_yaw = super::common::yaw_of(b.rotation);
        let rot = top_down(broom_yaw - std::f32::consts::FRAC_PI_2);
        let hold = Pose::from_parts(grip, rot).inv_mul(&b);
        // sweeping: the head leads towards the pan, the handle trails behind it
        let s = PAN_Y[self.variation].signum();
        let sweep_yaw = super::common::yaw_of(self.base.rotation) + if s > 0.0 { std::f32::consts::PI } else { 0.0 };
        let broom_at = |y: f32, lift: f32| {
            // broom origin = the head's bottom centre; the head's front faces the pan
            let p = at(&self.base, [0.0, y, SWEEP_Z + lift]);
            Pose::from_parts(p, Rotation::from_rotation_z(sweep_yaw)) * hold.inverse()
        };
        let key = |p: Pose, open: bool, ignore: bool| KeyframeAction::new(p.translation, p.rotation, open, ignore);
        // behind the dirt with 1.6 cm to spare; then to the pan's opening, then in, leaving room
        // in front of the head for the dirt it pushes
        let start = -s * 0.08;
        let entrance = PAN_Y[self.variation] - s * 0.03;
        let inside = PAN_Y[self.variation] + s * 0.03;
        vec![
            key(Pose::from_parts(grip, rot), false, false),
            key(broom_at(start, 0.12), false, false),
            key(broom_at(start, 0.0), false, false),
            key(broom_at(entrance, 0.0), false, true),
            key(broom_at(inside, 0.0), false, true),
            key(broom_at(inside, 0.1), false, true),
        ]
    }
}
