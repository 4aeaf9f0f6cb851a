//! open_wine_bottle (Kitchen 4): the cap turns on a revolute joint about the bottle's axis; once
//! it has turned past 150 degrees it comes free (RLBench re-parents it in `step()`), and success
//! is the cap out of the `cap_detector` volume at the neck. Expert: grasp the cap,
//! twist 175 degrees, lift 10 cm.
//!
//! Difference from RLBench: there the cap is not a registered graspable and the real gripper's
//! friction turns it; our gripper holds only graspables, so the cap is registered. The bottle is
//! fixed (RLBench: free) and the cap is 5 cm tall (RLBench: ~3 cm), so that a target quantised to
//! a 32^3 grid still twists the cap (see `tests/sim.rs`, quantised experts).
//!
//! The expert grasps the round cap at one fixed yaw, so the twist's end (that yaw + 175 degrees)
//! is fixed too. Until format `nbagent-episode-2` the yaw was drawn at random for each episode,
//! which no observation shows (README, "What the demonstrations must show").

use super::common::{place_base, top_down};
use super::Task;
use crate::sim::executor::KeyframeAction;
use crate::sim::world::World;
use crate::sim::{Pose, Rotation, Vector};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

const TEMPLATES: [&str; 3] =
    ["open wine bottle", "screw open the wine bottle", "unscrew the bottle cap then remove it from the wine bottle"];
const BODY_R: f32 = 0.035;
const BODY_H: f32 = 0.2;
const NECK_R: f32 = 0.014;
const NECK_H: f32 = 0.08;
const CAP_R: f32 = 0.018;
/// A tall cap held 1.5 cm below its top: the finger tips stay 2.5 cm above the cap's bottom, so a
/// target half a 32^3 voxel (1.6 cm) low still twists without the fingers sweeping through the neck.
const CAP_H: f32 = 0.05;
const GRIP_BELOW_TOP: f32 = 0.015;
const RELEASE_TURN: f32 = 150.0f32 * std::f32::consts::PI / 180.0;

pub struct OpenWineBottle {
    bottle: RigidBodyHandle,
    cap: RigidBodyHandle,
    joint: Option<MultibodyJointHandle>,
    detector: ColliderHandle,
}

/// The grasp's yaw (fingers closing along world y).
const GRASP_YAW: f32 = 0.0;

fn upright(h: f32, r: f32, z: f32) -> ColliderBuilder {
    ColliderBuilder::cylinder(h / 2.0, r)
        .rotation(Vector::new(std::f32::consts::FRAC_PI_2, 0.0, 0.0))
        .translation(Vector::new(0.0, 0.0, z))
}

pub fn build(world: &mut World, rng: &mut ChaCha8Rng, _variation: usize) -> Box<dyn Task> {
    let base = place_base(rng, (0.0, 0.35), (-0.25, 0.25), 0.0);
    // fixed (standing in a holder): with a free bottle, twisting a cap held off its axis by a
    // quantised target turns the whole bottle on the table rather than the cap on the bottle
    let bottle = world.add_body(RigidBodyBuilder::fixed().pose(base));
    world.add_part(
        bottle,
        "wine_bottle/body",
        upright(BODY_H, BODY_R, BODY_H / 2.0).density(2500.0).friction(1.0),
        [30, 90, 40],
    );
    world.add_part(
        bottle,
        "wine_bottle/neck",
        upright(NECK_H, NECK_R, BODY_H + NECK_H / 2.0).density(2500.0),
        [30, 90, 40],
    );
    let top = BODY_H + NECK_H;
    let cap_pose = base * Pose::from_translation(Vector::new(0.0, 0.0, top));
    let cap = world.add_body(RigidBodyBuilder::dynamic().pose(cap_pose).can_sleep(false).angular_damping(1.0));
    world.add_part(cap, "wine_bottle/cap", upright(CAP_H, CAP_R, CAP_H / 2.0 - 0.005).density(800.0), [150, 30, 40]);
    world.graspable.push(cap);
    let joint = super::common::hinge(Vector::Z, Vector::new(0.0, 0.0, top), None, 0.1);
    // a multibody (reduced-coordinate) joint: the cap cannot be pulled off the bottle's axis,
    // only turned; with an impulse joint a random grasp could yank it off without unscrewing
    let joint = world.physics.insert_multibody_joint(bottle, cap, joint);
    // the detector rides on the bottle: knocking the bottle over does not uncap it
    let detector = world.add_sensor(bottle, "wine_bottle/cap_detector", upright(0.05, 0.03, top + 0.01));
    Box::new(OpenWineBottle { bottle, cap, joint, detector })
}

impl OpenWineBottle {
    /// The cap's turn on its joint (the multibody joint starts at 0).
    fn turn(&self, world: &World) -> f32 {
        super::common::revolute_angle(world, self.bottle, self.cap, Vector::Z)
    }
}

impl Task for OpenWineBottle {
    fn instructions(&self) -> Vec<String> {
        super::common::owned(&TEMPLATES)
    }

    fn step(&mut self, world: &mut World) {
        if let Some(j) = self.joint {
            let mut t = self.turn(world);
            if t > std::f32::consts::PI {
                t -= 2.0 * std::f32::consts::PI;
            } else if t < -std::f32::consts::PI {
                t += 2.0 * std::f32::consts::PI;
            }
            if t.abs() > RELEASE_TURN {
                world.physics.remove_multibody_joint(j);
                self.joint = None;
            }
        }
    }

    fn success(&mut self, world: &World) -> bool {
        !world.detected(self.detector, self.cap)
    }

    fn expert(&self, world: &World) -> Vec<KeyframeAction> {
        let c = world.body_pose(self.cap);
        let p = c.translation + Vector::new(0.0, 0.0, CAP_H - 0.005 - GRIP_BELOW_TOP);
        let rot = top_down(GRASP_YAW);
        let twisted = Rotation::from_rotation_z(175.0f32.to_radians()) * rot;
        vec![
            // the planner lifts over the neck on its own: no separate pre-grasp pose
            KeyframeAction::new(p, rot, false, false),
            KeyframeAction::new(p, twisted, false, true),
            KeyframeAction::new(p + Vector::new(0.0, 0.0, 0.1), twisted, false, true),
        ]
    }
}
