//! close_microwave (Kitchen 1): the door swings on a vertical revolute hinge; success when it
//! has turned more than 40 degrees from where it started (RLBench `JointCondition(door, 40°)`).
//! The base is placed with yaw in ±π/8. Expert: closed gripper beside the door's outer face,
//! then one push towards shut (ignore_collisions).

use super::common::{at, fixed_boxes, gripper_facing, place_base, revolute_angle};
use super::Task;
use crate::sim::executor::KeyframeAction;
use crate::sim::world::World;
use crate::sim::{Pose, Rotation, Vector};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

const TEMPLATES: [&str; 4] =
    ["close microwave", "shut the microwave", "close the microwave door", "push the microwave door shut"];
/// Door width (along the hinge's normal), hinge position in the base frame.
const DOOR_W: f32 = 0.32;
const HINGE: [f32; 3] = [0.16, -0.225, 0.0];
const OPEN_ANGLE: f32 = 100.0f32 * std::f32::consts::PI / 180.0;
const SUCCESS_TURN: f32 = 40.0f32 * std::f32::consts::PI / 180.0;

pub struct CloseMicrowave {
    base: Pose,
    body: RigidBodyHandle,
    door: RigidBodyHandle,
    start_angle: f32,
}

pub fn build(world: &mut World, rng: &mut ChaCha8Rng, _variation: usize) -> Box<dyn Task> {
    let base = place_base(rng, (-0.05, 0.12), (0.0, 0.25), std::f32::consts::FRAC_PI_8);
    // shell: bottom, top, back, two sides, control panel on the right of the door
    let body = fixed_boxes(
        world,
        "microwave",
        base,
        &[
            ("bottom", [0.15, 0.225, 0.01], [0.0, 0.0, 0.01]),
            ("top", [0.15, 0.225, 0.01], [0.0, 0.0, 0.27]),
            ("back", [0.01, 0.225, 0.14], [-0.14, 0.0, 0.14]),
            ("side", [0.15, 0.01, 0.14], [0.0, -0.215, 0.14]),
            ("panel", [0.15, 0.065, 0.14], [0.0, 0.16, 0.14]),
        ],
        [190, 190, 195],
    );
    let hinge = Vector::from_array(HINGE);
    // joint axis -z: a positive angle swings the free edge out towards +x (the camera)
    let door_pose = base * Pose::from_parts(hinge, Rotation::from_axis_angle(-Vector::Z, OPEN_ANGLE));
    let door = world.add_body(RigidBodyBuilder::dynamic().pose(door_pose).angular_damping(2.0).can_sleep(false));
    world.add_part(
        door,
        "microwave/door",
        ColliderBuilder::cuboid(0.01, DOOR_W / 2.0, 0.125)
            .translation(Vector::new(0.0, DOOR_W / 2.0, 0.14))
            .density(300.0),
        [45, 45, 55],
    );
    world.add_part(
        door,
        "microwave/door_handle",
        ColliderBuilder::cuboid(0.012, 0.01, 0.08).translation(Vector::new(0.02, DOOR_W - 0.03, 0.14)),
        [150, 150, 150],
    );
    let joint = super::common::hinge(-Vector::Z, hinge, Some([0.0, 110.0f32.to_radians()]), 2.0);
    world.physics.insert_impulse_joint(body, door, joint);
    let start_angle = OPEN_ANGLE;
    Box::new(CloseMicrowave { base, body, door, start_angle })
}

impl CloseMicrowave {
    fn angle(&self, world: &World) -> f32 {
        revolute_angle(world, self.body, self.door, -Vector::Z)
    }

    /// Gripper pose beside the door's outer face when the door is at `theta`, `gap` m off it.
    fn push_pose(&self, theta: f32, gap: f32) -> Pose {
        let dir = Vector::new(theta.sin(), theta.cos(), 0.0); // hinge -> free edge
        let normal = Vector::new(theta.cos(), -theta.sin(), 0.0); // outer face
        let r = 0.24;
        let p = [HINGE[0] + dir.x * r + normal.x * gap, HINGE[1] + dir.y * r + normal.y * gap, 0.12];
        let pos = at(&self.base, p);
        let rot = gripper_facing(-Vector::Z, self.base.rotation * dir);
        Pose::from_parts(pos, rot)
    }
}

impl Task for CloseMicrowave {
    fn instructions(&self) -> Vec<String> {
        super::common::owned(&TEMPLATES)
    }

    fn success(&mut self, world: &World) -> bool {
        (self.angle(world) - self.start_angle).abs() > SUCCESS_TURN
    }

    fn expert(&self, world: &World) -> Vec<KeyframeAction> {
        let theta = self.angle(world);
        // the gripper's half depth (palm) plus the door's half thickness plus clearance
        // (3 cm, plus 1.5 cm for a target half a 32^3 voxel off)
        let start = self.push_pose(theta, 0.075);
        // one push along the chord to nearly shut: the door runs ahead of the gripper
        let end = self.push_pose(10.0f32.to_radians(), 0.03);
        vec![
            KeyframeAction::new(start.translation, start.rotation, false, false),
            KeyframeAction::new(end.translation, end.rotation, false, true),
        ]
    }
}
