//! Helpers shared by the skills: placement, gripper orientations, joint readings, templates.

use crate::sim::world::World;
use crate::sim::{Pose, Rotation, Vector, TABLE_TOP_Z};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::Mat3;
use rapier3d::prelude::*;

/// A task's base pose: RLBench places the task at a random x, y on the table with a random
/// yaw in `±yaw_bound` (its default bound is ±π; tasks narrow it).
pub fn place_base(rng: &mut ChaCha8Rng, x: (f32, f32), y: (f32, f32), yaw_bound: f32) -> Pose {
    let px = rng.random_range(x.0..=x.1);
    let py = rng.random_range(y.0..=y.1);
    let yaw = if yaw_bound > 0.0 { rng.random_range(-yaw_bound..=yaw_bound) } else { 0.0 };
    Pose::from_parts(Vector::new(px, py, TABLE_TOP_Z), Rotation::from_rotation_z(yaw))
}

/// Gripper orientation from its approach direction (local z) and the axis the fingers close
/// along (local y); `close_axis` is made orthogonal to `approach`.
pub fn gripper_facing(approach: Vector, close_axis: Vector) -> Rotation {
    let z = approach.normalize();
    let y = (close_axis - z * close_axis.dot(z)).normalize();
    let x = y.cross(z);
    Rotation::from_mat3(&Mat3::from_cols(x, y, z)).normalize()
}

/// Pointing straight down, fingers closing along the horizontal direction at angle `yaw`
/// from world +y.
pub fn top_down(yaw: f32) -> Rotation {
    gripper_facing(-Vector::Z, Rotation::from_rotation_z(yaw) * Vector::Y)
}

/// Angle of a revolute joint: rotation of `b2` relative to `b1` about `axis` (in `b1`'s frame),
/// in (-π, π].
pub fn revolute_angle(world: &World, b1: RigidBodyHandle, b2: RigidBodyHandle, axis: Vector) -> f32 {
    let q = world.body_pose(b1).rotation.inverse() * world.body_pose(b2).rotation;
    let s = Vector::new(q.x, q.y, q.z).dot(axis.normalize());
    let mut a = 2.0 * s.atan2(q.w);
    if a > std::f32::consts::PI {
        a -= 2.0 * std::f32::consts::PI;
    } else if a <= -std::f32::consts::PI {
        a += 2.0 * std::f32::consts::PI;
    }
    a
}

/// Offset of a prismatic joint: displacement of `b2`'s origin along `axis` (in `b1`'s frame).
pub fn prismatic_offset(world: &World, b1: RigidBodyHandle, b2: RigidBodyHandle, axis: Vector) -> f32 {
    let p = world.body_pose(b1).inverse_transform_point(world.body_pose(b2).translation);
    p.dot(axis.normalize())
}

/// Fill RLBench's `%s` placeholders with `word`.
pub fn fill(templates: &[&str], word: &str) -> Vec<String> {
    templates.iter().map(|t| t.replace("%s", word)).collect()
}

/// RLBench's colour list (`rlbench/const.py`), name and RGB in [0, 1].
pub const COLORS: [(&str, [f32; 3]); 20] = [
    ("red", [1.0, 0.0, 0.0]),
    ("maroon", [0.5, 0.0, 0.0]),
    ("lime", [0.0, 1.0, 0.0]),
    ("green", [0.0, 0.5, 0.0]),
    ("blue", [0.0, 0.0, 1.0]),
    ("navy", [0.0, 0.0, 0.5]),
    ("yellow", [1.0, 1.0, 0.0]),
    ("cyan", [0.0, 1.0, 1.0]),
    ("magenta", [1.0, 0.0, 1.0]),
    ("silver", [0.75, 0.75, 0.75]),
    ("gray", [0.5, 0.5, 0.5]),
    ("orange", [1.0, 0.5, 0.0]),
    ("olive", [0.5, 0.5, 0.0]),
    ("purple", [0.5, 0.0, 0.5]),
    ("teal", [0.0, 0.5, 0.5]),
    ("azure", [0.0, 0.5, 1.0]),
    ("violet", [0.5, 0.0, 1.0]),
    ("rose", [1.0, 0.0, 0.5]),
    ("black", [0.0, 0.0, 0.0]),
    ("white", [1.0, 1.0, 1.0]),
];

pub fn rgb8(c: [f32; 3]) -> [u8; 3] {
    // pure black would vanish against shadows: lift it a little
    let f = |v: f32| (25.0 + v * 230.0) as u8;
    [f(c[0]), f(c[1]), f(c[2])]
}

