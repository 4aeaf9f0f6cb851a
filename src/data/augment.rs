//! SE(3) augmentation as PerAct's (translation up to ±12.5 cm per axis, yaw ±45 degrees in
//! 5-degree steps), but one world-frame transform about the workspace centre is applied to both
//! the point cloud and the action (PerAct's own op is consistent only for top-down grasps), and
//! a draw whose action leaves the grid is redrawn (at most 100 tries, then no augmentation).

use crate::sim::{KeyframeAction, Pose, Rotation, Vector};
use crate::voxel::{ActionBins, GridSpec};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

pub use crate::config::setting::{AugmentRange as Range, MAX_SHIFT, MAX_YAW_DEG};
pub const YAW_STEP_DEG: i32 = 5;
const TRIES: usize = 100;

/// Draw a transform, apply it to `points` (in place, NaN stay NaN) and return the moved action
/// with the transform used (identity when no draw kept the action in the grid). PerAct's range.
pub fn augment(
    rng: &mut ChaCha8Rng,
    spec: &GridSpec,
    points: &mut [[f32; 3]],
    action: &KeyframeAction,
) -> (KeyframeAction, Pose) {
    augment_in(rng, spec, points, action, Range::PERACT)
}

/// [`augment`] within `range`.
pub fn augment_in(
    rng: &mut ChaCha8Rng,
    spec: &GridSpec,
    points: &mut [[f32; 3]],
    action: &KeyframeAction,
    range: Range,
) -> (KeyframeAction, Pose) {
    let bins = ActionBins::new(*spec);
    let b = spec.bounds;
    let centre = Vector::new((b[0] + b[3]) / 2.0, (b[1] + b[4]) / 2.0, (b[2] + b[5]) / 2.0);
    let steps = range.yaw_deg / YAW_STEP_DEG;
    let m = range.shift;
    for _ in 0..TRIES {
        let shift = Vector::new(rng.random_range(-m..=m), rng.random_range(-m..=m), rng.random_range(-m..=m));
        let yaw = ((rng.random_range(-steps..=steps) * YAW_STEP_DEG) as f32).to_radians();
        // about the centre: x' = R (x - c) + c + shift
        let t = Pose::from_translation(centre + shift)
            * Pose::from_rotation(Rotation::from_rotation_z(yaw))
            * Pose::from_translation(-centre);
        let moved = KeyframeAction::new(
            t.transform_point(action.position),
            t.rotation * action.rotation,
            action.gripper_open,
            action.ignore_collisions,
        );
        if bins.voxel_of(moved.position).is_some() {
            for p in points.iter_mut() {
                *p = t.transform_point(Vector::from_array(*p)).to_array();
            }
            return (moved, t);
        }
    }
    (*action, Pose::IDENTITY)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_transform_moves_points_and_action_together() {
        let spec = GridSpec::rlbench(32).unwrap();
        let mut rng = crate::util::rng_for(5, "augment-test");
        for _ in 0..200 {
            let action = KeyframeAction::new(Vector::new(0.1, 0.2, 0.9), Rotation::from_rotation_x(3.0), true, false);
            let orig = vec![[0.0, 0.0, 0.8], [0.3, -0.2, 1.0], [f32::NAN, 0.0, 0.0]];
            let mut pts = orig.clone();
            let (moved, t) = augment(&mut rng, &spec, &mut pts, &action);
            // rigid: the action keeps its distance to every point, and the gripper its attitude
            // relative to the scene
            for (p, q) in orig.iter().zip(&pts).take(2) {
                let d0 = (Vector::from_array(*p) - action.position).length();
                let d1 = (Vector::from_array(*q) - moved.position).length();
                assert!((d0 - d1).abs() < 1e-5);
            }
            assert!(pts[2][0].is_nan());
            assert!((moved.rotation - t.rotation * action.rotation).length() < 1e-6);
            // yaw only, in 5-degree steps, at most 45
            let yaw = t.rotation.to_euler(rapier3d::glamx::EulerRot::ZYX).0.to_degrees();
            assert!(yaw.abs() <= 45.0 + 1e-3 && ((yaw / 5.0).round() * 5.0 - yaw).abs() < 1e-2, "{yaw}");
            assert!(ActionBins::new(spec).voxel_of(moved.position).is_some());
        }
    }

    #[test]
    fn an_action_near_the_edge_is_redrawn_not_lost() {
        let spec = GridSpec::rlbench(16).unwrap();
        let mut rng = crate::util::rng_for(6, "augment-edge");
        let action = KeyframeAction::new(Vector::new(0.69, 0.49, 1.59), Rotation::IDENTITY, true, false);
        for _ in 0..100 {
            let (moved, _) = augment(&mut rng, &spec, &mut [], &action);
            assert!(ActionBins::new(spec).voxel_of(moved.position).is_some());
        }
    }

    #[test]
    fn a_narrower_range_bounds_the_shift_and_keeps_the_rotation_without_yaw() {
        let spec = GridSpec::rlbench(32).unwrap();
        let mut rng = crate::util::rng_for(7, "augment-range");
        let range = Range { shift: 0.05, yaw_deg: 0 };
        let q = Rotation::from_rotation_x(2.0);
        for _ in 0..200 {
            let action = KeyframeAction::new(Vector::new(0.2, 0.0, 1.0), q, false, true);
            let (moved, t) = augment_in(&mut rng, &spec, &mut [], &action, range);
            let d = moved.position - action.position;
            assert!(d.abs().max_element() <= 0.05 + 1e-6, "{d:?}");
            assert!((moved.rotation - q).length() < 1e-6 && (t.rotation - Rotation::IDENTITY).length() < 1e-6);
            assert_eq!((moved.gripper_open, moved.ignore_collisions), (false, true));
        }
    }
}
