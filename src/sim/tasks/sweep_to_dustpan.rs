//! sweep_to_dustpan_of_size (Living Room 10): five bits of dirt lie between two dustpans, a
//! tall one and a short one; sweep the dirt into the named pan with the broom. Success: all
//! five inside that pan's sensor (RLBench). Variations: tall, short. Expert: grasp the broom's
//! handle, lift it (turning it to face the pan), put its head down behind the dirt, sweep in
//! two strokes, lift away.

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
const PAN_HX: f32 = 0.075;
const PAN_DEPTH: f32 = 0.1;
/// Broom head (half x, half y, half z) and handle (half length, half thickness).
const HEAD: [f32; 3] = [0.055, 0.012, 0.012];
const HANDLE_HL: f32 = 0.1;
const HANDLE_HT: f32 = 0.006;
const DIRT: f32 = 0.006;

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
    // the broom lies in front of the dirt (+x), along y, head at its -y end
    let broom_pose = base * Pose::from_translation(Vector::new(0.17, -0.08, 0.0));
    let broom = world.add_body(RigidBodyBuilder::dynamic().pose(broom_pose));
    world.add_part(
        broom,
        "broom/head",
        ColliderBuilder::cuboid(HEAD[0], HEAD[1], HEAD[2])
            .translation(Vector::new(0.0, 0.0, HEAD[2]))
            .density(400.0)
            .friction(0.6),
        [190, 150, 60],
    );
    world.add_part(
        broom,
        "broom/handle",
        ColliderBuilder::cuboid(HANDLE_HT, HANDLE_HL, HANDLE_HT)
            .translation(Vector::new(0.0, HEAD[1] + HANDLE_HL, HANDLE_HT))
            .density(400.0),
        [120, 80, 40],
    );
    world.graspable.push(broom);
    let mut dirt = Vec::new();
    for i in 0..5 {
        let p = at(&base, [rng.random_range(-0.035..0.035), rng.random_range(-0.025..0.025), DIRT + 0.0005]);
        let yaw = rng.random_range(0.0..1.5f32);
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
        // hold the handle 12 cm from the head, fingers across it (broom x)
        let grip_local = Vector::new(0.0, HEAD[1] + 0.12, 2.0 * HANDLE_HT + 0.0);
        let grip = b.transform_point(grip_local);
        let broom_yaw = super::common::yaw_of(b.rotation);
        let rot = top_down(broom_yaw - std::f32::consts::FRAC_PI_2);
        let hold = Pose::from_parts(grip, rot).inv_mul(&b);
        // sweeping: the head leads towards the pan, the handle trails behind it
        let s = PAN_Y[self.variation].signum();
        let sweep_yaw = super::common::yaw_of(self.base.rotation) + if s > 0.0 { std::f32::consts::PI } else { 0.0 };
        let broom_at = |y: f32, lift: f32| {
            // broom origin = head centre on the table; the head's front faces the pan
            let p = at(&self.base, [0.0, y, 0.003 + lift]);
            Pose::from_parts(p, Rotation::from_rotation_z(sweep_yaw)) * hold.inverse()
        };
        let key = |p: Pose, open: bool, ignore: bool| KeyframeAction::new(p.translation, p.rotation, open, ignore);
        let start = -s * 0.06; // behind the dirt
        let entrance = PAN_Y[self.variation] - s * 0.02;
        let inside = PAN_Y[self.variation] + s * (PAN_DEPTH - 0.035);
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
