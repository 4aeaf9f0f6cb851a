//! place_wine_at_rack_location (Kitchen 7): put the wine bottle into the left, middle or right
//! compartment of the rack and let go. Success: the bottle inside that compartment's sensor and
//! nothing grasped (RLBench). The rack's yaw is ±π/4.
//!
//! Difference from RLBench: RLBench's rack holds bottles lying down; ours holds them upright in
//! walled compartments (the same success semantics, simpler contact physics).

use super::common::{at, fill, grasp_height, place_base, sample_apart, top_down, yaw_of};
use super::Task;
use crate::sim::executor::KeyframeAction;
use crate::sim::world::World;
use crate::sim::{Pose, Vector, TABLE_TOP_Z};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

const TEMPLATES: [&str; 5] = [
    "stack the wine bottle to the %s of the rack",
    "slide the bottle onto the %s part of the rack",
    "put the wine on the %s",
    "leave the wine on the %s section of the shelf",
    "grasp the bottle and put it away on the %s",
];
/// RLBench's variation order.
pub const SLOTS: [&str; 3] = ["middle", "left", "right"];
pub const BOTTLE_R: f32 = 0.03;
pub const BOTTLE_H: f32 = 0.18;
const NECK_H: f32 = 0.07;
/// Compartment centres along the rack's y; seen from the camera (+x), left is -y.
const SLOT_Y: [f32; 3] = [0.0, -0.12, 0.12];
/// Half the inner width of a compartment: the 6 cm bottle has 2.5 cm to spare on each side, more
/// than the half-voxel error of a 32^3 grid (1.6 cm), so a policy's quantised target still fits.
const SLOT_HALF: f32 = 0.06;
pub const RACK_FLOOR: f32 = 0.01;
const WALL_H: f32 = 0.14;

/// A wine rack of upright compartments at `base`, centred at `ys`; returns one sensor each.
pub fn build_rack(world: &mut World, base: Pose, ys: &[f32]) -> Vec<ColliderHandle> {
    let half_w = ys.iter().map(|y| y.abs()).fold(0.0, f32::max) + SLOT_HALF;
    let body = world.add_body(RigidBodyBuilder::fixed().pose(base));
    let wood = [120, 75, 40];
    let add = |world: &mut World, name: &str, h: [f32; 3], c: [f32; 3]| {
        world.add_part(
            body,
            &format!("wine_rack/{name}"),
            ColliderBuilder::cuboid(h[0], h[1], h[2]).translation(Vector::from_array(c)),
            wood,
        );
    };
    add(world, "floor", [0.065, half_w, RACK_FLOOR / 2.0], [0.0, 0.0, RACK_FLOOR / 2.0]);
    add(world, "back", [0.005, half_w, WALL_H / 2.0], [-0.065, 0.0, WALL_H / 2.0]);
    let mut walls: Vec<f32> = ys.iter().flat_map(|y| [y - SLOT_HALF, y + SLOT_HALF]).collect();
    walls.sort_by(f32::total_cmp);
    walls.dedup_by(|a, b| (*a - *b).abs() < 1e-4);
    for (i, y) in walls.iter().enumerate() {
        add(world, &format!("divider{i}"), [0.06, 0.005, (WALL_H - 0.02) / 2.0], [0.0, *y, (WALL_H - 0.02) / 2.0]);
    }
    ys.iter()
        .enumerate()
        .map(|(i, y)| {
            world.add_sensor(
                body,
                &format!("wine_rack/success_{i}"),
                ColliderBuilder::cuboid(0.045, 0.035, 0.04).translation(Vector::new(0.0, *y, RACK_FLOOR + 0.05)),
            )
        })
        .collect()
}

