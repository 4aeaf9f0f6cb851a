//! Simulator configuration (`configs/sim.toml`): physics step, gripper motion, cameras.

use super::{check_range, load_toml, parse_toml, ConfigError, Source};
use serde::Deserialize;
use std::path::Path;

/// The preset shipped in `configs/sim.toml`, compiled in.
pub const DEFAULT_SIM_TOML: &str = include_str!("../../configs/sim.toml");

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SimConfig {
    pub physics: PhysicsConfig,
    pub gripper: GripperConfig,
    pub cameras: CamerasConfig,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PhysicsConfig {
    /// Physics time step in seconds.
    pub dt: f32,
    /// Solver iterations per step (rapier's `num_solver_iterations`).
    pub solver_iterations: usize,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GripperConfig {
    /// Mean linear speed of the palm between keyframes, m/s.
    pub linear_speed: f32,
    /// Mean angular speed of the palm between keyframes, rad/s.
    pub angular_speed: f32,
    /// Finger speed when opening or closing, m/s (per finger).
    pub finger_speed: f32,
    /// Physics steps spent at rest at the end of every motion (the "stopped" frames that
    /// PerAct's keyframe rule looks for).
    pub settle_steps: usize,
    /// Spacing of the collision checks along a planned path, m.
    pub check_spacing: f32,
    /// A grasped object further than this from where the grasp holds it has slipped, m.
    pub slip_distance: f32,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CamerasConfig {
    /// Image width and height in pixels (front camera and NeRF views).
    pub width: usize,
    pub height: usize,
    /// Vertical field of view, degrees.
    pub fov_deg: f32,
    /// Front camera position and the point it looks at (world frame, z up).
    pub front_position: [f32; 3],
    pub front_look_at: [f32; 3],
    /// Extra NeRF views: the front camera orbiting the vertical axis through `orbit_center`,
    /// at angles `orbit_start_rad + k * orbit_step_rad`, k = 0..views (GNFactor: 21 views,
    /// steps 20..40 of 0.1 rad).
    pub views: usize,
    /// Side of the NeRF views' images in pixels (stored with every recorded frame).
    pub view_size: usize,
    pub orbit_center: [f32; 3],
    pub orbit_start_rad: f32,
    pub orbit_step_rad: f32,
}

impl SimConfig {
    /// The shipped preset.
    pub fn default_preset() -> Self {
        // The preset is part of the binary and covered by a test; failing here is a build bug.
        Self::from_toml(DEFAULT_SIM_TOML, Path::new("configs/sim.toml"))
            .unwrap_or_else(|e| panic!("built-in configs/sim.toml is invalid: {e}"))
    }

    /// Load from a file, or the built-in preset when `path` is `None`.
    pub fn load(path: Option<&Path>) -> Result<Self, ConfigError> {
        match path {
            None => Ok(Self::default_preset()),
            Some(p) => {
                let cfg: SimConfig = load_toml(p)?;
                cfg.validate(&Source(p.to_path_buf()))?;
                Ok(cfg)
            }
        }
    }

    pub fn from_toml(text: &str, origin: &Path) -> Result<Self, ConfigError> {
        let cfg: SimConfig = parse_toml(text, origin)?;
        cfg.validate(&Source(origin.to_path_buf()))?;
        Ok(cfg)
    }

    fn validate(&self, src: &Source) -> Result<(), ConfigError> {
        check_range(src, "physics.dt", self.physics.dt, 1e-4, 0.05)?;
        check_range(src, "physics.solver_iterations", self.physics.solver_iterations, 1, 64)?;
        let g = &self.gripper;
        check_range(src, "gripper.linear_speed", g.linear_speed, 0.01, 5.0)?;
        check_range(src, "gripper.angular_speed", g.angular_speed, 0.05, 20.0)?;
        check_range(src, "gripper.finger_speed", g.finger_speed, 0.005, 2.0)?;
        check_range(src, "gripper.settle_steps", g.settle_steps, 0, 1000)?;
        check_range(src, "gripper.check_spacing", g.check_spacing, 0.0005, 0.02)?;
        check_range(src, "gripper.slip_distance", g.slip_distance, 0.001, 0.5)?;
        let c = &self.cameras;
        check_range(src, "cameras.width", c.width, 8, 2048)?;
        check_range(src, "cameras.height", c.height, 8, 2048)?;
        check_range(src, "cameras.fov_deg", c.fov_deg, 5.0, 150.0)?;
        check_range(src, "cameras.views", c.views, 0, 256)?;
        check_range(src, "cameras.view_size", c.view_size, 8, 1024)?;
        let d: f32 = (0..3).map(|i| (c.front_position[i] - c.front_look_at[i]).powi(2)).sum();
        if d.sqrt() < 1e-3 {
            return Err(src.invalid(
                "cameras.front_look_at",
                format!("{:?}", c.front_look_at),
                "a point different from cameras.front_position",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn preset_parses() {
        let c = SimConfig::default_preset();
        assert_eq!(c.cameras.width, 128);
        assert_eq!(c.cameras.height, 128);
    }

    #[test]
    fn unknown_key_is_named() {
        let text = DEFAULT_SIM_TOML.replace("[physics]", "[physics]\nbogus_key = 3");
        let err = SimConfig::from_toml(&text, Path::new("my.toml")).unwrap_err().to_string();
        assert!(err.contains("my.toml"), "{err}");
        assert!(err.contains("bogus_key"), "{err}");
        assert!(err.contains("solver_iterations"), "lists the allowed keys: {err}");
    }

    #[test]
    fn bad_value_is_named_with_range() {
        let text = DEFAULT_SIM_TOML.replace("width = 128", "width = 3");
        let err = SimConfig::from_toml(&text, Path::new("c.toml")).unwrap_err().to_string();
        assert!(err.contains("cameras.width"), "{err}");
        assert!(err.contains("= 3"), "{err}");
        assert!(err.contains("between 8 and 2048"), "{err}");
    }
}
