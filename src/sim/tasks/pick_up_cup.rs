//! pick_up_cup (Kitchen 5): two cups, the target in the variation's colour and a distractor in
//! another; success when the target is grasped and out of the `success` volume left at its
//! starting place (RLBench). Variations: RLBench's 20 colours.
//!
//! The expert's rim grasp takes the side of the cup that faces the front camera (+x). The cup is
//! round, so any side would do; until format `nbagent-episode-2` the side (and the grasp's yaw)
//! was drawn at random for each episode, a choice no observation shows, which left the policy
//! 20 demonstrations that disagree on the target for the same-looking scene (README, "What the
//! demonstrations must show").

use super::common::{fill, grasp_height, place_base, rgb8, sample_apart, top_down, COLORS};
use super::Task;
use crate::sim::executor::KeyframeAction;
use crate::sim::gripper::{FINGER_HALF, MAX_OPENING};
use crate::sim::world::World;
use crate::sim::{Pose, Rotation, Vector, TABLE_TOP_Z};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

const TEMPLATES: [&str; 3] = ["pick up the %s cup", "grasp the %s cup and lift it", "lift the %s cup"];
const CUP_R: f32 = 0.035;
const CUP_H: f32 = 0.09;

pub struct PickUpCup {
    cup: RigidBodyHandle,
    sensor: ColliderHandle,
    color: &'static str,
}

/// The grasp's yaw: the rim point `R_z(yaw) y` from the cup's centre is the one facing the front
/// camera, `+x` (`configs/sim.toml`: the camera is at x = 1.35 m, looking back at the table).
const GRASP_YAW: f32 = -std::f32::consts::FRAC_PI_2;

/// A cup: an open-topped cylinder made of a base and a ring of wall slabs.
fn add_cup(world: &mut World, name: &str, pos: Vector, color: [u8; 3]) -> RigidBodyHandle {
    let body = world.add_body(RigidBodyBuilder::dynamic().pose(Pose::from_translation(pos)));
    world.add_part(
        body,
        &format!("{name}/base"),
        ColliderBuilder::cylinder(0.005, CUP_R)
            .rotation(Vector::new(std::f32::consts::FRAC_PI_2, 0.0, 0.0))
            .translation(Vector::new(0.0, 0.0, 0.005))
            .density(600.0),
        color,
    );
    let n = 10;
    for i in 0..n {
        let a = i as f32 * std::f32::consts::TAU / n as f32;
        let w = CUP_R * (std::f32::consts::PI / n as f32).tan() + 0.001;
        world.add_part(
            body,
            &format!("{name}/wall{i}"),
            ColliderBuilder::cuboid(0.003, w, CUP_H / 2.0)
                .position(Pose::from_parts(
                    Vector::new(a.cos() * (CUP_R - 0.003), a.sin() * (CUP_R - 0.003), CUP_H / 2.0),
                    Rotation::from_rotation_z(a),
                ))
                .density(600.0)
                .friction(1.0),
            color,
        );
    }
    world.graspable.push(body);
    body
}

pub fn build(world: &mut World, rng: &mut ChaCha8Rng, variation: usize) -> Box<dyn Task> {
    let base = place_base(rng, (0.0, 0.35), (-0.25, 0.25), 0.0);
    let p1 = (base.translation.x, base.translation.y);
    // 16 cm apart: the outer jaw of a rim grasp reaches 10 cm from the cup's centre
    let p2 = sample_apart(rng, (-0.05, 0.4), (-0.3, 0.3), &[p1], 0.16);
    let (name, rgb) = COLORS[variation];
    let mut other = rng.random_range(0..COLORS.len() - 1);
    if other >= variation {
        other += 1;
    }
    let cup = add_cup(world, "cup1", Vector::new(p1.0, p1.1, TABLE_TOP_Z), rgb8(rgb));
    add_cup(world, "cup2", Vector::new(p2.0, p2.1, TABLE_TOP_Z), rgb8(COLORS[other].1));
    let sb = world.add_body(RigidBodyBuilder::fixed().translation(Vector::new(p1.0, p1.1, TABLE_TOP_Z)));
    let sensor = world.add_sensor(
        sb,
        "cup1/success",
        ColliderBuilder::cylinder(0.05, CUP_R + 0.01)
            .rotation(Vector::new(std::f32::consts::FRAC_PI_2, 0.0, 0.0))
            .translation(Vector::new(0.0, 0.0, 0.05)),
    );
    Box::new(PickUpCup { cup, sensor, color: name })
}

impl Task for PickUpCup {
    fn instructions(&self) -> Vec<String> {
        fill(&TEMPLATES, self.color)
    }

    fn success(&mut self, world: &World) -> bool {
        world.gripper.is_grasping(self.cup) && !world.detected(self.sensor, self.cup)
    }

    fn expert(&self, world: &World) -> Vec<KeyframeAction> {
        // a rim grasp: the jaws straddle the wall on one side, the inner finger in the middle of
        // the cup (1.8 cm from the wall either way) and the outer one 5 cm outside it; a grasp across
        // the whole cup would leave 3 mm per finger, less than the half-voxel error (1.6 cm) of a
        // 32^3 grid's target
        let c = world.body_pose(self.cup).translation;
        let inner = MAX_OPENING + FINGER_HALF[1];
        let rim = Rotation::from_rotation_z(GRASP_YAW) * Vector::Y * inner;
        let p = c + rim;
        let z = grasp_height(c.z + CUP_H, c.z);
        let rot = top_down(GRASP_YAW);
        vec![
            KeyframeAction::new(Vector::new(p.x, p.y, z + 0.1), rot, true, false),
            KeyframeAction::new(Vector::new(p.x, p.y, z), rot, false, false),
            KeyframeAction::new(Vector::new(p.x, p.y, z + 0.2), rot, false, false),
        ]
    }
}
