//! open_window (Living Room 6): the sash hangs on a vertical hinge and is locked until its
//! handle has turned more than 80 degrees; success when the sash has opened more than 30
//! degrees (RLBench: `left_handle_joint` unlocks `left_window_joint`); yaw ±π/4. The sash opens
//! away from the camera. Expert: grasp the handle, turn it 85 degrees, let go, push the sash
//! open with the closed gripper (holding the handle while swinging the sash made rapier's
//! joint loop through the gripper blow up now and then).

use super::common::{at, fixed_boxes, gripper_facing, place_base, revolute_angle};
use super::Task;
use crate::sim::executor::KeyframeAction;
use crate::sim::world::World;
use crate::sim::{Pose, Rotation, Vector};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

const TEMPLATES: [&str; 4] = [
    "open left window",
    "rotate the handle to unlock the left window, then open it",
    "push the left window open",
    "use the handle to open the left window",
];
const SASH_W: f32 = 0.24;
const SASH_H: f32 = 0.3;
const HINGE: [f32; 3] = [0.0, -SASH_W / 2.0, 0.05];
/// Handle hub on the sash's outer face (sash frame), 7 cm from its free edge (room for the
/// fingers beside the frame's post).
/// The hub stands 3.8 cm off the sash's face on a spindle: the finger tips (1 cm past the
/// tool-centre point) then stop 2.8 cm short of the face, so a target half a 32^3 voxel (1.6 cm)
/// closer still clears the sash.
const HUB: [f32; 3] = [0.05, SASH_W - 0.07, SASH_H / 2.0];
const UNLOCK: f32 = 80.0f32 * std::f32::consts::PI / 180.0;
const SUCCESS_TURN: f32 = 30.0f32 * std::f32::consts::PI / 180.0;

pub struct OpenWindow {
    base: Pose,
    frame: RigidBodyHandle,
    sash: RigidBodyHandle,
    handle: RigidBodyHandle,
    sash_joint: ImpulseJointHandle,
    unlocked: bool,
}

pub fn build(world: &mut World, rng: &mut ChaCha8Rng, _variation: usize) -> Box<dyn Task> {
    let base = place_base(rng, (-0.15, 0.05), (-0.15, 0.15), std::f32::consts::FRAC_PI_4);
    let hw = SASH_W / 2.0 + 0.02;
    let top = HINGE[2] + SASH_H + 0.02;
    let white = [225, 225, 230];
    let frame = fixed_boxes(
        world,
        "window",
        base,
        &[
            ("sill", [0.03, hw + 0.02, HINGE[2] / 2.0], [0.0, 0.0, HINGE[2] / 2.0]),
            ("left_post", [0.02, 0.015, top / 2.0], [0.0, -hw, top / 2.0]),
            ("right_post", [0.02, 0.015, top / 2.0], [0.0, hw, top / 2.0]),
        ],
        white,
    );
    let sash_pose = base * Pose::from_translation(Vector::from_array(HINGE));
    let sash = world.add_body(RigidBodyBuilder::dynamic().pose(sash_pose).can_sleep(false));
    world.add_part(
        sash,
        "window/sash",
        ColliderBuilder::cuboid(0.012, SASH_W / 2.0 - 0.005, SASH_H / 2.0)
            .translation(Vector::new(0.0, SASH_W / 2.0, SASH_H / 2.0))
            .density(300.0),
        [150, 190, 220],
    );
    world.physics.insert_impulse_joint(
        frame,
        sash,
        super::common::hinge(Vector::Z, Vector::from_array(HINGE), Some([0.0, 100.0f32.to_radians()]), 1.0),
    );
    // the lock: a fixed joint beside the hinge, removed when the handle turns (changing the
    // hinge's limits in place, or its friction, let the sash fly open)
    let sash_joint = world.physics.insert_impulse_joint(
        frame,
        sash,
        FixedJointBuilder::new()
            .local_frame1(Pose::from_translation(Vector::from_array(HINGE)))
            .local_frame2(Pose::IDENTITY)
            .contacts_enabled(false),
    );
    let hub_pose = sash_pose * Pose::from_translation(Vector::from_array(HUB));
    let handle = world.add_body(RigidBodyBuilder::dynamic().pose(hub_pose).can_sleep(false));
    world.add_part(
        handle,
        "window/handle_hub",
        ColliderBuilder::cuboid(0.012, 0.012, 0.012).density(300.0),
        [90, 90, 95],
    );
    // the spindle from the hub back to 2 mm off the sash's face
    let spindle_half = (HUB[0] - 0.012 - 0.012 - 0.002) / 2.0;
    world.add_part(
        handle,
        "window/handle_spindle",
        ColliderBuilder::cuboid(spindle_half, 0.005, 0.005)
            .translation(Vector::new(-0.012 - spindle_half, 0.0, 0.0))
            .density(300.0),
        [90, 90, 95],
    );
    // the lever hangs down from the hub; turning it (about the sash's normal) lifts it sideways
    world.add_part(
        handle,
        "window/handle_lever",
        ColliderBuilder::cuboid(0.008, 0.008, 0.03).translation(Vector::new(0.0, 0.0, -0.04)).density(300.0),
        [90, 90, 95],
    );
    world.graspable.push(handle);
    // a reduced-coordinate joint: the handle can only turn on its hub
    world.physics.insert_multibody_joint(
        sash,
        handle,
        super::common::hinge(-Vector::X, Vector::from_array(HUB), Some([0.0, 100.0f32.to_radians()]), 0.3),
    );
    Box::new(OpenWindow { base, frame, sash, handle, sash_joint, unlocked: false })
}

