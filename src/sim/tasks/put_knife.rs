//! put_knife_on_chopping_board (Kitchen 8): slide the knife out of its block and put it down on
//! the chopping board. Success: RLBench's ordered condition set [knife detected over the board,
//! then nothing grasped]. The block's place is sampled on the table.
//!
//! The block, its slot and the standing knife look the same turned by half a turn, so the
//! expert takes the knife's yaw modulo 180 degrees, in [-90, 90): the grasp and the way the knife
//! is laid on the board follow what the camera sees. Until format `nbagent-episode-2` they
//! followed the knife's full yaw (the block's, drawn in +-180 degrees), which made two
//! same-looking scenes' demonstrations half a turn apart (README, "What the demonstrations must
//! show").

use super::common::{at, place_base, sample_apart, top_down, yaw_of, OrderedConditions};
use super::Task;
use crate::sim::executor::KeyframeAction;
use crate::sim::world::World;
use crate::sim::{Pose, Rotation, Vector, TABLE_TOP_Z};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

const TEMPLATES: [&str; 5] = [
    "put the knife on the chopping board",
    "slide the knife out of the knife block and put it down on the chopping board",
    "place the knife on the chopping board",
    "pick up the knife and leave it on the chopping board",
    "move the knife from the holder to the chopping board",
];
/// Blade: half thickness (x), half width (y), half length (z); handle above it.
const BLADE: [f32; 3] = [0.003, 0.014, 0.06];
const HANDLE: [f32; 3] = [0.008, 0.011, 0.035];
const SLOT_FLOOR: f32 = 0.02;
const BLOCK_TOP: f32 = 0.12;
const BOARD: [f32; 3] = [0.09, 0.13, 0.01];
/// Where the expert holds the handle, below its top.
const GRIP_BELOW_TOP: f32 = 0.02;

/// A yaw of a half-turn-symmetric object as the camera sees it: `yaw` modulo pi, in [-pi/2, pi/2).
pub fn half_turn_yaw(yaw: f32) -> f32 {
    let pi = std::f32::consts::PI;
    (yaw + pi / 2.0).rem_euclid(pi) - pi / 2.0
}

pub struct PutKnife {
    knife: RigidBodyHandle,
    board_pose: Pose,
    sensor: ColliderHandle,
    order: OrderedConditions,
}