/// A fixed body at `pose` made of boxes given as (name, half extents, centre in the body frame).
pub fn fixed_boxes(
    world: &mut World,
    object: &str,
    pose: Pose,
    boxes: &[(&str, [f32; 3], [f32; 3])],
    color: [u8; 3],
) -> RigidBodyHandle {
    let body = world.add_body(RigidBodyBuilder::fixed().pose(pose));
    for (part, h, c) in boxes {
        world.add_part(
            body,
            &format!("{object}/{part}"),
            ColliderBuilder::cuboid(h[0], h[1], h[2]).translation(Vector::from_array(*c)),
            color,
        );
    }
    body
}

/// `pose * p` for a point given in a task's base frame.
pub fn at(base: &Pose, p: [f32; 3]) -> Vector {
    base.transform_point(Vector::from_array(p))
}

/// Keep at least `min_dist` between sampled 2-D points; `None` after many failed tries.
pub fn sample_apart(
    rng: &mut ChaCha8Rng,
    x: (f32, f32),
    y: (f32, f32),
    others: &[(f32, f32)],
    min_dist: f32,
) -> (f32, f32) {
    let mut best = (x.0, y.0);
    let mut best_d = -1.0;
    for _ in 0..200 {
        let p = (rng.random_range(x.0..=x.1), rng.random_range(y.0..=y.1));
        let d = others.iter().map(|o| ((o.0 - p.0).powi(2) + (o.1 - p.1).powi(2)).sqrt()).fold(f32::MAX, f32::min);
        if d >= min_dist {
            return p;
        }
        if d > best_d {
            best_d = d;
            best = p;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn top_down_points_down_with_fingers_along_yaw() {
        let r = top_down(0.0);
        assert!((r * Vector::Z - -Vector::Z).length() < 1e-6);
        assert!((r * Vector::Y - Vector::Y).length() < 1e-6);
        let r = top_down(std::f32::consts::FRAC_PI_2);
        assert!((r * Vector::Y - -Vector::X).length() < 1e-6);
    }

    #[test]
    fn templates_fill_every_placeholder() {
        let t = fill(&["open the %s drawer", "grip the %s handle and pull the %s drawer open"], "top");
        assert_eq!(t[1], "grip the top handle and pull the top drawer open");
    }
}

/// RLBench's `ConditionSet(order_matters=True)`: conditions must become true in order; the
/// index is sticky, so the set stays met once the last one has been.
#[derive(Debug, Clone, Default)]
pub struct OrderedConditions {
    next: usize,
}

impl OrderedConditions {
    /// Advance with the current truth of each condition; true once all were met in order.
    pub fn update(&mut self, now: &[bool]) -> bool {
        while self.next < now.len() && now[self.next] {
            self.next += 1;
        }
        self.next == now.len()
    }
}

/// Heading of a body's local x axis in the world xy plane.
pub fn yaw_of(rot: Rotation) -> f32 {
    let x = rot * Vector::X;
    x.y.atan2(x.x)
}

/// Height for the tool-centre point when grasping from above an object whose top and bottom
/// are at `top` and `bottom`: 2 cm into it, but the finger tips (1 cm below the TCP) stay 2 mm
/// above its bottom.
pub fn grasp_height(top: f32, bottom: f32) -> f32 {
    (top - 0.02).max(bottom + 0.012)
}

/// Joint friction: a velocity motor towards rest whose torque (or force) is capped, so a joint
/// holds still under small loads and turns only while something pushes it (real hinges and
/// screw caps do; a free joint keeps spinning after a brush and makes success too easy).
pub fn revolute_with_friction(b: RevoluteJointBuilder, max_torque: f32) -> RevoluteJointBuilder {
    b.motor_model(MotorModel::ForceBased).motor_velocity(0.0, 50.0).motor_max_force(max_torque)
}

/// The hinge of an articulated part: a revolute joint about `axis` through `anchor` (both in the
/// parent's frame, the child's origin on the axis), contacts between the two off, and capped
/// friction.
pub fn hinge(axis: Vector, anchor: Vector, limits: Option<[f32; 2]>, friction: f32) -> RevoluteJointBuilder {
    let mut b =
        RevoluteJointBuilder::new(axis).local_anchor1(anchor).local_anchor2(Vector::ZERO).contacts_enabled(false);
    if let Some(l) = limits {
        b = b.limits(l);
    }
    revolute_with_friction(b, friction)
}

/// The templates of a skill without placeholders, owned.
pub fn owned(templates: &[&str]) -> Vec<String> {
    templates.iter().map(|s| s.to_string()).collect()
}

pub fn prismatic_with_friction(b: PrismaticJointBuilder, max_force: f32) -> PrismaticJointBuilder {
    b.motor_model(MotorModel::ForceBased).motor_velocity(0.0, 200.0).motor_max_force(max_force)
}
