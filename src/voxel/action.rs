//! Keyframe actions to PerAct's discrete targets and back: translation -> voxel index (voxel
//! centre on the way back), rotation -> three Euler angles in 5-degree bins (72 per axis),
//! gripper open, ignore-collisions (reference notes sections 1 and 2).
//!
//! Rotation label (PerAct `helpers/utils.py`): quaternion normalised and negated if w < 0,
//! scipy `as_euler('xyz', degrees=True)` (extrinsic x, y, z = intrinsic Z-Y-X, glam's
//! `EulerRot::ZYX`), + 180, rounded to a bin, 72 wraps to 0. Decoding is `bin * 5 - 180`.
//!
//! Difference from PerAct: a translation beyond the grid's max bound is refused (`None`) rather
//! than silently clamped to the last voxel, so augmentation redraws it like a negative index.

use super::GridSpec;
use crate::sim::{KeyframeAction, Rotation, Vector};
use rapier3d::glamx::EulerRot;

pub const ROTATION_RESOLUTION_DEG: f32 = 5.0;
pub const ROTATION_BINS: usize = 72;

/// One discrete keyframe target.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub struct DiscreteAction {
    pub voxel: [usize; 3],
    pub rotation: [usize; 3],
    pub gripper_open: bool,
    pub ignore_collisions: bool,
}

/// Conversions for one grid.
#[derive(Debug, Clone, Copy)]
pub struct ActionBins {
    pub spec: GridSpec,
}

impl ActionBins {
    pub fn new(spec: GridSpec) -> ActionBins {
        ActionBins { spec }
    }

    /// Voxel of a point, or `None` outside the grid.
    pub fn voxel_of(&self, p: Vector) -> Option<[usize; 3]> {
        let res = self.spec.resolution();
        let min = self.spec.min();
        let mut idx = [0usize; 3];
        for i in 0..3 {
            let f = ((p[i] - min[i]) / (res + 1e-12)).floor();
            if !(f >= 0.0) {
                return None;
            }
            let f = f as usize;
            // exactly on the max bound belongs to the last voxel (PerAct's min(.., n - 1))
            if f > self.spec.size || (f == self.spec.size && p[i] > self.spec.bounds[3 + i] + 1e-6) {
                return None;
            }
            idx[i] = f.min(self.spec.size - 1);
        }
        Some(idx)
    }

    /// Centre of a voxel (what the policy's argmax decodes to).
    pub fn voxel_centre(&self, idx: [usize; 3]) -> Vector {
        let res = self.spec.resolution();
        let min = self.spec.min();
        Vector::new(
            min[0] + res * idx[0] as f32 + res / 2.0,
            min[1] + res * idx[1] as f32 + res / 2.0,
            min[2] + res * idx[2] as f32 + res / 2.0,
        )
    }

    /// Flat index of a voxel in `[X, Y, Z]` C order (the translation head's class).
    pub fn flat(&self, idx: [usize; 3]) -> usize {
        (idx[0] * self.spec.size + idx[1]) * self.spec.size + idx[2]
    }

    pub fn unflat(&self, i: usize) -> [usize; 3] {
        let n = self.spec.size;
        [i / (n * n), (i / n) % n, i % n]
    }

    pub fn discretize(&self, a: &KeyframeAction) -> Option<DiscreteAction> {
        Some(DiscreteAction {
            voxel: self.voxel_of(a.position)?,
            rotation: rotation_bins(a.rotation),
            gripper_open: a.gripper_open,
            ignore_collisions: a.ignore_collisions,
        })
    }

    pub fn continuous(&self, d: &DiscreteAction) -> KeyframeAction {
        KeyframeAction::new(
            self.voxel_centre(d.voxel),
            rotation_of_bins(d.rotation),
            d.gripper_open,
            d.ignore_collisions,
        )
    }
}

/// Extrinsic x, y, z Euler angles in degrees (scipy's `as_euler('xyz', degrees=True)`).
pub fn euler_xyz_deg(q: Rotation) -> [f32; 3] {
    let mut q = q.normalize();
    if q.w < 0.0 {
        q = -q;
    }
    let (z, y, x) = q.to_euler(EulerRot::ZYX);
    [x.to_degrees(), y.to_degrees(), z.to_degrees()]
}

pub fn rotation_bins(q: Rotation) -> [usize; 3] {
    euler_xyz_deg(q).map(|deg| {
        let b = ((deg + 180.0) / ROTATION_RESOLUTION_DEG).round() as i64;
        b.rem_euclid(ROTATION_BINS as i64) as usize
    })
}

pub fn rotation_of_bins(bins: [usize; 3]) -> Rotation {
    let a = bins.map(|b| (b as f32 * ROTATION_RESOLUTION_DEG - 180.0).to_radians());
    Rotation::from_euler(EulerRot::ZYX, a[2], a[1], a[0])
}

