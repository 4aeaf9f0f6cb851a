//! stack_wine (Kitchen 9): put the wine bottle into the one-compartment rack. Success: the
//! bottle inside the rack's sensor (RLBench checks no "nothing grasped" here); yaw ±π/4.

use super::common::{place_base, sample_apart};
use super::place_wine::{add_bottle, bottle_to_slot, build_rack};
use super::Task;
use crate::sim::executor::KeyframeAction;
use crate::sim::world::World;
use crate::sim::Pose;
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

const TEMPLATES: [&str; 6] = [
    "stack wine bottle",
    "slide the bottle onto the wine rack",
    "put the wine away",
    "leave the wine on the shelf",
    "grasp the bottle and put it away",
    "place the wine bottle on the wine rack",
];

pub struct StackWine {
    base: Pose,
    bottle: RigidBodyHandle,
    sensor: ColliderHandle,
}

pub fn build(world: &mut World, rng: &mut ChaCha8Rng, _variation: usize) -> Box<dyn Task> {
    let base = place_base(rng, (-0.15, 0.05), (-0.25, 0.25), std::f32::consts::FRAC_PI_4);
    let sensors = build_rack(world, base, &[0.0]);
    let (x, y) = sample_apart(rng, (0.15, 0.4), (-0.3, 0.3), &[(base.translation.x, base.translation.y)], 0.22);
    let bottle = add_bottle(world, x, y);
    Box::new(StackWine { base, bottle, sensor: sensors[0] })
}

impl Task for StackWine {
    fn instructions(&self) -> Vec<String> {
        super::common::owned(&TEMPLATES)
    }

    fn success(&mut self, world: &World) -> bool {
        world.detected(self.sensor, self.bottle)
    }

    fn expert(&self, world: &World) -> Vec<KeyframeAction> {
        bottle_to_slot(world, self.bottle, &self.base, 0.0, true)
    }
}