/// An upright wine bottle on the table.
pub fn add_bottle(world: &mut World, x: f32, y: f32) -> RigidBodyHandle {
    let body = world.add_body(RigidBodyBuilder::dynamic().translation(Vector::new(x, y, TABLE_TOP_Z)));
    let up = Vector::new(std::f32::consts::FRAC_PI_2, 0.0, 0.0);
    world.add_part(
        body,
        "wine_bottle/body",
        ColliderBuilder::cylinder(BOTTLE_H / 2.0, BOTTLE_R)
            .rotation(up)
            .translation(Vector::new(0.0, 0.0, BOTTLE_H / 2.0))
            .density(1200.0)
            .friction(1.0),
        [40, 80, 45],
    );
    world.add_part(
        body,
        "wine_bottle/neck",
        ColliderBuilder::cylinder(NECK_H / 2.0, 0.012)
            .rotation(up)
            .translation(Vector::new(0.0, 0.0, BOTTLE_H + NECK_H / 2.0))
            .density(1200.0),
        [40, 80, 45],
    );
    world.graspable.push(body);
    body
}

/// Pick the bottle up and lower it into the compartment at `slot` (base frame); `release`
/// adds the open, `retreat` a move up after it.
pub fn bottle_to_slot(
    world: &World,
    bottle: RigidBodyHandle,
    base: &Pose,
    slot_y: f32,
    retreat: bool,
) -> Vec<KeyframeAction> {
    let b = world.body_pose(bottle).translation;
    // by the neck: the palm would meet the neck if the fingers held the body
    let z = grasp_height(b.z + BOTTLE_H + NECK_H, b.z + BOTTLE_H);
    let grip_above_bottom = z - b.z;
    let rot = top_down(yaw_of(base.rotation) + std::f32::consts::FRAC_PI_2);
    let carry = TABLE_TOP_Z + WALL_H + 0.03 + grip_above_bottom;
    let slot = at(base, [0.0, slot_y, 0.0]);
    // released 2.5 cm above the floor: a quantised target up to half a 32^3 voxel lower still
    // clears it, and the bottle drops upright into the compartment
    let place_z = TABLE_TOP_Z + RACK_FLOOR + 0.025 + grip_above_bottom;
    let mut out = vec![
        KeyframeAction::new(Vector::new(b.x, b.y, z + 0.1), rot, true, false),
        KeyframeAction::new(Vector::new(b.x, b.y, z), rot, false, false),
        KeyframeAction::new(Vector::new(b.x, b.y, carry), rot, false, false),
        KeyframeAction::new(Vector::new(slot.x, slot.y, carry), rot, false, false),
        KeyframeAction::new(Vector::new(slot.x, slot.y, place_z), rot, false, false),
        KeyframeAction::new(Vector::new(slot.x, slot.y, place_z), rot, true, false),
    ];
    if retreat {
        out.push(KeyframeAction::new(Vector::new(slot.x, slot.y, carry + 0.05), rot, true, false));
    }
    out
}

pub struct PlaceWine {
    base: Pose,
    bottle: RigidBodyHandle,
    sensor: ColliderHandle,
    variation: usize,
}

pub fn build(world: &mut World, rng: &mut ChaCha8Rng, variation: usize) -> Box<dyn Task> {
    let base = place_base(rng, (-0.15, 0.05), (-0.2, 0.2), std::f32::consts::FRAC_PI_4);
    let sensors = build_rack(world, base, &SLOT_Y);
    // the bottle stands in front of the rack, clear of it
    let rack_xy = (base.translation.x, base.translation.y);
    let (x, y) = sample_apart(rng, (0.15, 0.4), (-0.3, 0.3), &[rack_xy], 0.25);
    let bottle = add_bottle(world, x, y);
    Box::new(PlaceWine { base, bottle, sensor: sensors[variation], variation })
}

impl Task for PlaceWine {
    fn instructions(&self) -> Vec<String> {
        fill(&TEMPLATES, SLOTS[self.variation])
    }

    fn success(&mut self, world: &World) -> bool {
        world.gripper.grasps.is_empty() && world.detected(self.sensor, self.bottle)
    }

    fn expert(&self, world: &World) -> Vec<KeyframeAction> {
        bottle_to_slot(world, self.bottle, &self.base, SLOT_Y[self.variation], false)
    }
}
