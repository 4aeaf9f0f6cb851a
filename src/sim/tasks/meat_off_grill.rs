//! meat_off_grill (Kitchen 2): chicken and steak lie on the grill; take the named one off and
//! set it down beside the grill. Success: nothing grasped and the meat inside the `success`
//! volume beside the grill (RLBench). Variations: chicken, steak.

use super::common::{at, fill, place_base, top_down, yaw_of};
use super::open_grill::{grill_body, GRILL_HALF, GRILL_TOP};
use super::Task;
use crate::sim::executor::KeyframeAction;
use crate::sim::world::World;
use crate::sim::{Pose, Vector};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

const TEMPLATES: [&str; 3] = [
    "take the %s off the grill",
    "pick up the %s and place it next to the grill",
    "remove the %s from the grill and set it down to the side",
];
pub const MEATS: [&str; 2] = ["chicken", "steak"];
/// Centre of the success volume beside the grill, in the grill frame.
const DROP: [f32; 3] = [0.0, -(GRILL_HALF[1] + 0.16), 0.0];
/// The meats are at most 4.4 cm across the jaws (1.8 cm to spare per finger when open) and 4 cm
/// or more tall, and the expert grasps 1.2 cm below the top: a target half a 32^3 voxel (1.6 cm)
/// off sideways or low still clears the meat and the grate.
const CHICKEN_R: f32 = 0.022;
const STEAK_HALF: [f32; 3] = [0.045, 0.022, 0.02];
const GRIP_BELOW_TOP: f32 = 0.012;

pub struct MeatOffGrill {
    base: Pose,
    meat: RigidBodyHandle,
    sensor: ColliderHandle,
    word: &'static str,
    half_height: f32,
}

pub fn build(world: &mut World, rng: &mut ChaCha8Rng, variation: usize) -> Box<dyn Task> {
    let base = place_base(rng, (0.05, 0.3), (0.0, 0.2), std::f32::consts::FRAC_PI_8);
    grill_body(world, base);
    let z = GRILL_TOP + 0.004;
    // chicken: a drumstick-like capsule lying along x; steak: a flat slab
    let jitter = |rng: &mut ChaCha8Rng| rng.random_range(-0.02f32..0.02);
    let chicken_xy = [jitter(rng), -0.08 + jitter(rng)];
    let steak_xy = [jitter(rng), 0.08 + jitter(rng)];
    let chicken = world.add_object(
        "chicken",
        base * Pose::from_translation(Vector::new(chicken_xy[0], chicken_xy[1], z + CHICKEN_R)),
        ColliderBuilder::capsule_x(0.035, CHICKEN_R).density(900.0).friction(0.9),
        [215, 160, 90],
        true,
    );
    let steak = world.add_object(
        "steak",
        base * Pose::from_translation(Vector::new(steak_xy[0], steak_xy[1], z + STEAK_HALF[2])),
        ColliderBuilder::cuboid(STEAK_HALF[0], STEAK_HALF[1], STEAK_HALF[2]).density(900.0).friction(0.9),
        [150, 40, 35],
        true,
    );
    let sensor_body = world.add_body(RigidBodyBuilder::fixed().pose(base));
    let sensor = world.add_sensor(
        sensor_body,
        "grill/success",
        ColliderBuilder::cuboid(0.1, 0.1, 0.05).translation(Vector::new(DROP[0], DROP[1], 0.05)),
    );
    let (meat, half_height) = if variation == 0 { (chicken, CHICKEN_R) } else { (steak, STEAK_HALF[2]) };
    Box::new(MeatOffGrill { base, meat, sensor, word: MEATS[variation], half_height })
}

impl Task for MeatOffGrill {
    fn instructions(&self) -> Vec<String> {
        fill(&TEMPLATES, self.word)
    }

    fn success(&mut self, world: &World) -> bool {
        world.gripper.grasps.is_empty() && world.detected(self.sensor, self.meat)
    }

    fn expert(&self, world: &World) -> Vec<KeyframeAction> {
        let m = world.body_pose(self.meat);
        // fingers close across the meat's short side: the grill frame's y axis turned by the meat's yaw
        let rot = top_down(yaw_of(m.rotation));
        let grasp_z = m.translation.z + self.half_height - GRIP_BELOW_TOP;
        let p = m.translation;
        let drop = at(&self.base, [DROP[0], DROP[1], 0.0]);
        vec![
            KeyframeAction::new(Vector::new(p.x, p.y, grasp_z + 0.12), rot, true, false),
            KeyframeAction::new(Vector::new(p.x, p.y, grasp_z), rot, true, false),
            KeyframeAction::new(Vector::new(p.x, p.y, grasp_z), rot, false, false),
            KeyframeAction::new(Vector::new(p.x, p.y, grasp_z + 0.15), rot, false, false),
            KeyframeAction::new(Vector::new(drop.x, drop.y, grasp_z + 0.1), rot, false, false),
            KeyframeAction::new(Vector::new(drop.x, drop.y, drop.z + self.half_height * 2.0 + 0.03), rot, true, false),
        ]
    }
}
