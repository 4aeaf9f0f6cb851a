//! water_plants (Living Room 12): pick up the watering can by its handle and tilt its spout
//! over the pot. When the spout's head enters the `pour_point` volume above the pot, five
//! drops (5 mm cubes) leave the head; success when all five are inside the pot's sensor
//! (RLBench). Expert: grasp the handle, lift, bring the spout next to the pot, tilt 45
//! degrees, level again.

use super::common::{at, fixed_boxes, place_base, sample_apart, top_down};
use super::Task;
use crate::sim::executor::KeyframeAction;
use crate::sim::world::World;
use crate::sim::{Pose, Rotation, Vector, TABLE_TOP_Z};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

const TEMPLATES: [&str; 6] = [
    "water plant",
    "pick up the watering can by its handle and water the plant",
    "pour some water on the plant",
    "the plant needs hydration",
    "pour water from the watering can into the plant pot",
    "water the soil",
];
const CAN_R: f32 = 0.035;
const CAN_H: f32 = 0.09;
/// Spout head position in the can's frame (the spout leaves the body towards +x, rising).
const HEAD: [f32; 3] = [0.12, 0.0, 0.1];
/// The handle bar's height and half length: high and long enough that a grasp off by half a
/// 32^3 voxel (1.6 cm) still closes on the bar, with the fingers clear of its posts and the can.
const HANDLE_Z: f32 = CAN_H + 0.045;
const HANDLE_HALF: f32 = 0.04;
const POT_HALF: f32 = 0.06;
const POT_H: f32 = 0.08;
const DROP: f32 = 0.0025;
const TILT: f32 = 45.0f32 * std::f32::consts::PI / 180.0;

pub struct WaterPlants {
    pot: Pose,
    can: RigidBodyHandle,
    head: ColliderHandle,
    pour_point: ColliderHandle,
    sensor: ColliderHandle,
    drops: Vec<RigidBodyHandle>,
    seed_noise: u64,
}

pub fn build(world: &mut World, rng: &mut ChaCha8Rng, _variation: usize) -> Box<dyn Task> {
    let pot = place_base(rng, (-0.15, 0.05), (-0.2, 0.2), 0.0);
    let w = 0.006;
    let pot_body = fixed_boxes(
        world,
        "pot",
        pot,
        &[
            ("floor", [POT_HALF, POT_HALF, 0.01], [0.0, 0.0, 0.01]),
            ("wall_a", [w, POT_HALF, POT_H / 2.0], [POT_HALF, 0.0, POT_H / 2.0]),
            ("wall_b", [w, POT_HALF, POT_H / 2.0], [-POT_HALF, 0.0, POT_H / 2.0]),
            ("wall_c", [POT_HALF, w, POT_H / 2.0], [0.0, POT_HALF, POT_H / 2.0]),
            ("wall_d", [POT_HALF, w, POT_H / 2.0], [0.0, -POT_HALF, POT_H / 2.0]),
        ],
        [170, 90, 50],
    );
    world.add_part(
        pot_body,
        "pot/soil",
        ColliderBuilder::cuboid(POT_HALF - w, POT_HALF - w, 0.01).translation(Vector::new(0.0, 0.0, 0.03)),
        [80, 55, 35],
    );
    world.add_part(
        pot_body,
        "plant/stem",
        ColliderBuilder::cuboid(0.004, 0.004, 0.025).translation(Vector::new(-0.02, 0.0, 0.065)),
        [40, 140, 50],
    );
    let sensor = world.add_sensor(
        pot_body,
        "pot/success",
        ColliderBuilder::cuboid(POT_HALF - w, POT_HALF - w, 0.03).translation(Vector::new(0.0, 0.0, 0.07)),
    );
    let pour_point = world.add_sensor(
        pot_body,
        "pot/pour_point",
        ColliderBuilder::cuboid(0.03, 0.03, 0.025).translation(Vector::new(0.0, 0.0, POT_H + 0.04)),
    );
    let (x, y) = sample_apart(rng, (0.15, 0.4), (-0.25, 0.25), &[(pot.translation.x, pot.translation.y)], 0.3);
    let yaw = rng.random_range(-0.6f32..0.6);
    let can_pose = Pose::from_parts(Vector::new(x, y, TABLE_TOP_Z), Rotation::from_rotation_z(yaw));
    let can = world.add_body(RigidBodyBuilder::dynamic().pose(can_pose));
    let up = Vector::new(std::f32::consts::FRAC_PI_2, 0.0, 0.0);
    let green = [60, 150, 90];
    world.add_part(
        can,
        "waterer/body",
        ColliderBuilder::cylinder(CAN_H / 2.0, CAN_R)
            .rotation(up)
            .translation(Vector::new(0.0, 0.0, CAN_H / 2.0))
            .density(600.0),
        green,
    );
    // spout: a bar from the body's side up to the head
    let foot = Vector::new(CAN_R - 0.005, 0.0, 0.03);
    let head = Vector::from_array(HEAD);
    let dir = (head - foot).normalize();
    let len = (head - foot).length();
    let spout_rot = Rotation::from_rotation_arc(Vector::X, dir);
    world.add_part(
        can,
        "waterer/spout",
        ColliderBuilder::cuboid(len / 2.0, 0.006, 0.006)
            .position(Pose::from_parts((foot + head) * 0.5, spout_rot))
            .density(600.0),
        green,
    );
    let head_id =
        world.add_part(can, "waterer/head", ColliderBuilder::cuboid(0.01, 0.01, 0.01).translation(head), green);
    // handle: a bar over the top, across the can (along y), on two posts
    world.add_part(
        can,
        "waterer/handle",
        ColliderBuilder::cuboid(0.008, HANDLE_HALF, 0.008).translation(Vector::new(-0.005, 0.0, HANDLE_Z)),
        [40, 40, 40],
    );
    for s in [-1.0f32, 1.0] {
        world.add_part(
            can,
            "waterer/handle_post",
            ColliderBuilder::cuboid(0.006, 0.004, (HANDLE_Z - CAN_H) / 2.0).translation(Vector::new(
                -0.005,
                s * (HANDLE_HALF - 0.004),
                CAN_H + (HANDLE_Z - CAN_H) / 2.0,
            )),
            [40, 40, 40],
        );
    }
    world.graspable.push(can);
    let head = world.parts[head_id as usize - 1].collider;
    Box::new(WaterPlants { pot, can, head, pour_point, sensor, drops: Vec::new(), seed_noise: rng.random() })
}

