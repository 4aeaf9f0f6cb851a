//! hang_frame_on_hanger (Living Room 3): a picture frame stands in a holder; hang it on the
//! hanger's peg. Success (RLBench): the frame's detector part inside the hanger's sensor and
//! nothing grasped. Expert: grasp the frame's top edge, lift it out, bring its wire over the
//! peg's middle, lower it to just above the peg, let go.
//!
//! Difference from RLBench: the hanger is a narrow stand with a 6 cm peg (a lip at its tip)
//! rather than a wall hook, so the gripper's palm has room beside it; the frame hangs by a wire 5
//! cm behind it on spacers (the `frame_detector`), which has to come to rest on the peg. Scene
//! version 2 (docs/simulator.md).

use super::common::{at, fixed_boxes, place_base, sample_apart, top_down, yaw_of};
use super::Task;
use crate::sim::executor::KeyframeAction;
use crate::sim::world::World;
use crate::sim::{Pose, Rotation, Vector, TABLE_TOP_Z};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

const TEMPLATES: [&str; 4] = [
    "hang frame on hanger",
    "hang the picture up",
    "hang the picture frame up on the wall",
    "place the frame on the hanger",
];
/// Frame: half width (y), half height (z), half thickness (x).
const FW: f32 = 0.08;
const FH: f32 = 0.06;
const FT: f32 = 0.005;
/// The wire: 5 cm behind the plate's back (frame -x), 3 cm below the top, between two spacers.
const WIRE_X: f32 = -(FT + 0.05);
const WIRE_Z: f32 = FH - 0.03;
const WIRE_HALF: f32 = 0.002;
const SPACER_Y: f32 = 0.03;
/// Peg height above the table and its reach from the pole's face (hanger frame +x), with a lip
/// at its tip. Sized for a 32^3 voxel policy (a voxel is 3.1 cm; its targets land up to half of
/// one off): the wire is brought over the peg's middle, so half a voxel either way still lands it
/// on the peg, and the plate 5 cm in front of the wire then still clears the peg's tip.
const PEG_Z: f32 = 0.3;
const PEG_REACH: f32 = 0.06;
const LIP: [f32; 2] = [0.003, 0.006];
/// The frame is let go this far above resting on the peg: more than half a voxel, so the release
/// never presses the wire into the peg, and it drops onto it.
const RELEASE: f32 = 0.018;
const HOLDER_Z: f32 = 0.02;

pub struct HangFrame {
    hanger: Pose,
    frame: RigidBodyHandle,
    sensor: ColliderHandle,
}

