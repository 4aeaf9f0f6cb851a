//! put_rubbish_in_bin (Living Room 9): a crumpled ball of rubbish and two tomatoes lie on the
//! table, the rubbish swapped at random with one of them; put the rubbish in the bin. Success:
//! the rubbish inside the bin's sensor (RLBench checks no release). Expert: grasp, lift, over
//! the bin, let go.

use super::common::{at, grasp_height, place_base, sample_apart, top_down};
use super::Task;
use crate::sim::executor::KeyframeAction;
use crate::sim::world::World;
use crate::sim::{Pose, Vector, TABLE_TOP_Z};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

const TEMPLATES: [&str; 5] = [
    "put rubbish in bin",
    "drop the rubbish into the bin",
    "pick up the rubbish and leave it in the trash can",
    "throw away the trash, leaving any other objects alone",
    "chuck way any rubbish on the table rubbish",
];
const BIN_H: f32 = 0.14;
const BIN_HALF: f32 = 0.08;
const RUBBISH_R: f32 = 0.022;

pub struct PutRubbishInBin {
    bin: Pose,
    rubbish: RigidBodyHandle,
    sensor: ColliderHandle,
}

pub fn build(world: &mut World, rng: &mut ChaCha8Rng, _variation: usize) -> Box<dyn Task> {
    let bin = place_base(rng, (-0.15, 0.05), (-0.25, 0.25), std::f32::consts::PI);
    let walls: Vec<(&str, [f32; 3], [f32; 3])> = vec![
        ("floor", [BIN_HALF, BIN_HALF, 0.005], [0.0, 0.0, 0.005]),
        ("wall_front", [0.005, BIN_HALF, BIN_H / 2.0], [BIN_HALF, 0.0, BIN_H / 2.0]),
        ("wall_back", [0.005, BIN_HALF, BIN_H / 2.0], [-BIN_HALF, 0.0, BIN_H / 2.0]),
        ("wall_left", [BIN_HALF, 0.005, BIN_H / 2.0], [0.0, -BIN_HALF, BIN_H / 2.0]),
        ("wall_right", [BIN_HALF, 0.005, BIN_H / 2.0], [0.0, BIN_HALF, BIN_H / 2.0]),
    ];
    let body = super::common::fixed_boxes(world, "bin", bin, &walls, [60, 60, 65]);
    let sensor = world.add_sensor(
        body,
        "bin/success",
        ColliderBuilder::cuboid(BIN_HALF - 0.01, BIN_HALF - 0.01, BIN_H / 2.0 - 0.01).translation(Vector::new(
            0.0,
            0.0,
            BIN_H / 2.0,
        )),
    );
    let mut placed = vec![(bin.translation.x, bin.translation.y)];
    let mut spots = Vec::new();
    for _ in 0..3 {
        let p = sample_apart(rng, (0.1, 0.45), (-0.3, 0.3), &placed, 0.1);
        placed.push(p);
        spots.push(p);
    }
    // RLBench swaps the rubbish's place with one of the tomatoes'
    let k = rng.random_range(0..3);
    spots.swap(0, k);
    let ball = |r: f32| ColliderBuilder::ball(r).density(300.0).friction(1.0);
    let rubbish = world.add_object(
        "rubbish",
        Pose::from_translation(Vector::new(spots[0].0, spots[0].1, TABLE_TOP_Z + RUBBISH_R)),
        ball(RUBBISH_R),
        [225, 225, 215],
        true,
    );
    for (i, s) in spots[1..].iter().enumerate() {
        world.add_object(
            &format!("tomato{}", i + 1),
            Pose::from_translation(Vector::new(s.0, s.1, TABLE_TOP_Z + 0.025)),
            ball(0.025),
            [210, 40, 30],
            true,
        );
    }
    for b in [rubbish] {
        if let Some(rb) = world.physics.bodies.get_mut(b) {
            rb.set_angular_damping(3.0);
        }
    }
    Box::new(PutRubbishInBin { bin, rubbish, sensor })
}

impl Task for PutRubbishInBin {
    fn instructions(&self) -> Vec<String> {
        super::common::owned(&TEMPLATES)
    }

    fn success(&mut self, world: &World) -> bool {
        world.detected(self.sensor, self.rubbish)
    }

    fn expert(&self, world: &World) -> Vec<KeyframeAction> {
        let p = world.body_pose(self.rubbish).translation;
        let z = grasp_height(p.z + RUBBISH_R, p.z - RUBBISH_R).min(p.z + 0.005);
        let rot = top_down(0.0);
        let over = at(&self.bin, [0.0, 0.0, BIN_H + 0.08]);
        vec![
            KeyframeAction::new(Vector::new(p.x, p.y, z + 0.1), rot, true, false),
            KeyframeAction::new(Vector::new(p.x, p.y, z), rot, false, false),
            KeyframeAction::new(Vector::new(p.x, p.y, TABLE_TOP_Z + BIN_H + 0.1), rot, false, false),
            KeyframeAction::new(over + Vector::new(0.0, 0.0, 0.01), rot, false, false),
            KeyframeAction::new(over + Vector::new(0.0, 0.0, 0.01), rot, true, false),
        ]
    }
}
