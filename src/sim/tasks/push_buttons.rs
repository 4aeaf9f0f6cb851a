//! push_buttons (Living Room 7): three sprung buttons of different colours; push the first n
//! named ones in order. Success: RLBench's ordered condition set over the first n buttons'
//! joints (pressed past 1 mm). Buttons are sampled at least 10 cm apart.
//!
//! Variations (18, the paper's count): 6 colour triples x n in {1, 2, 3}; variation v uses
//! RLBench's colours 3(v/3)..3(v/3)+2 as the buttons and presses the first 1 + v%3 of them. A
//! pressed button stays down and darkens (see lamp_on), so the state is visible.

use super::common::{rgb8, sample_apart, OrderedConditions, COLORS};
use super::lamp_on::Button;
use super::Task;
use crate::sim::executor::KeyframeAction;
use crate::sim::world::World;
use crate::sim::{Pose, Rotation, Vector, TABLE_TOP_Z};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

pub const VARIATIONS: usize = 18;

pub struct PushButtons {
    buttons: Vec<Button>,
    names: Vec<&'static str>,
    n: usize,
    order: OrderedConditions,
}

pub fn build(world: &mut World, rng: &mut ChaCha8Rng, variation: usize) -> Box<dyn Task> {
    let set = variation / 3;
    let n = 1 + variation % 3;
    let mut placed: Vec<(f32, f32)> = Vec::new();
    let mut buttons = Vec::new();
    let mut names = Vec::new();
    for i in 0..3 {
        let (x, y) = sample_apart(rng, (0.0, 0.4), (-0.3, 0.3), &placed, 0.12);
        placed.push((x, y));
        let (name, rgb) = COLORS[3 * set + i];
        let yaw = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
        let pose = Pose::from_parts(Vector::new(x, y, TABLE_TOP_Z), Rotation::from_rotation_z(yaw));
        buttons.push(Button::add(world, &format!("{name}_button"), pose, 0.02, rgb8(rgb)));
        names.push(name);
    }
    Box::new(PushButtons { buttons, names, n, order: OrderedConditions::default() })
}

impl Task for PushButtons {
    fn instructions(&self) -> Vec<String> {
        let seq = |first: &str, then: &str| {
            let mut s = first.replace("%s", self.names[0]);
            for name in &self.names[1..self.n] {
                s.push_str(&then.replace("%s", name));
            }
            s
        };
        vec![
            seq("push the %s button", ", then push the %s button"),
            seq("press the %s button", ", then press the %s button"),
            seq("push down the button with the %s base", ", then the %s one"),
        ]
    }

    fn step(&mut self, world: &mut World) {
        for b in &mut self.buttons {
            let dark = [b.color[0] / 3, b.color[1] / 3, b.color[2] / 3];
            b.update(world, 0.001, dark);
        }
    }

    fn success(&mut self, _world: &World) -> bool {
        let now: Vec<bool> = self.buttons[..self.n].iter().map(|b| b.latched).collect();
        // a wrong button pressed first does not break the sequence in RLBench either: the
        // conditions only look at the buttons to press
        self.order.update(&now)
    }

    fn expert(&self, world: &World) -> Vec<KeyframeAction> {
        let mut out = Vec::new();
        for (i, b) in self.buttons[..self.n].iter().enumerate() {
            out.extend(b.press_keyframes(world, i + 1 == self.n));
        }
        out
    }
}