impl WaterPlants {
    /// The can's pose with its spout head at `head_target`, tilted by `tilt` towards the pot.
    fn can_pose(&self, head_target: Vector, facing: f32, tilt: f32) -> Pose {
        // yaw so the spout (+x) points at the pot, then tip forward about the can's y
        let rot = Rotation::from_rotation_z(facing) * Rotation::from_rotation_y(tilt);
        Pose::from_parts(head_target - rot * Vector::from_array(HEAD), rot)
    }
}

impl Task for WaterPlants {
    fn instructions(&self) -> Vec<String> {
        super::common::owned(&TEMPLATES)
    }

    fn step(&mut self, world: &mut World) {
        if !self.drops.is_empty() {
            return;
        }
        let (Some(h), Some(p)) = (world.physics.colliders.get(self.head), world.physics.colliders.get(self.pour_point))
        else {
            return;
        };
        let inside = rapier3d::parry::query::intersection_test(h.position(), h.shape(), p.position(), p.shape())
            .map(|i| i.intersecting)
            .unwrap_or(false);
        if inside {
            // five drops leave the head, a little below it, with RLBench's N(0, 0.5 mm) scatter
            let mut rng = crate::util::rng_for(self.seed_noise, "water_plants/drops");
            // (a stream: placed 3 cm below the head, clear of the spout, side by side so they do
            // not knock each other out of the pot)
            let at_head = h.position().translation - Vector::new(0.0, 0.0, 0.03);
            for i in 0..5 {
                let a = i as f32 * std::f32::consts::TAU / 5.0;
                let noise = Vector::new(
                    0.008 * a.cos() + rng.random_range(-0.0005f32..0.0005),
                    0.008 * a.sin() + rng.random_range(-0.0005f32..0.0005),
                    0.0,
                );
                let d = world.add_object(
                    &format!("water_drop{i}"),
                    Pose::from_translation(at_head + noise),
                    ColliderBuilder::cuboid(DROP, DROP, DROP).density(1000.0),
                    [60, 110, 230],
                    false,
                );
                // small and fast: continuous collision detection keeps them out of the soil
                if let Some(b) = world.physics.bodies.get_mut(d) {
                    b.enable_ccd(true);
                }
                self.drops.push(d);
            }
        }
    }

    fn success(&mut self, world: &World) -> bool {
        self.drops.len() == 5 && self.drops.iter().all(|d| world.detected(self.sensor, *d))
    }

    fn expert(&self, world: &World) -> Vec<KeyframeAction> {
        let c = world.body_pose(self.can);
        let grip = c.transform_point(Vector::new(-0.005, 0.0, HANDLE_Z));
        // fingers across the handle bar (can x)
        let rot = top_down(super::common::yaw_of(c.rotation) + std::f32::consts::FRAC_PI_2);
        let hold = Pose::from_parts(grip, rot).inv_mul(&c);
        let pot_top = at(&self.pot, [0.0, 0.0, POT_H + 0.04]);
        let from_can = Vector::new(pot_top.x - c.translation.x, pot_top.y - c.translation.y, 0.0);
        let facing = from_can.y.atan2(from_can.x);
        let gripper = |p: Pose| p * hold.inverse();
        let key = |p: Pose, open: bool| KeyframeAction::new(p.translation, p.rotation, open, false);
        // level, the head 6 cm short of the pour point and higher; then tipped onto it
        let back = Vector::new(facing.cos(), facing.sin(), 0.0) * 0.06;
        let level = gripper(self.can_pose(pot_top - back + Vector::new(0.0, 0.0, 0.06), facing, 0.0));
        let tipped = gripper(self.can_pose(pot_top, facing, TILT));
        vec![
            key(Pose::from_parts(grip, rot), false),
            key(Pose::from_parts(grip + Vector::new(0.0, 0.0, 0.15), rot), false),
            key(level, false),
            key(tipped, false),
            key(level, false),
        ]
    }
}
