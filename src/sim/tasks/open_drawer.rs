//! open_drawer (Living Room 5): a cabinet of three drawers on prismatic joints; success when the
//! named drawer is out more than 15 cm (RLBench `JointCondition(drawer_joint_<opt>, 0.15)`);
//! yaw ±π/8. Variations: bottom, middle, top. Expert: in front of the handle, grasp it, pull
//! 20 cm, let go, back off.

use super::common::{at, fill, gripper_facing, place_base, prismatic_offset, prismatic_with_friction};
use super::Task;
use crate::sim::executor::KeyframeAction;
use crate::sim::world::World;
use crate::sim::{Pose, Vector};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

const TEMPLATES: [&str; 3] =
    ["open the %s drawer", "grip the %s handle and pull the %s drawer open", "slide the %s drawer open"];
pub const LEVELS: [&str; 3] = ["bottom", "middle", "top"];
/// Drawer centre heights above the table, the cabinet's half depth and half width.
const LEVEL_Z: [f32; 3] = [0.08, 0.22, 0.36];
pub const CAB_HX: f32 = 0.15;
const CAB_HY: f32 = 0.16;
const DRAWER_HZ: f32 = 0.055;
/// Handle position in the drawer frame (the drawer body origin is its tray centre).
const HANDLE_X: f32 = CAB_HX + 0.04;
const SUCCESS_OUT: f32 = 0.15;

pub struct Cabinet {
    pub base: Pose,
    pub body: RigidBodyHandle,
    pub drawers: Vec<RigidBodyHandle>,
}

/// The cabinet at `base` (front facing the base's +x) with its three drawers; each drawer is a
/// tray with a front panel and a handle bar, and carries a sensor volume inside it.
pub fn build_cabinet(world: &mut World, base: Pose) -> (Cabinet, Vec<ColliderHandle>) {
    let height = LEVEL_Z[2] + DRAWER_HZ + 0.02;
    let wood = [150, 110, 80];
    let body = super::common::fixed_boxes(
        world,
        "cabinet",
        base,
        &[
            ("back", [0.01, CAB_HY, height / 2.0], [-CAB_HX, 0.0, height / 2.0]),
            ("left", [CAB_HX, 0.01, height / 2.0], [0.0, -CAB_HY, height / 2.0]),
            ("right", [CAB_HX, 0.01, height / 2.0], [0.0, CAB_HY, height / 2.0]),
            ("top", [CAB_HX, CAB_HY, 0.01], [0.0, 0.0, height]),
            ("bottom", [CAB_HX, CAB_HY, 0.01], [0.0, 0.0, 0.01]),
        ],
        wood,
    );
    let mut drawers = Vec::new();
    let mut sensors = Vec::new();
    for (i, z) in LEVEL_Z.iter().enumerate() {
        let pose = base * Pose::from_translation(Vector::new(0.0, 0.0, *z));
        let d = world.add_body(RigidBodyBuilder::dynamic().pose(pose).can_sleep(false));
        let name = LEVELS[i];
        let (hx, hy, hz) = (CAB_HX - 0.015, CAB_HY - 0.015, DRAWER_HZ);
        let add = |world: &mut World, part: &str, h: [f32; 3], c: [f32; 3], color: [u8; 3]| {
            world.add_part(
                d,
                &format!("cabinet/{name}_drawer_{part}"),
                ColliderBuilder::cuboid(h[0], h[1], h[2]).translation(Vector::from_array(c)).density(300.0),
                color,
            );
        };
        add(world, "front", [0.01, CAB_HY - 0.005, hz], [CAB_HX - 0.005, 0.0, 0.0], [190, 150, 110]);
        add(world, "floor", [hx, hy, 0.005], [0.0, 0.0, -hz + 0.005], [130, 95, 70]);
        add(world, "back", [0.005, hy, hz * 0.7], [-hx, 0.0, -hz * 0.3], [130, 95, 70]);
        add(world, "side_l", [hx, 0.005, hz * 0.7], [0.0, -hy, -hz * 0.3], [130, 95, 70]);
        add(world, "side_r", [hx, 0.005, hz * 0.7], [0.0, hy, -hz * 0.3], [130, 95, 70]);
        add(world, "handle", [0.008, 0.06, 0.008], [HANDLE_X, 0.0, 0.0], [60, 60, 60]);
        for s in [-1.0f32, 1.0] {
            add(world, "handle_post", [0.018, 0.006, 0.006], [CAB_HX + 0.018, s * 0.05, 0.0], [60, 60, 60]);
        }
        world.graspable.push(d);
        let joint = prismatic_with_friction(
            PrismaticJointBuilder::new(Vector::X)
                .local_anchor1(Vector::new(0.0, 0.0, *z))
                .local_anchor2(Vector::ZERO)
                .limits([0.0, 0.25])
                .contacts_enabled(false),
            3.0,
        );
        world.physics.insert_impulse_joint(body, d, joint);
        sensors.push(world.add_sensor(
            d,
            &format!("cabinet/success_{name}"),
            ColliderBuilder::cuboid(hx - 0.02, hy - 0.02, 0.03).translation(Vector::new(0.0, 0.0, -hz + 0.04)),
        ));
        drawers.push(d);
    }
    (Cabinet { base, body, drawers }, sensors)
}

impl Cabinet {
    pub fn opening(&self, world: &World, level: usize) -> f32 {
        prismatic_offset(world, self.body, self.drawers[level], Vector::X)
    }

    /// Keyframes that open drawer `level` by `pull` m and let go.
    pub fn open_keyframes(&self, world: &World, level: usize, pull: f32) -> Vec<KeyframeAction> {
        let out = self.opening(world, level);
        let z = LEVEL_Z[level];
        // facing the handle: approach -x (cabinet frame), fingers closing vertically
        let rot = gripper_facing(self.base.rotation * -Vector::X, Vector::Z);
        let p = |dx: f32| at(&self.base, [HANDLE_X + out + dx, 0.0, z]);
        vec![
            KeyframeAction::new(p(0.1), rot, true, false),
            KeyframeAction::new(p(0.0), rot, false, false),
            KeyframeAction::new(p(pull), rot, false, true),
            KeyframeAction::new(p(pull), rot, true, true),
            KeyframeAction::new(p(pull + 0.08), rot, true, false),
        ]
    }

    /// Top surface height (cabinet frame).
    pub fn top_z() -> f32 {
        LEVEL_Z[2] + DRAWER_HZ + 0.03
    }

    /// Centre of the floor of drawer `level` pulled out by `out`, in the world.
    pub fn drawer_floor(&self, level: usize, out: f32) -> Vector {
        at(&self.base, [out, 0.0, LEVEL_Z[level] - DRAWER_HZ + 0.01])
    }
}

pub struct OpenDrawer {
    cabinet: Cabinet,
    level: usize,
}

pub fn build(world: &mut World, rng: &mut ChaCha8Rng, variation: usize) -> Box<dyn Task> {
    let base = place_base(rng, (-0.2, 0.05), (-0.2, 0.2), std::f32::consts::FRAC_PI_8);
    let (cabinet, _) = build_cabinet(world, base);
    Box::new(OpenDrawer { cabinet, level: variation })
}

impl Task for OpenDrawer {
    fn instructions(&self) -> Vec<String> {
        fill(&TEMPLATES, LEVELS[self.level])
    }

    fn success(&mut self, world: &World) -> bool {
        self.cabinet.opening(world, self.level) > SUCCESS_OUT
    }

    fn expert(&self, world: &World) -> Vec<KeyframeAction> {
        self.cabinet.open_keyframes(world, self.level, 0.2)
    }
}
