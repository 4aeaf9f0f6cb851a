//! take_plate_off_colored_dish_rack (Kitchen 10): a plate stands between the spokes of one of
//! the rack's three coloured slots; take it off and leave it on the table. Success (RLBench):
//! the plate out of `success_source`, inside `success_target` and nothing grasped.
//! Variations: black, red, purple (the slots' colours are shuffled per episode).

use super::common::{at, fill, place_base, top_down, yaw_of};
use super::Task;
use crate::sim::executor::KeyframeAction;
use crate::sim::world::World;
use crate::sim::{Pose, Vector};
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

const TEMPLATES: [&str; 6] = [
    "take plate off the %s colored rack",
    "remove the dish from the %s rack",
    "find the dish placed between the %s spokes of the dish rack and drop it on the table",
    "grasp the plate from the %s part of the dish rack, lift it up off of the rack, and leave it on the table top",
    "move the plate from the %s rack to the table's surface",
    "lift the plate up off the %s colored rack and drop it onto the table from a considerable height",
];
pub const COLORS: [(&str, [u8; 3]); 3] = [("black", [25, 25, 25]), ("red", [210, 30, 30]), ("purple", [130, 40, 150])];
const SLOT_Y: [f32; 3] = [-0.09, 0.0, 0.09];
const PLATE_R: f32 = 0.07;
const PLATE_HALF_T: f32 = 0.005;
const BASE_T: f32 = 0.01;
/// The table area the plate is dropped on, in the rack frame.
const TARGET: [f32; 3] = [0.25, 0.0, 0.0];

pub struct TakePlate {
    base: Pose,
    plate: RigidBodyHandle,
    source: ColliderHandle,
    target: ColliderHandle,
    color: &'static str,
}

pub fn build(world: &mut World, rng: &mut ChaCha8Rng, variation: usize) -> Box<dyn Task> {
    let base = place_base(rng, (-0.15, 0.1), (-0.25, 0.25), std::f32::consts::FRAC_PI_4);
    let body = world.add_body(RigidBodyBuilder::fixed().pose(base));
    world.add_part(
        body,
        "dish_rack/base",
        ColliderBuilder::cuboid(0.08, 0.15, BASE_T / 2.0).translation(Vector::new(0.0, 0.0, BASE_T / 2.0)),
        [200, 200, 205],
    );
    let mut order = [0usize, 1, 2];
    order.shuffle(rng);
    let up = Vector::new(std::f32::consts::FRAC_PI_2, 0.0, 0.0);
    for (slot, &c) in order.iter().enumerate() {
        for dy in [-0.022f32, 0.022] {
            for x in [-0.05f32, 0.05] {
                world.add_part(
                    body,
                    &format!("dish_rack/{}_spoke", COLORS[c].0),
                    ColliderBuilder::cylinder(0.045, 0.004).rotation(up).translation(Vector::new(
                        x,
                        SLOT_Y[slot] + dy,
                        BASE_T + 0.045,
                    )),
                    COLORS[c].1,
                );
            }
        }
    }
    let slot = order.iter().position(|&c| c == variation).unwrap_or(0);
    // the disc stands upright in its slot: cylinder axis (local y) across the slot
    let plate_pose = base * Pose::from_translation(Vector::new(0.0, SLOT_Y[slot], BASE_T + PLATE_R + 0.001));
    let plate = world.add_body(RigidBodyBuilder::dynamic().pose(plate_pose));
    world.add_part(
        plate,
        "plate",
        ColliderBuilder::cylinder(PLATE_HALF_T, PLATE_R).density(1500.0).friction(0.8),
        [235, 235, 240],
    );
    world.graspable.push(plate);
    let source = world.add_sensor(
        body,
        "dish_rack/success_source",
        ColliderBuilder::cuboid(0.06, 0.015, 0.05).translation(Vector::new(0.0, SLOT_Y[slot], BASE_T + 0.06)),
    );
    let target = world.add_sensor(
        body,
        "table/success_target",
        ColliderBuilder::cuboid(0.13, 0.16, 0.03).translation(Vector::new(TARGET[0], TARGET[1], 0.03)),
    );
    Box::new(TakePlate { base, plate, source, target, color: COLORS[variation].0 })
}

impl Task for TakePlate {
    fn instructions(&self) -> Vec<String> {
        fill(&TEMPLATES, self.color)
    }

    fn success(&mut self, world: &World) -> bool {
        world.gripper.grasps.is_empty()
            && !world.detected(self.source, self.plate)
            && world.detected(self.target, self.plate)
    }

    fn expert(&self, world: &World) -> Vec<KeyframeAction> {
        let p = world.body_pose(self.plate);
        // the rim's top point: the plate's local z is in its plane, up when it stands
        let rim = p.transform_point(Vector::new(0.0, 0.0, PLATE_R));
        let z = rim.z - 0.02;
        let rot = top_down(yaw_of(self.base.rotation));
        let t = at(&self.base, TARGET);
        let lift = 0.13;
        vec![
            KeyframeAction::new(Vector::new(rim.x, rim.y, z + 0.1), rot, true, false),
            KeyframeAction::new(Vector::new(rim.x, rim.y, z), rot, false, false),
            KeyframeAction::new(Vector::new(rim.x, rim.y, z + lift), rot, false, false),
            KeyframeAction::new(Vector::new(t.x, t.y, z + lift), rot, false, false),
            KeyframeAction::new(Vector::new(t.x, t.y, t.z + 2.0 * PLATE_R + 0.04), rot, true, false),
            KeyframeAction::new(Vector::new(t.x, t.y, t.z + 2.0 * PLATE_R + 0.12), rot, true, false),
        ]
    }
}