/// The expert as a voxel policy would act it out: every keyframe's position snapped to the
/// centre of its voxel in a grid of `voxel` metres whose alignment is drawn once per episode
/// (`offset`, each in `[0, voxel)`: augmentation and scene placement make every alignment
/// occur), its rotation snapped to the 5-degree bins. Run closed loop (stopping at the first
/// successful step) it is the ceiling a policy with a perfect voxel classifier reaches, and the
/// task designs keep it high at the CPU default's 32^3 grid (`tests/sim.rs`).
pub fn quantised_expert(
    ep: &mut crate::sim::tasks::Episode,
    voxel: f32,
    offset: [f32; 3],
) -> crate::sim::tasks::EpisodeResult {
    let actions: Vec<KeyframeAction> = ep.expert_actions().into_iter().map(|a| quantised(a, voxel, offset)).collect();
    ep.run_actions(&actions, true, &mut |_, _| {})
}

/// `a` as a voxel policy could name it: the position snapped to the centre of its voxel (side
/// `voxel`, the grid shifted by `offset`), the rotation to its 5-degree bins.
pub fn quantised(mut a: KeyframeAction, voxel: f32, offset: [f32; 3]) -> KeyframeAction {
    for (i, o) in offset.iter().enumerate() {
        let x = a.position[i] + o;
        a.position[i] = (x / voxel).floor() * voxel + voxel / 2.0 - o;
    }
    a.rotation = rotation_of_bins(rotation_bins(a.rotation));
    a
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    fn wrap_deg(d: f32) -> f32 {
        (d + 180.0).rem_euclid(360.0) - 180.0
    }

    #[test]
    fn translation_round_trip_is_within_half_a_voxel() {
        for size in [16, 32, 100] {
            let bins = ActionBins::new(GridSpec::rlbench(size).unwrap());
            let half = bins.spec.resolution() / 2.0;
            let mut rng = crate::util::rng_for(size as u64, "translation");
            for _ in 0..2000 {
                let p =
                    Vector::new(rng.random_range(-0.3..0.7), rng.random_range(-0.5..0.5), rng.random_range(0.6..1.6));
                let c = bins.voxel_centre(bins.voxel_of(p).unwrap());
                for i in 0..3 {
                    assert!((p[i] - c[i]).abs() <= half + 1e-5, "{p:?} -> {c:?} at {size}^3");
                }
                let idx = bins.voxel_of(p).unwrap();
                assert_eq!(bins.unflat(bins.flat(idx)), idx);
            }
        }
    }

    #[test]
    fn translation_outside_the_grid_is_refused() {
        let bins = ActionBins::new(GridSpec::rlbench(16).unwrap());
        assert_eq!(bins.voxel_of(Vector::new(-0.31, 0.0, 1.0)), None);
        assert_eq!(bins.voxel_of(Vector::new(0.2, 0.0, 1.7)), None);
        assert_eq!(bins.voxel_of(Vector::new(0.7, 0.5, 1.6)), Some([15, 15, 15]));
        assert_eq!(bins.voxel_of(Vector::new(-0.3, -0.5, 0.6)), Some([0, 0, 0]));
    }

    #[test]
    fn rotation_round_trip_is_within_half_a_bin() {
        let mut rng = crate::util::rng_for(3, "rotation");
        let mut n = 0;
        while n < 3000 {
            let q = Rotation::from_xyzw(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            )
            .normalize();
            let e = euler_xyz_deg(q);
            if e[1].abs() > 80.0 {
                continue; // near gimbal lock the Euler angles themselves are ill-defined
            }
            n += 1;
            let back = euler_xyz_deg(rotation_of_bins(rotation_bins(q)));
            for i in 0..3 {
                let d = wrap_deg(e[i] - back[i]).abs();
                assert!(d <= ROTATION_RESOLUTION_DEG / 2.0 + 1e-3, "{e:?} -> {back:?}");
            }
            // the quaternion's sign does not matter
            assert_eq!(rotation_bins(q), rotation_bins(-q));
        }
    }

    #[test]
    fn known_rotations_land_in_known_bins() {
        // identity: 0 degrees is bin 36 on every axis
        assert_eq!(rotation_bins(Rotation::IDENTITY), [36, 36, 36]);
        // a top-down gripper (pi about x): +-180 degrees wraps to bin 0 on x
        let down = Rotation::from_rotation_x(std::f32::consts::PI);
        assert_eq!(rotation_bins(down), [0, 36, 36]);
        // 90 degrees about z
        assert_eq!(rotation_bins(Rotation::from_rotation_z(std::f32::consts::FRAC_PI_2)), [36, 36, 54]);
    }

    #[test]
    fn discrete_action_round_trip() {
        let bins = ActionBins::new(GridSpec::rlbench(32).unwrap());
        let a = KeyframeAction::new(Vector::new(0.1, 0.2, 0.9), Rotation::from_rotation_z(0.3), false, true);
        let d = bins.discretize(&a).unwrap();
        let b = bins.continuous(&d);
        assert!((b.position - a.position).length() <= bins.spec.resolution() * 0.87);
        assert!(b.rotation.angle_between(a.rotation) <= (2.5f32 * 3f32.sqrt()).to_radians());
        assert!(!b.gripper_open && b.ignore_collisions);
        assert_eq!(bins.discretize(&b), Some(d));
    }
}
