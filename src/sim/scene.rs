//! Named scenes that `nbagent render` and the benchmarks build. The skills of the Kitchen and
//! Living Room suites join this table as they land (`sim::tasks`); until then it holds the
//! simulator-core scene: the table, the gripper and twenty objects.

use super::world::World;
use super::TABLE_TOP_Z;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SceneError {
    #[error("unknown skill `{name}`; known: {allowed}")]
    UnknownSkill { name: String, allowed: String },
    #[error("skill `{skill}` has {count} variation(s): variation {variation} does not exist (use 0..{count})")]
    BadVariation { skill: String, variation: usize, count: usize },
}

/// A scene builder: `(world, rng, variation)`.
pub type BuildFn = fn(&mut World, &mut ChaCha8Rng, usize);

pub struct SceneSpec {
    pub name: &'static str,
    pub variations: usize,
    pub build: BuildFn,
}

/// Every scene `nbagent render --skill` accepts.
pub const SCENES: &[SceneSpec] = &[SceneSpec { name: "tabletop", variations: 1, build: build_tabletop }];

pub fn lookup(name: &str) -> Result<&'static SceneSpec, SceneError> {
    SCENES.iter().find(|s| s.name == name).ok_or_else(|| SceneError::UnknownSkill {
        name: name.to_string(),
        allowed: SCENES.iter().map(|s| s.name).collect::<Vec<_>>().join(", "),
    })
}

impl SceneSpec {
    /// Build the scene into `world` and let it settle for `settle_steps` physics steps.
    pub fn build_into(
        &self,
        world: &mut World,
        rng: &mut ChaCha8Rng,
        variation: usize,
        settle_steps: usize,
    ) -> Result<(), SceneError> {
        if variation >= self.variations {
            return Err(SceneError::BadVariation { skill: self.name.to_string(), variation, count: self.variations });
        }
        (self.build)(world, rng, variation);
        for _ in 0..settle_steps {
            world.step();
        }
        Ok(())
    }
}

pub const PALETTE: [[u8; 3]; 10] = [
    [220, 50, 47],
    [38, 139, 210],
    [133, 153, 0],
    [181, 137, 0],
    [211, 54, 130],
    [42, 161, 152],
    [203, 75, 22],
    [108, 113, 196],
    [240, 240, 240],
    [30, 30, 30],
];

/// Number of objects in the "typical scene" of the benchmarks.
pub const TABLETOP_OBJECTS: usize = 20;

/// The table, the gripper and twenty boxes, cylinders and balls at random places and yaws,
/// at least 9 cm apart, inside the workspace.
pub fn build_tabletop(world: &mut World, rng: &mut ChaCha8Rng, _variation: usize) {
    let mut placed: Vec<(f32, f32)> = Vec::new();
    let mut tries = 0;
    while placed.len() < TABLETOP_OBJECTS && tries < 10_000 {
        tries += 1;
        let x = rng.random_range(-0.2..0.6);
        let y = rng.random_range(-0.4..0.4);
        if placed.iter().any(|&(px, py)| (px - x).powi(2) + (py - y).powi(2) < 0.09f32.powi(2)) {
            continue;
        }
        let i = placed.len();
        placed.push((x, y));
        let yaw = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
        let color = PALETTE[rng.random_range(0..PALETTE.len())];
        let kind = i % 3;
        let (collider, half_height, name) = match kind {
            0 => {
                let (hx, hy, hz) =
                    (rng.random_range(0.01..0.03), rng.random_range(0.01..0.03), rng.random_range(0.01..0.04));
                (ColliderBuilder::cuboid(hx, hy, hz), hz, format!("box{i}"))
            }
            1 => {
                let (r, hh) = (rng.random_range(0.015..0.03), rng.random_range(0.015..0.05));
                // parry cylinders are along local y: stand them up
                (
                    ColliderBuilder::cylinder(hh, r).rotation(Vector::new(std::f32::consts::FRAC_PI_2, 0.0, 0.0)),
                    hh,
                    format!("cylinder{i}"),
                )
            }
            _ => {
                let r = rng.random_range(0.015..0.03);
                (ColliderBuilder::ball(r), r, format!("ball{i}"))
            }
        };
        let pose =
            Pose::from_parts(Vector::new(x, y, TABLE_TOP_Z + half_height + 0.001), Rotation::from_rotation_z(yaw));
        let damping = if kind == 2 { 2.0 } else { 0.0 };
        let body = world.add_body(RigidBodyBuilder::dynamic().pose(pose).angular_damping(damping));
        world.add_part(body, &name, collider.density(500.0).friction(0.8), color);
        world.graspable.push(body);
    }
}
