//! turn_tap (Kitchen 6): two tap handles on vertical revolute joints; success when the named
//! one has turned more than 1.57 rad (RLBench `JointCondition(left_joint|right_joint, 1.57)`).
//! Variations: left, right. Expert: above the handle, grasp it, turn 100 degrees.

use super::common::{fill, fixed_boxes, place_base, revolute_angle, top_down, yaw_of};
use super::Task;
use crate::sim::executor::KeyframeAction;
use crate::sim::world::World;
use crate::sim::{Pose, Rotation, Vector};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

const TEMPLATES: [&str; 3] = ["turn %s tap", "rotate the %s tap", "grasp the %s tap and turn it"];
pub const SIDES: [&str; 2] = ["left", "right"];
const HANDLE_Z: f32 = 0.1;
const SUCCESS_TURN: f32 = 1.57;
/// The lever is 4 cm tall on a stem thinner than the lever is wide, and the expert holds it 1.2
/// cm below its top: the finger tips stay 1.8 cm above the stem, so a target half a 32^3 voxel
/// (1.6 cm) low still turns without the fingers sweeping through the stem.
const LEVER_HALF_H: f32 = 0.02;
const STEM_R: f32 = 0.007;
const GRIP_BELOW_TOP: f32 = 0.012;

pub struct TurnTap {
    body: RigidBodyHandle,
    handle: RigidBodyHandle,
    side: &'static str,
}

pub fn build(world: &mut World, rng: &mut ChaCha8Rng, variation: usize) -> Box<dyn Task> {
    let base = place_base(rng, (0.05, 0.35), (-0.2, 0.2), std::f32::consts::FRAC_PI_4);
    let body = fixed_boxes(
        world,
        "tap",
        base,
        &[("base", [0.05, 0.16, 0.01], [0.0, 0.0, 0.01]), ("column", [0.02, 0.02, 0.06], [-0.02, 0.0, 0.07])],
        [200, 200, 210],
    );
    world.add_part(
        body,
        "tap/spout",
        ColliderBuilder::cuboid(0.06, 0.012, 0.012).translation(Vector::new(0.03, 0.0, 0.13)),
        [200, 200, 210],
    );
    let mut handles = Vec::new();
    // seen from the camera (+x), "left" is -y
    for (i, y) in [-0.1f32, 0.1].iter().enumerate() {
        let anchor = Vector::new(0.0, *y, HANDLE_Z);
        world.add_part(
            body,
            &format!("tap/{}_stem", SIDES[i]),
            ColliderBuilder::cylinder(0.045, STEM_R)
                .rotation(Vector::new(std::f32::consts::FRAC_PI_2, 0.0, 0.0))
                .translation(Vector::new(0.0, *y, 0.055)),
            [200, 200, 210],
        );
        let h = world.add_body(
            RigidBodyBuilder::dynamic()
                .pose(base * Pose::from_translation(anchor))
                .angular_damping(3.0)
                .can_sleep(false),
        );
        world.add_part(
            h,
            &format!("tap/{}_handle", SIDES[i]),
            ColliderBuilder::cuboid(0.045, 0.01, LEVER_HALF_H)
                .translation(Vector::new(0.0, 0.0, LEVER_HALF_H))
                .density(500.0),
            if i == 0 { [60, 90, 200] } else { [200, 60, 60] },
        );
        world.graspable.push(h);
        let joint = super::common::hinge(Vector::Z, anchor, Some([-0.2, std::f32::consts::PI]), 0.5);
        world.physics.insert_impulse_joint(body, h, joint);
        handles.push(h);
    }
    Box::new(TurnTap { body, handle: handles[variation], side: SIDES[variation] })
}

impl Task for TurnTap {
    fn instructions(&self) -> Vec<String> {
        fill(&TEMPLATES, self.side)
    }

    fn success(&mut self, world: &World) -> bool {
        revolute_angle(world, self.body, self.handle, Vector::Z).abs() > SUCCESS_TURN
    }

    fn expert(&self, world: &World) -> Vec<KeyframeAction> {
        let h = world.body_pose(self.handle);
        let p = h.translation + Vector::new(0.0, 0.0, 2.0 * LEVER_HALF_H - GRIP_BELOW_TOP);
        // fingers close across the lever (its local y)
        let rot = top_down(yaw_of(h.rotation));
        let turned = Rotation::from_rotation_z(100.0f32.to_radians()) * rot;
        vec![
            KeyframeAction::new(p + Vector::new(0.0, 0.0, 0.1), rot, true, false),
            KeyframeAction::new(p, rot, false, false),
            KeyframeAction::new(p, turned, false, true),
        ]
    }
}