impl OpenWindow {
    fn sash_angle(&self, world: &World) -> f32 {
        revolute_angle(world, self.frame, self.sash, Vector::Z)
    }

    fn handle_angle(&self, world: &World) -> f32 {
        revolute_angle(world, self.sash, self.handle, -Vector::X)
    }

    /// Gripper on the hub with the sash at `theta` and the handle turned by `turn`: approaching
    /// the sash face, fingers closing across the lever (sash y, turned with the handle).
    fn hub_pose(&self, theta: f32, turn: f32, back: f32) -> Pose {
        let sash = Rotation::from_rotation_z(theta);
        let p = Vector::from_array(HINGE) + sash * (Vector::from_array(HUB) + Vector::new(back, 0.0, 0.0));
        let handle = sash * Rotation::from_axis_angle(-Vector::X, turn);
        let rot = gripper_facing(self.base.rotation * (sash * -Vector::X), self.base.rotation * (handle * Vector::Y));
        Pose::from_parts(at(&self.base, p.to_array()), rot)
    }
}

impl OpenWindow {
    /// Closed gripper against the sash's face, above the handle and near the free edge, with
    /// the sash at `theta`, `gap` m off the face; fingers closing vertically.
    fn push_pose(&self, theta: f32, gap: f32) -> Pose {
        let sash = Rotation::from_rotation_z(theta);
        let p = Vector::from_array(HINGE) + sash * Vector::new(0.012 + gap, SASH_W - 0.03, SASH_H / 2.0 + 0.08);
        // the approach stays the closed sash's normal: turning with the sash would swing the
        // wrist into the frame's post
        let rot = gripper_facing(self.base.rotation * -Vector::X, self.base.rotation * Vector::Z);
        Pose::from_parts(at(&self.base, p.to_array()), rot)
    }
}

impl Task for OpenWindow {
    fn instructions(&self) -> Vec<String> {
        super::common::owned(&TEMPLATES)
    }

    fn step(&mut self, world: &mut World) {
        if !self.unlocked && self.handle_angle(world) > UNLOCK {
            self.unlocked = true;
            world.physics.remove_impulse_joint(self.sash_joint);
            world.physics.wake_up(self.sash, true);
        }
    }

    fn success(&mut self, world: &World) -> bool {
        self.sash_angle(world) > SUCCESS_TURN
    }

    fn expert(&self, _world: &World) -> Vec<KeyframeAction> {
        // 85 degrees: past the 80 degree unlock (rapier's revolute limit tore the joint when the
        // handle was driven to exactly 90)
        let quarter = 85.0f32.to_radians();
        let k = |p: Pose, open: bool, ignore: bool| KeyframeAction::new(p.translation, p.rotation, open, ignore);
        let d = |x: f32| x.to_radians();
        // (no separate pre-grasp: the planner brings the open fingers onto the hub)
        vec![
            k(self.hub_pose(0.0, 0.0, 0.0), false, false),
            k(self.hub_pose(0.0, quarter, 0.0), false, true),
            k(self.hub_pose(0.0, quarter, 0.0), true, true),
            k(self.hub_pose(0.0, quarter, 0.07), true, false),
            k(self.push_pose(0.0, 0.04), false, false),
            k(self.push_pose(d(50.0), 0.025), false, true),
        ]
    }
}
