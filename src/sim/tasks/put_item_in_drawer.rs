//! put_item_in_drawer (Living Room 8): open the named drawer and put the block from the top of
//! the cabinet inside it. Success: the block inside the drawer's sensor (RLBench
//! `DetectedCondition(item, success_<opt>)`, the sensor moves with the drawer); yaw ±π/8.

use super::common::{fill, place_base, top_down, yaw_of};
use super::open_drawer::{build_cabinet, Cabinet, LEVELS};
use super::Task;
use crate::sim::executor::KeyframeAction;
use crate::sim::world::World;
use crate::sim::{Pose, Vector};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

const TEMPLATES: [&str; 4] = [
    "put the item in the %s drawer",
    "put the block away in the %s drawer",
    "open the %s drawer and place the block inside of it",
    "leave the block in the %s drawer",
];
const BLOCK_H: f32 = 0.02;
const PULL: f32 = 0.2;

pub struct PutItemInDrawer {
    cabinet: Cabinet,
    item: RigidBodyHandle,
    sensor: ColliderHandle,
    level: usize,
}

pub fn build(world: &mut World, rng: &mut ChaCha8Rng, variation: usize) -> Box<dyn Task> {
    let base = place_base(rng, (-0.2, 0.0), (-0.15, 0.15), std::f32::consts::FRAC_PI_8);
    let (cabinet, sensors) = build_cabinet(world, base);
    let (dx, dy) = (rng.random_range(-0.06f32..0.06), rng.random_range(-0.08f32..0.08));
    let p = base.transform_point(Vector::new(dx, dy, Cabinet::top_z() + BLOCK_H + 0.002));
    let item = world.add_object(
        "item",
        Pose::from_parts(p, base.rotation),
        ColliderBuilder::cuboid(BLOCK_H, BLOCK_H, BLOCK_H).density(500.0).friction(0.9),
        [40, 160, 60],
        true,
    );
    Box::new(PutItemInDrawer { cabinet, item, sensor: sensors[variation], level: variation })
}

impl Task for PutItemInDrawer {
    fn instructions(&self) -> Vec<String> {
        fill(&TEMPLATES, LEVELS[self.level])
    }

    fn success(&mut self, world: &World) -> bool {
        world.detected(self.sensor, self.item)
    }

    fn expert(&self, world: &World) -> Vec<KeyframeAction> {
        let mut out = self.cabinet.open_keyframes(world, self.level, PULL);
        let b = world.body_pose(self.item);
        let rot = top_down(yaw_of(b.rotation));
        // 1.2 cm below the top and released 2.5 cm above the drawer floor: a target half a 32^3
        // voxel (1.6 cm) low still clears the cabinet top and the floor
        let z = b.translation.z + BLOCK_H - 0.012;
        let p = b.translation;
        // over the part of the drawer now outside the cabinet, clear of the handles above
        let inside = self.cabinet.drawer_floor(self.level, PULL + 0.07);
        let hold = z - (p.z - BLOCK_H); // TCP height above the block's bottom
        let carry = Cabinet::top_z() + self.cabinet.base.translation.z + 0.12;
        out.extend([
            KeyframeAction::new(Vector::new(p.x, p.y, z + 0.1), rot, true, false),
            KeyframeAction::new(Vector::new(p.x, p.y, z), rot, false, false),
            KeyframeAction::new(Vector::new(p.x, p.y, carry), rot, false, false),
            KeyframeAction::new(Vector::new(inside.x, inside.y, carry), rot, false, false),
            KeyframeAction::new(Vector::new(inside.x, inside.y, inside.z + hold + 0.025), rot, false, false),
            KeyframeAction::new(Vector::new(inside.x, inside.y, inside.z + hold + 0.025), rot, true, false),
            KeyframeAction::new(Vector::new(inside.x, inside.y, carry), rot, true, false),
        ]);
        out
    }
}
