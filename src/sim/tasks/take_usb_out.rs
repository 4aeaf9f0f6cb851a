//! take_usb_out_of_computer (Living Room 11): a USB stick sits in a port on the front of a
//! desktop computer; pull it out and let go. Success (RLBench): the stick out of the port's
//! sensor and nothing grasped. Expert: grasp the stick, pull it along the port's axis, open.
//!
//! Sized for a 32^3 voxel policy (a voxel is 3.1 cm; its targets land up to half of one off): the
//! stick's body outside the port is 10 x 2 x 3 cm and is held 6 cm from the case, so a grasp off
//! by half a voxel on any axis still closes on it with the hand clear of the case; the plug goes
//! 1.5 cm into a port with 4 mm of play each side, and the pull is 15 cm, so that a pull direction
//! off by a voxel at its end drifts under 4 mm sideways while the plug is still in the port.

use super::common::{fixed_boxes, place_base, top_down, yaw_of};
use super::Task;
use crate::sim::executor::KeyframeAction;
use crate::sim::world::World;
use crate::sim::{Pose, Vector};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

const TEMPLATES: [&str; 5] = [
    "take usb out of computer",
    "remove the usb stick from its port",
    "retrieve the usb stick",
    "grasp the usb stick and slide it out of the pc",
    "get a hold of the usb stick and pull it out of the desktop computer",
];
/// Tower half extents; the port's height and its opening (half width, half height).
const TOWER: [f32; 3] = [0.1, 0.05, 0.14];
const PORT_Z: f32 = 0.1;
const PORT: [f32; 2] = [0.01, 0.005];
/// The plug: half length (along x), half width, half thickness; all of it inside the port.
const PLUG: [f32; 3] = [0.0075, 0.006, 0.0035];
/// The stick's body outside the port: half length, half width, half height (centred on the port).
const BODY: [f32; 3] = [0.05, 0.01, 0.015];
const PULL: f32 = 0.15;
/// Where the expert holds the body: 6 cm from the case, 2 cm in from its outer end.
const HOLD: f32 = 0.06;

pub struct TakeUsbOut {
    base: Pose,
    usb: RigidBodyHandle,
    sensor: ColliderHandle,
}

pub fn build(world: &mut World, rng: &mut ChaCha8Rng, _variation: usize) -> Box<dyn Task> {
    let base = place_base(rng, (-0.1, 0.15), (-0.2, 0.2), std::f32::consts::FRAC_PI_4);
    let (tx, ty, tz) = (TOWER[0], TOWER[1], TOWER[2]);
    let (pw, ph) = (PORT[0], PORT[1]);
    // the tower is solid but for the port: a slot 3 cm deep in its front face
    let depth = 0.03;
    let front_x = tx;
    let grey = [175, 175, 180];
    let body = fixed_boxes(
        world,
        "computer",
        base,
        &[
            ("case", [tx - depth / 2.0, ty, tz], [-depth / 2.0, 0.0, tz]),
            ("front_low", [depth / 2.0, ty, (PORT_Z - ph) / 2.0], [front_x - depth / 2.0, 0.0, (PORT_Z - ph) / 2.0]),
            (
                "front_high",
                [depth / 2.0, ty, (2.0 * tz - PORT_Z - ph) / 2.0],
                [front_x - depth / 2.0, 0.0, PORT_Z + ph + (2.0 * tz - PORT_Z - ph) / 2.0],
            ),
            (
                "front_left",
                [depth / 2.0, (ty - pw) / 2.0, ph],
                [front_x - depth / 2.0, -(pw + (ty - pw) / 2.0), PORT_Z],
            ),
            ("front_right", [depth / 2.0, (ty - pw) / 2.0, ph], [front_x - depth / 2.0, pw + (ty - pw) / 2.0, PORT_Z]),
        ],
        grey,
    );
    let sensor = world.add_sensor(
        body,
        "computer/success",
        ColliderBuilder::cuboid(0.012, pw, ph).translation(Vector::new(front_x - 0.012, 0.0, PORT_Z)),
    );
    // the stick's frame at the port's face: the plug behind it (-x), the body in front, the plug
    // resting on the port's floor
    let stick_pose = base * Pose::from_translation(Vector::new(front_x, 0.0, PORT_Z - ph + PLUG[2] + 0.0005));
    let usb = world.add_body(RigidBodyBuilder::dynamic().pose(stick_pose));
    world.add_part(
        usb,
        "usb/plug",
        ColliderBuilder::cuboid(PLUG[0], PLUG[1], PLUG[2])
            .translation(Vector::new(-PLUG[0], 0.0, 0.0))
            .density(800.0)
            .friction(0.3),
        [190, 190, 195],
    );
    world.add_part(
        usb,
        "usb",
        ColliderBuilder::cuboid(BODY[0], BODY[1], BODY[2])
            .translation(Vector::new(BODY[0] + 0.001, 0.0, 0.0))
            .density(200.0)
            .friction(0.6),
        [30, 60, 160],
    );
    world.graspable.push(usb);
    Box::new(TakeUsbOut { base, usb, sensor })
}

impl Task for TakeUsbOut {
    fn instructions(&self) -> Vec<String> {
        super::common::owned(&TEMPLATES)
    }

    fn success(&mut self, world: &World) -> bool {
        world.gripper.grasps.is_empty() && !world.detected(self.sensor, self.usb)
    }

    fn expert(&self, world: &World) -> Vec<KeyframeAction> {
        let u = world.body_pose(self.usb);
        // hold the body at its middle from above, fingers across its width
        let grip = u.transform_point(Vector::new(HOLD, 0.0, 0.0));
        let rot = top_down(yaw_of(self.base.rotation));
        let pull = self.base.rotation * Vector::new(PULL, 0.0, 0.0);
        let p = grip;
        vec![
            KeyframeAction::new(p, rot, false, false),
            KeyframeAction::new(p + pull, rot, false, true),
            KeyframeAction::new(p + pull, rot, true, false),
        ]
    }
}
