//! close_door (Living Room 1): a door on a vertical hinge in a frame stands open; success when
//! it has turned more than 25 degrees (RLBench `JointCondition(door_frame_joint, 25°)`); yaw
//! ±π/4. The frame is open at the top (no lintel), so the planner can reach over it. The door opens towards the camera with its handle on the outer face. Expert: grasp the
//! handle, swing the door shut along its arc in two poses, let go.

use super::common::{at, fixed_boxes, gripper_facing, place_base, revolute_angle};
use super::Task;
use crate::sim::executor::KeyframeAction;
use crate::sim::world::World;
use crate::sim::{Pose, Rotation, Vector};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

const TEMPLATES: [&str; 4] = [
    "close the door",
    "shut the door",
    "grip the handle and pull the door shut",
    "use the handle to move the door closed",
];
const DOOR_W: f32 = 0.26;
const DOOR_H: f32 = 0.34;
/// Hinge in the frame's coordinates (left post, as seen from the camera at +x).
const HINGE: [f32; 3] = [0.0, -DOOR_W / 2.0, 0.02];
/// Handle on the door's camera-side face, near the free edge (door frame: x out of the face).
const HANDLE: [f32; 3] = [0.045, DOOR_W - 0.04, DOOR_H / 2.0];
const SUCCESS_TURN: f32 = 25.0f32 * std::f32::consts::PI / 180.0;

pub struct CloseDoor {
    base: Pose,
    frame: RigidBodyHandle,
    door: RigidBodyHandle,
    start: f32,
}

pub fn build(world: &mut World, rng: &mut ChaCha8Rng, _variation: usize) -> Box<dyn Task> {
    let base = place_base(rng, (-0.15, 0.05), (-0.15, 0.15), std::f32::consts::FRAC_PI_4);
    let (hw, h) = (DOOR_W / 2.0 + 0.02, DOOR_H + 0.04);
    let frame = fixed_boxes(
        world,
        "door_frame",
        base,
        &[
            ("sill", [0.04, hw + 0.02, 0.01], [0.0, 0.0, 0.01]),
            ("left_post", [0.02, 0.015, h / 2.0], [0.0, -hw, h / 2.0]),
            ("right_post", [0.02, 0.015, h / 2.0], [0.0, hw, h / 2.0]),
        ],
        [200, 200, 200],
    );
    // the door opens towards the camera (turning about -z swings its free edge to +x)
    let open = rng.random_range(40.0f32..55.0).to_radians();
    let pose = base * Pose::from_parts(Vector::from_array(HINGE), Rotation::from_axis_angle(-Vector::Z, open));
    let door = world.add_body(RigidBodyBuilder::dynamic().pose(pose).can_sleep(false));
    world.add_part(
        door,
        "door/panel",
        ColliderBuilder::cuboid(0.012, DOOR_W / 2.0 - 0.005, DOOR_H / 2.0)
            .translation(Vector::new(0.0, DOOR_W / 2.0, DOOR_H / 2.0 + 0.005))
            .density(300.0),
        [150, 100, 60],
    );
    world.add_part(
        door,
        "door/handle",
        ColliderBuilder::cuboid(0.008, 0.008, 0.05).translation(Vector::from_array(HANDLE)),
        [210, 180, 60],
    );
    for dz in [-0.04f32, 0.04] {
        world.add_part(
            door,
            "door/handle_post",
            ColliderBuilder::cuboid(0.017, 0.005, 0.005).translation(Vector::new(0.028, HANDLE[1], HANDLE[2] + dz)),
            [210, 180, 60],
        );
    }
    world.graspable.push(door);
    let joint = super::common::hinge(-Vector::Z, Vector::from_array(HINGE), Some([0.0, 100.0f32.to_radians()]), 4.0);
    world.physics.insert_impulse_joint(frame, door, joint);
    Box::new(CloseDoor { base, frame, door, start: open })
}

impl CloseDoor {
    fn angle(&self, world: &World) -> f32 {
        revolute_angle(world, self.frame, self.door, -Vector::Z)
    }

    /// Gripper holding the handle with the door at `theta`: approaching the face (door -x),
    /// fingers closing around the vertical bar (along the door's width).
    fn handle_pose(&self, theta: f32, back: f32) -> Pose {
        let turn = Rotation::from_axis_angle(-Vector::Z, theta);
        let p = Vector::from_array(HINGE) + turn * (Vector::from_array(HANDLE) + Vector::new(back, 0.0, 0.0));
        let rot = gripper_facing(self.base.rotation * (turn * -Vector::X), self.base.rotation * (turn * Vector::Y));
        Pose::from_parts(at(&self.base, p.to_array()), rot)
    }
}

impl Task for CloseDoor {
    fn instructions(&self) -> Vec<String> {
        super::common::owned(&TEMPLATES)
    }

    fn success(&mut self, world: &World) -> bool {
        (self.angle(world) - self.start).abs() > SUCCESS_TURN
    }

    fn expert(&self, world: &World) -> Vec<KeyframeAction> {
        let theta = self.angle(world);
        let k =
            |pose: Pose, open: bool, ignore: bool| KeyframeAction::new(pose.translation, pose.rotation, open, ignore);
        vec![
            k(self.handle_pose(theta, 0.1), true, false),
            k(self.handle_pose(theta, 0.0), false, false),
            k(self.handle_pose(theta * 0.5, 0.0), false, true),
            k(self.handle_pose(0.03, 0.0), false, true),
            k(self.handle_pose(0.03, 0.0), true, true),
        ]
    }
}
