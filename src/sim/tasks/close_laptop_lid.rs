//! close_laptop_lid (Living Room 2): the lid turns on a horizontal hinge at the back of the
//! base; success when it has turned more than 1.79 rad (RLBench `JointCondition(joint, 1.79)`).
//! Expert: closed gripper behind the lid's top edge, push it down along its arc, lift away.

use super::common::{at, fixed_boxes, gripper_facing, place_base, revolute_angle};
use super::Task;
use crate::sim::executor::KeyframeAction;
use crate::sim::world::World;
use crate::sim::{Pose, Rotation, Vector};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

const TEMPLATES: [&str; 3] = ["close laptop lid", "close the laptop", "shut the laptop lid"];
const HX: f32 = 0.11;
const HY: f32 = 0.15;
const BASE_T: f32 = 0.012;
const LID_T: f32 = 0.006;
const HINGE: [f32; 3] = [-HX, 0.0, 2.0 * BASE_T];
const SUCCESS_TURN: f32 = 1.79;

pub struct CloseLaptopLid {
    base: Pose,
    body: RigidBodyHandle,
    lid: RigidBodyHandle,
    start: f32,
}

pub fn build(world: &mut World, rng: &mut ChaCha8Rng, _variation: usize) -> Box<dyn Task> {
    let base = place_base(rng, (0.05, 0.3), (-0.2, 0.2), std::f32::consts::FRAC_PI_4);
    let body = fixed_boxes(world, "laptop", base, &[("base", [HX, HY, BASE_T], [0.0, 0.0, BASE_T])], [60, 60, 70]);
    world.add_part(
        body,
        "laptop/keyboard",
        ColliderBuilder::cuboid(HX - 0.02, HY - 0.02, 0.001).translation(Vector::new(0.01, 0.0, 2.0 * BASE_T + 0.001)),
        [30, 30, 35],
    );
    // closed = lid lying on the base (pointing +x from the hinge); open = turned up about -y
    // open wide enough that the 1.79 rad (102.6 degree) turn is possible before the lid lies flat
    let open = rng.random_range(108.0f32..116.0).to_radians();
    let pose = base * Pose::from_parts(Vector::from_array(HINGE), Rotation::from_axis_angle(-Vector::Y, open));
    let lid = world.add_body(RigidBodyBuilder::dynamic().pose(pose).can_sleep(false));
    world.add_part(
        lid,
        "laptop/lid",
        ColliderBuilder::cuboid(HX, HY, LID_T).translation(Vector::new(HX, 0.0, LID_T + 0.001)).density(400.0),
        [70, 70, 80],
    );
    world.add_part(
        lid,
        "laptop/screen",
        ColliderBuilder::cuboid(HX - 0.015, HY - 0.015, 0.001).translation(Vector::new(HX, 0.0, 0.0)),
        [20, 40, 90],
    );
    // the hinge's stop is where it opened to: past vertical, gravity holds it there
    let joint = super::common::hinge(-Vector::Y, Vector::from_array(HINGE), Some([0.0, open]), 0.5);
    world.physics.insert_impulse_joint(body, lid, joint);
    Box::new(CloseLaptopLid { base, body, lid, start: open })
}

impl CloseLaptopLid {
    fn angle(&self, world: &World) -> f32 {
        revolute_angle(world, self.body, self.lid, -Vector::Y)
    }

    /// Closed gripper against the lid's outer face near its top edge with the lid at `theta`,
    /// `gap` m off the face.
    fn push_pose(&self, theta: f32, gap: f32) -> Pose {
        let turn = Rotation::from_axis_angle(-Vector::Y, theta);
        let edge = Vector::from_array(HINGE) + turn * Vector::new(2.0 * HX - 0.03, 0.0, 2.0 * LID_T + gap);
        // approach along the face's inward normal, fingers closing across the lid's width
        let rot = gripper_facing(self.base.rotation * (turn * -Vector::Z), self.base.rotation * Vector::Y);
        Pose::from_parts(at(&self.base, edge.to_array()), rot)
    }
}

impl Task for CloseLaptopLid {
    fn instructions(&self) -> Vec<String> {
        super::common::owned(&TEMPLATES)
    }

    fn success(&mut self, world: &World) -> bool {
        (self.angle(world) - self.start).abs() > SUCCESS_TURN
    }

    fn expert(&self, world: &World) -> Vec<KeyframeAction> {
        let theta = self.angle(world);
        let k = |p: Pose, ignore: bool| KeyframeAction::new(p.translation, p.rotation, false, ignore);
        let deg = |d: f32| d.to_radians();
        vec![
            k(self.push_pose(theta, 0.06), false),
            // 3.5 cm off the lid: a target half a 32^3 voxel (1.6 cm) closer still clears it
            k(self.push_pose(theta, 0.035), false),
            k(self.push_pose(deg(70.0), 0.015), true),
            k(self.push_pose(deg(35.0), 0.015), true),
            k(self.push_pose(0.0, 0.012), true),
            k(self.push_pose(0.0, 0.1), true),
        ]
    }
}