pub fn build(world: &mut World, rng: &mut ChaCha8Rng, _variation: usize) -> Box<dyn Task> {
    let hanger = place_base(rng, (-0.15, 0.0), (-0.25, 0.25), 0.0);
    let stand = fixed_boxes(
        world,
        "hanger",
        hanger,
        &[
            ("foot", [0.05, 0.05, 0.008], [0.0, 0.0, 0.008]),
            ("pole", [0.01, 0.01, PEG_Z / 2.0 + 0.02], [0.0, 0.0, PEG_Z / 2.0 + 0.02]),
            ("peg", [PEG_REACH / 2.0, 0.004, 0.004], [0.01 + PEG_REACH / 2.0, 0.0, PEG_Z]),
            ("lip", [LIP[0], 0.004, LIP[1]], [0.01 + PEG_REACH - LIP[0], 0.0, PEG_Z + 0.004 + LIP[1]]),
        ],
        [110, 110, 115],
    );
    let sensor = world.add_sensor(
        stand,
        "hanger/success",
        ColliderBuilder::cuboid(PEG_REACH / 2.0, 0.015, 0.006).translation(Vector::new(
            0.01 + PEG_REACH / 2.0,
            0.0,
            PEG_Z + 0.008,
        )),
    );
    // the holder: two rails on the table that keep the frame upright, facing the hanger's way
    let (hx, hy) = sample_apart(rng, (0.15, 0.4), (-0.25, 0.25), &[(hanger.translation.x, hanger.translation.y)], 0.25);
    let yaw = rng.random_range(-0.3f32..0.3);
    let holder = Pose::from_parts(Vector::new(hx, hy, TABLE_TOP_Z), Rotation::from_rotation_z(yaw));
    let rail = |x: f32| ([0.004, FW + 0.01, HOLDER_Z / 2.0], [x, 0.0, HOLDER_Z / 2.0]);
    let (r1, r2) = (rail(FT + 0.005), rail(-(FT + 0.005)));
    fixed_boxes(world, "holder", holder, &[("rail_front", r1.0, r1.1), ("rail_back", r2.0, r2.1)], [90, 60, 40]);
    // frame: a plate in its local y-z plane, a wire across its back on two spacers
    let frame_pose = holder * Pose::from_translation(Vector::new(0.0, 0.0, FH + 0.002));
    let frame = world.add_body(RigidBodyBuilder::dynamic().pose(frame_pose));
    let wood = [170, 120, 50];
    world.add_part(frame, "frame/plate", ColliderBuilder::cuboid(FT, FW, FH).density(500.0), wood);
    world.add_part(
        frame,
        "frame/picture",
        ColliderBuilder::cuboid(0.001, FW - 0.015, FH - 0.015).translation(Vector::new(FT + 0.001, 0.0, 0.0)),
        [70, 130, 190],
    );
    world.add_part(
        frame,
        "frame/frame_detector",
        ColliderBuilder::cuboid(WIRE_HALF, SPACER_Y, WIRE_HALF)
            .translation(Vector::new(WIRE_X, 0.0, WIRE_Z))
            .density(500.0),
        [60, 60, 60],
    );
    for s in [-1.0f32, 1.0] {
        world.add_part(
            frame,
            "frame/spacer",
            ColliderBuilder::cuboid((-WIRE_X - FT) / 2.0 + WIRE_HALF, 0.003, 0.003)
                .translation(Vector::new((WIRE_X - FT) / 2.0, s * SPACER_Y, WIRE_Z))
                .density(500.0),
            [60, 60, 60],
        );
    }
    world.graspable.push(frame);
    Box::new(HangFrame { hanger, frame, sensor })
}

impl Task for HangFrame {
    fn instructions(&self) -> Vec<String> {
        super::common::owned(&TEMPLATES)
    }

    fn success(&mut self, world: &World) -> bool {
        world.gripper.grasps.is_empty() && world.detected(self.sensor, self.frame)
    }

    fn expert(&self, world: &World) -> Vec<KeyframeAction> {
        let f = world.body_pose(self.frame);
        // hold the top edge outside the wire's span, fingers across the thickness (frame x)
        let grip_local = Vector::new(0.0, -(SPACER_Y + 0.03), FH - 0.02);
        let grip = f.transform_point(grip_local);
        let rot = top_down(yaw_of(f.rotation) - std::f32::consts::FRAC_PI_2);
        // at the hanger: the frame upright facing +x, its wire over the peg's middle. The gripper
        // pose follows from how the frame sits in the hand (it may lean in its holder).
        let hold = Pose::from_parts(grip, rot).inv_mul(&f);
        let frame_at_peg = |lift: f32| {
            let wire = at(&self.hanger, [0.01 + PEG_REACH / 2.0, 0.0, PEG_Z + 0.004 + WIRE_HALF + lift]);
            let origin = wire - self.hanger.rotation * Vector::new(WIRE_X, 0.0, WIRE_Z);
            Pose::from_parts(origin, self.hanger.rotation) * hold.inverse()
        };
        let lift = Vector::new(0.0, 0.0, 0.15);
        let key = |p: Pose, open: bool| KeyframeAction::new(p.translation, p.rotation, open, false);
        vec![
            KeyframeAction::new(grip, rot, false, false),
            KeyframeAction::new(grip + lift, rot, false, false),
            // above the peg by more than the frame's height, then straight down over it
            key(frame_at_peg(0.05), false),
            key(frame_at_peg(RELEASE), false),
            key(frame_at_peg(RELEASE), true),
        ]
    }
}
