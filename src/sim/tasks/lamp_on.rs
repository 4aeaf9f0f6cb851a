//! lamp_on (Living Room 4): press the lamp's button; success when the button has gone down
//! more than 3 mm (RLBench `JointCondition(target_button_joint, 0.003)`), and the bulb turns
//! white then. Expert: closed gripper above the button, press 8 mm, back up.
//!
//! Sprung buttons are shared with push_buttons: a prismatic joint with a spring to its rest
//! height. Once pressed past the threshold a button latches down and changes colour (a lamp
//! switch stays on; RLBench's pressed buttons give no visual cue, which a memoryless policy
//! cannot work around).

use super::common::{place_base, top_down, yaw_of};
use super::Task;
use crate::sim::executor::KeyframeAction;
use crate::sim::world::{PartId, World};
use crate::sim::{Pose, Vector};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

const TEMPLATES: [&str; 5] = [
    "turn on the light",
    "press the button to turn on the lamp",
    "press the light switch",
    "turn the lamp on",
    "close the gripper and press on the button until the light turns on",
];
/// A tall cap (3.6 cm) with a long travel, pressed 2 cm: a target half a 32^3 voxel (1.6 cm) high
/// still presses it past the 3 mm latch, and one 1.6 cm low stops short of the housing.
pub const BUTTON_HALF: [f32; 3] = [0.02, 0.02, 0.018];
pub const PRESS_DEPTH: f32 = 0.02;
/// How far a button travels, and the displacement that counts as pressed.
pub const BUTTON_TRAVEL: f32 = 0.036;

/// A sprung button on a fixed housing at `pose` (its top at `pose.z + top`).
pub struct Button {
    pub housing: RigidBodyHandle,
    pub cap: RigidBodyHandle,
    pub joint: ImpulseJointHandle,
    pub part: PartId,
    pub color: [u8; 3],
    pub latched: bool,
    /// Height of the cap's centre above the housing's origin at rest.
    pub rest: f32,
}

impl Button {
    pub fn add(world: &mut World, name: &str, pose: Pose, housing_h: f32, color: [u8; 3]) -> Button {
        let housing = world.add_body(RigidBodyBuilder::fixed().pose(pose));
        world.add_part(
            housing,
            &format!("{name}/base"),
            ColliderBuilder::cuboid(0.035, 0.035, housing_h / 2.0).translation(Vector::new(0.0, 0.0, housing_h / 2.0)),
            [70, 70, 75],
        );
        let rest = housing_h + BUTTON_HALF[2] + 0.001;
        let cap = world.add_body(
            RigidBodyBuilder::dynamic()
                .pose(pose * Pose::from_translation(Vector::new(0.0, 0.0, rest)))
                .can_sleep(false),
        );
        let part = world.add_part(
            cap,
            &format!("{name}/button"),
            ColliderBuilder::cuboid(BUTTON_HALF[0], BUTTON_HALF[1], BUTTON_HALF[2]).density(300.0),
            color,
        );
        let joint = PrismaticJointBuilder::new(Vector::Z)
            .local_anchor1(Vector::new(0.0, 0.0, rest))
            .local_anchor2(Vector::ZERO)
            .limits([-BUTTON_TRAVEL, 0.0])
            .motor_model(MotorModel::ForceBased)
            .motor_position(0.0, 300.0, 10.0)
            .contacts_enabled(false);
        let joint = world.physics.insert_impulse_joint(housing, cap, joint);
        Button { housing, cap, joint, part, color, latched: false, rest }
    }

    /// How far the button is pressed down, m.
    pub fn depth(&self, world: &World) -> f32 {
        self.rest - super::common::prismatic_offset(world, self.housing, self.cap, Vector::Z)
    }

    /// Latch once pressed past `threshold`: the button stays down and turns `pressed_color`.
    pub fn update(&mut self, world: &mut World, threshold: f32, pressed_color: [u8; 3]) -> bool {
        if !self.latched && self.depth(world) > threshold {
            self.latched = true;
            if let Some(j) = world.physics.impulse_joints.get_mut(self.joint, true) {
                let held = -(BUTTON_TRAVEL * 0.7);
                j.data.set_motor_position(JointAxis::LinX, held, 300.0, 10.0);
            }
            if let Some(p) = world.parts.get_mut(self.part as usize - 1) {
                p.color = pressed_color;
            }
        }
        self.latched
    }

    /// Keyframes that press the button with a closed gripper, approaching from above.
    pub fn press_keyframes(&self, world: &World, with_up: bool) -> Vec<KeyframeAction> {
        let p = world.body_pose(self.cap);
        let rot = top_down(yaw_of(p.rotation));
        let top = p.translation.z + BUTTON_HALF[2];
        // the finger tips are 1 cm below the tool-centre point
        let xy = |z: f32| Vector::new(p.translation.x, p.translation.y, z);
        let mut out = vec![
            KeyframeAction::new(xy(top + 0.01 + 0.06), rot, false, false),
            KeyframeAction::new(xy(top + 0.01 - PRESS_DEPTH), rot, false, true),
        ];
        if with_up {
            out.push(KeyframeAction::new(xy(top + 0.01 + 0.06), rot, false, true));
        }
        out
    }
}

pub struct LampOn {
    button: Button,
    bulb: PartId,
}

pub fn build(world: &mut World, rng: &mut ChaCha8Rng, _variation: usize) -> Box<dyn Task> {
    let base = place_base(rng, (0.0, 0.35), (-0.25, 0.25), std::f32::consts::PI);
    // the lamp: a stand, a pole and a bulb, with the switch on its base
    let lamp = world.add_body(RigidBodyBuilder::fixed().pose(base));
    world.add_part(
        lamp,
        "lamp/base",
        ColliderBuilder::cuboid(0.05, 0.05, 0.01).translation(Vector::new(-0.09, 0.0, 0.01)),
        [90, 90, 100],
    );
    world.add_part(
        lamp,
        "lamp/pole",
        ColliderBuilder::cylinder(0.12, 0.008)
            .rotation(Vector::new(std::f32::consts::FRAC_PI_2, 0.0, 0.0))
            .translation(Vector::new(-0.09, 0.0, 0.14)),
        [90, 90, 100],
    );
    let bulb = world.add_part(
        lamp,
        "lamp/bulb",
        ColliderBuilder::ball(0.035).translation(Vector::new(-0.09, 0.0, 0.29)),
        [90, 90, 60],
    );
    let button = Button::add(world, "lamp", base, 0.03, [200, 40, 40]);
    Box::new(LampOn { button, bulb })
}

impl Task for LampOn {
    fn instructions(&self) -> Vec<String> {
        super::common::owned(&TEMPLATES)
    }

    fn step(&mut self, world: &mut World) {
        if !self.button.latched && self.button.update(world, 0.003, [110, 20, 20]) {
            if let Some(p) = world.parts.get_mut(self.bulb as usize - 1) {
                p.color = [255, 255, 255];
            }
        }
    }

    fn success(&mut self, _world: &World) -> bool {
        self.button.latched
    }

    fn expert(&self, world: &World) -> Vec<KeyframeAction> {
        self.button.press_keyframes(world, true)
    }
}
