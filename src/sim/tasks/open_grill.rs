//! open_grill (Kitchen 3): the lid turns on a horizontal rear hinge; success when it has turned
//! more than 50 degrees (RLBench `JointCondition(lid_joint, 50°)`); yaw ±π/2. Expert: above the
//! handle, grasp it, raise the lid along its arc in two poses.

use super::common::{at, fixed_boxes, gripper_facing, place_base, revolute_angle};
use super::Task;
use crate::sim::executor::KeyframeAction;
use crate::sim::world::World;
use crate::sim::{Pose, Rotation, Vector};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

const TEMPLATES: [&str; 4] = [
    "open the grill",
    "grasp tha handle and raise the cover up to open the grill",
    "open the bbq",
    "open the barbecue",
];
/// Grill body: 24 x 36 cm, its top (the grate) 12 cm above the table.
pub const GRILL_TOP: f32 = 0.12;
pub const GRILL_HALF: [f32; 2] = [0.12, 0.18];
/// Lid hinge (rear top edge) and handle position in the lid frame.
const HINGE: [f32; 3] = [-0.12, 0.0, GRILL_TOP];
/// The bar stands 9 cm clear of the lid's front edge: open jaws around it keep 3 cm from the lid,
/// more than the half-voxel error (1.6 cm) of a 32^3 grid's target.
const HANDLE: [f32; 3] = [0.33, 0.0, 0.03];
/// Where the lid's front edge is, in the lid frame.
const LID_FRONT: f32 = 2.0 * GRILL_HALF[0];
const SUCCESS_TURN: f32 = 50.0f32 * std::f32::consts::PI / 180.0;

/// The grill's fixed body (legs, bowl, grate) at `base`.
pub fn grill_body(world: &mut World, base: Pose) -> RigidBodyHandle {
    let (hx, hy) = (GRILL_HALF[0], GRILL_HALF[1]);
    let body = fixed_boxes(
        world,
        "grill",
        base,
        &[("stand", [0.04, 0.04, 0.03], [0.0, 0.0, 0.03]), ("bowl", [hx, hy, 0.03], [0.0, 0.0, GRILL_TOP - 0.03])],
        [40, 40, 45],
    );
    world.add_part(
        body,
        "grill/grate",
        ColliderBuilder::cuboid(hx - 0.01, hy - 0.01, 0.002).translation(Vector::new(0.0, 0.0, GRILL_TOP + 0.002)),
        [120, 120, 125],
    );
    body
}

pub struct OpenGrill {
    base: Pose,
    body: RigidBodyHandle,
    lid: RigidBodyHandle,
    start: f32,
}

pub fn build(world: &mut World, rng: &mut ChaCha8Rng, _variation: usize) -> Box<dyn Task> {
    // yaw ±π/2 as RLBench; the handle faces +x at yaw 0
    let base = place_base(rng, (0.05, 0.25), (-0.15, 0.15), std::f32::consts::FRAC_PI_2);
    let body = grill_body(world, base);
    let lid_pose = base * Pose::from_translation(Vector::from_array(HINGE));
    let lid = world.add_body(RigidBodyBuilder::dynamic().pose(lid_pose).angular_damping(1.0).can_sleep(false));
    world.add_part(
        lid,
        "grill/lid",
        ColliderBuilder::cuboid(GRILL_HALF[0], GRILL_HALF[1], 0.02)
            .translation(Vector::new(GRILL_HALF[0], 0.0, 0.025))
            .density(300.0),
        [30, 30, 35],
    );
    world.add_part(
        lid,
        "grill/handle",
        ColliderBuilder::cuboid(0.01, 0.07, 0.008).translation(Vector::from_array(HANDLE)).density(300.0),
        [170, 170, 175],
    );
    for (i, s) in [-1.0f32, 1.0].iter().enumerate() {
        world.add_part(
            lid,
            &format!("grill/handle_post{i}"),
            ColliderBuilder::cuboid((HANDLE[0] - LID_FRONT) / 2.0, 0.006, 0.006).translation(Vector::new(
                (HANDLE[0] + LID_FRONT) / 2.0,
                s * 0.06,
                0.03,
            )),
            [170, 170, 175],
        );
    }
    world.graspable.push(lid);
    // axis -y: a positive angle lifts the front of the lid
    let joint = super::common::hinge(-Vector::Y, Vector::from_array(HINGE), Some([0.0, 100.0f32.to_radians()]), 1.0);
    world.physics.insert_impulse_joint(body, lid, joint);
    Box::new(OpenGrill { base, body, lid, start: 0.0 })
}

impl OpenGrill {
    fn angle(&self, world: &World) -> f32 {
        revolute_angle(world, self.body, self.lid, -Vector::Y)
    }

    /// Gripper pose holding the handle with the lid at `theta`: pointing down at theta = 0 and
    /// turning with the lid, fingers closing across the handle bar (lid-local x).
    fn handle_pose(&self, theta: f32, lift: f32) -> Pose {
        let turn = Rotation::from_axis_angle(-Vector::Y, theta);
        let p = Vector::from_array(HINGE) + turn * Vector::from_array(HANDLE);
        let approach = turn * -Vector::Z;
        let pos = at(&self.base, p.to_array()) + self.base.rotation * (-approach * lift);
        Pose::from_parts(pos, gripper_facing(self.base.rotation * approach, self.base.rotation * (turn * Vector::X)))
    }
}

impl Task for OpenGrill {
    fn instructions(&self) -> Vec<String> {
        super::common::owned(&TEMPLATES)
    }

    fn success(&mut self, world: &World) -> bool {
        (self.angle(world) - self.start).abs() > SUCCESS_TURN
    }

    fn expert(&self, world: &World) -> Vec<KeyframeAction> {
        let theta = self.angle(world);
        let above = self.handle_pose(theta, 0.1);
        let grasp = self.handle_pose(theta, 0.0);
        let mid = self.handle_pose(theta + 42.0f32.to_radians(), 0.0);
        // 85 degrees against the 50 needed: a grasp off the bar's centre (a quantised target) lags the arc
        let up = self.handle_pose(theta + 85.0f32.to_radians(), 0.0);
        vec![
            KeyframeAction::new(above.translation, above.rotation, true, false),
            KeyframeAction::new(grasp.translation, grasp.rotation, false, false),
            KeyframeAction::new(mid.translation, mid.rotation, false, true),
            KeyframeAction::new(up.translation, up.rotation, false, true),
        ]
    }
}
