//! The simulator: a rapier3d world with a table under RLBench's workspace, a floating
//! parallel-jaw gripper, a keyframe executor and rasterised RGB-D + segmentation cameras.
//!
//! Frame conventions: world z up, metres. Gripper pose = the tool-centre point between the
//! finger pads; its local +z is the approach direction (a top-down grasp has local z pointing
//! down), the fingers close along local y. Cameras use the OpenCV convention (x right,
//! y down, z forward) and report metric depth along the optical axis.

pub mod camera;
pub mod executor;
pub mod gripper;
pub mod mesh;
pub mod raster;
pub mod scene;
pub mod tasks;
pub mod world;

pub use camera::{Camera, CameraRig, Frame, Intrinsics};
pub use executor::{Control, ExecError, ExecOutcome, Executor, KeyframeAction};
pub use gripper::Gripper;
pub use raster::Renderer;
pub use world::{PartId, World};

/// Re-exports of the math types used throughout (rapier's glam types).
pub use rapier3d::math::{Pose, Rotation, Vector};

/// RLBench's scene bounds: the workspace the policy acts in (min xyz, max xyz).
pub const WORKSPACE_MIN: [f32; 3] = [-0.3, -0.5, 0.6];
pub const WORKSPACE_MAX: [f32; 3] = [0.7, 0.5, 1.6];
/// Height of the table top (RLBench's table).
pub const TABLE_TOP_Z: f32 = 0.752;

/// Is a point inside the workspace cube?
pub fn in_workspace(p: Vector) -> bool {
    (0..3).all(|i| p[i] >= WORKSPACE_MIN[i] && p[i] <= WORKSPACE_MAX[i])
}