pub fn build(world: &mut World, rng: &mut ChaCha8Rng, _variation: usize) -> Box<dyn Task> {
    let block = place_base(rng, (0.0, 0.35), (-0.3, 0.3), std::f32::consts::PI);
    let bxy = (block.translation.x, block.translation.y);
    let (x, y) = sample_apart(rng, (-0.05, 0.4), (-0.3, 0.3), &[bxy], 0.3);
    let board_yaw = rng.random_range(-0.5f32..0.5);
    let board_pose = Pose::from_parts(Vector::new(x, y, TABLE_TOP_Z), Rotation::from_rotation_z(board_yaw));
    // the block: four walls around a slot 2 mm wider than the blade, on a floor
    let (sx, sy) = (BLADE[0] + 0.002, BLADE[1] + 0.003);
    let (ox, oy) = (0.035, 0.04);
    let hz = (BLOCK_TOP - SLOT_FLOOR) / 2.0;
    let zc = SLOT_FLOOR + hz;
    super::common::fixed_boxes(
        world,
        "knife_block",
        block,
        &[
            ("floor", [ox, oy, SLOT_FLOOR / 2.0], [0.0, 0.0, SLOT_FLOOR / 2.0]),
            ("front", [(ox - sx) / 2.0, oy, hz], [sx + (ox - sx) / 2.0, 0.0, zc]),
            ("back", [(ox - sx) / 2.0, oy, hz], [-(sx + (ox - sx) / 2.0), 0.0, zc]),
            ("left", [sx, (oy - sy) / 2.0, hz], [0.0, sy + (oy - sy) / 2.0, zc]),
            ("right", [sx, (oy - sy) / 2.0, hz], [0.0, -(sy + (oy - sy) / 2.0), zc]),
        ],
        [110, 70, 40],
    );
    let board = world.add_body(RigidBodyBuilder::fixed().pose(board_pose));
    world.add_part(
        board,
        "chopping_board/board",
        ColliderBuilder::cuboid(BOARD[0], BOARD[1], BOARD[2]).translation(Vector::new(0.0, 0.0, BOARD[2])),
        [215, 185, 140],
    );
    let sensor = world.add_sensor(
        board,
        "chopping_board/success",
        ColliderBuilder::cuboid(BOARD[0], BOARD[1], 0.04).translation(Vector::new(0.0, 0.0, 2.0 * BOARD[2] + 0.04)),
    );
    // knife body origin at the blade's bottom centre, standing in the slot
    let knife_pose = block * Pose::from_translation(Vector::new(0.0, 0.0, SLOT_FLOOR + 0.001));
    let knife = world.add_body(RigidBodyBuilder::dynamic().pose(knife_pose));
    world.add_part(
        knife,
        "knife/blade",
        ColliderBuilder::cuboid(BLADE[0], BLADE[1], BLADE[2])
            .translation(Vector::new(0.0, 0.0, BLADE[2]))
            .density(3000.0),
        [200, 200, 210],
    );
    world.add_part(
        knife,
        "knife/handle",
        ColliderBuilder::cuboid(HANDLE[0], HANDLE[1], HANDLE[2])
            .translation(Vector::new(0.0, 0.0, 2.0 * BLADE[2] + HANDLE[2]))
            .density(800.0),
        [30, 30, 30],
    );
    world.graspable.push(knife);
    Box::new(PutKnife { knife, board_pose, sensor, order: OrderedConditions::default() })
}

impl Task for PutKnife {
    fn instructions(&self) -> Vec<String> {
        super::common::owned(&TEMPLATES)
    }

    fn success(&mut self, world: &World) -> bool {
        let now = [world.detected(self.sensor, self.knife), world.gripper.grasps.is_empty()];
        self.order.update(&now)
    }

    fn expert(&self, world: &World) -> Vec<KeyframeAction> {
        let k = world.body_pose(self.knife);
        // held 2 cm below the handle's top: the palm (4 cm above the tool-centre point) then
        // clears the top by 2 cm and the fingers hold 3 cm of handle, so a target half a 32^3
        // voxel (1.6 cm) off in height still grasps without the palm meeting the handle
        let grip_along = 2.0 * BLADE[2] + 2.0 * HANDLE[2] - GRIP_BELOW_TOP;
        let handle_mid = k.transform_point(Vector::new(0.0, 0.0, grip_along));
        // fingers across the knife's thickness (its local x)
        let rot = top_down(half_turn_yaw(yaw_of(k.rotation)) + std::f32::consts::FRAC_PI_2);
        let lift = Vector::new(0.0, 0.0, 0.17);
        // over the board: turn 90 degrees about the gripper's x, so the knife lies flat along
        // the approach axis, with the fingers closing vertically
        let flat = rot * Rotation::from_rotation_x(std::f32::consts::FRAC_PI_2);
        let along = flat * Vector::Z; // from the handle towards the blade tip
        let knife_centre_offset = grip_along - (BLADE[2] + HANDLE[2]); // grip -> knife middle
        let board_top = self.board_pose.translation.z + 2.0 * BOARD[2];
        let over = at(&self.board_pose, [0.0, 0.0, 0.0]) - along * knife_centre_offset;
        vec![
            KeyframeAction::new(handle_mid + Vector::new(0.0, 0.0, 0.1), rot, true, false),
            KeyframeAction::new(handle_mid, rot, false, false),
            KeyframeAction::new(handle_mid + lift, rot, false, false),
            KeyframeAction::new(Vector::new(over.x, over.y, board_top + 0.2), flat, false, false),
            KeyframeAction::new(Vector::new(over.x, over.y, board_top + 0.085), flat, true, false),
        ]
    }
}
