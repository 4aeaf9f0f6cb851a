//! Pinhole cameras (OpenCV axes: x right, y down, z forward), frames of RGB, metric depth and
//! segmentation ids, and depth -> world point clouds.

use super::Pose;
use crate::config::sim::CamerasConfig;
use rapier3d::math::{Rotation, Vector};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub width: usize,
    pub height: usize,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

impl Intrinsics {
    /// Square pixels, principal point at the image centre, vertical field of view in degrees.
    pub fn from_fov(width: usize, height: usize, fov_deg: f32) -> Intrinsics {
        let fy = 0.5 * height as f32 / (0.5 * fov_deg.to_radians()).tan();
        Intrinsics { width, height, fx: fy, fy, cx: 0.5 * width as f32, cy: 0.5 * height as f32 }
    }

    /// Row-major 3x3 K matrix.
    pub fn matrix(&self) -> [[f32; 3]; 3] {
        [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]]
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub name: String,
    pub intrinsics: Intrinsics,
    /// Camera-to-world pose.
    pub pose: Pose,
}

impl Camera {
    /// A camera at `eye` looking at `target`, world z up.
    pub fn look_at(name: &str, eye: Vector, target: Vector, intrinsics: Intrinsics) -> Camera {
        let f = (target - eye).normalize();
        let up = if f.cross(Vector::Z).length() < 1e-4 { Vector::X } else { Vector::Z };
        let x = f.cross(up).normalize();
        let y = f.cross(x);
        let rot = Rotation::from_mat3(&rapier3d::glamx::Mat3::from_cols(x, y, f));
        Camera { name: name.to_string(), intrinsics, pose: Pose::from_parts(eye, rot) }
    }

    /// Unit ray direction (world frame) through the centre of pixel (u, v).
    pub fn ray_dir(&self, u: usize, v: usize) -> Vector {
        let k = &self.intrinsics;
        let d = Vector::new((u as f32 + 0.5 - k.cx) / k.fx, (v as f32 + 0.5 - k.cy) / k.fy, 1.0);
        self.pose.rotation * d.normalize()
    }

    /// World point of pixel (u, v) at metric depth `d` (along the optical axis).
    pub fn unproject(&self, u: usize, v: usize, d: f32) -> Vector {
        let k = &self.intrinsics;
        let p = Vector::new((u as f32 + 0.5 - k.cx) / k.fx * d, (v as f32 + 0.5 - k.cy) / k.fy * d, d);
        self.pose.transform_point(p)
    }

    /// Per-pixel world points (row-major, `width * height`); NaN where nothing was hit.
    pub fn world_points(&self, frame: &Frame) -> Vec<[f32; 3]> {
        let mut out = Vec::with_capacity(frame.depth.len());
        for v in 0..frame.height {
            for u in 0..frame.width {
                let d = frame.depth[v * frame.width + u];
                out.push(if d > 0.0 { self.unproject(u, v, d).to_array() } else { [f32::NAN; 3] });
            }
        }
        out
    }
}

/// One rendered image. Depth is metric along the optical axis; 0 means no surface.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub width: usize,
    pub height: usize,
    /// Row-major RGB, 3 bytes a pixel.
    pub rgb: Vec<u8>,
    pub depth: Vec<f32>,
    /// Segmentation id per pixel (`World::segmentation_names` maps it to a part name).
    pub seg: Vec<u16>,
}

impl Frame {
    pub fn new(width: usize, height: usize) -> Frame {
        Frame {
            width,
            height,
            rgb: vec![0; width * height * 3],
            depth: vec![0.0; width * height],
            seg: vec![0; width * height],
        }
    }
}

/// The policy's front camera and the ring of NeRF supervision views.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraRig {
    pub front: Camera,
    pub views: Vec<Camera>,
}

impl CameraRig {
    pub fn from_config(c: &CamerasConfig) -> CameraRig {
        let intr = Intrinsics::from_fov(c.width, c.height, c.fov_deg);
        let eye = Vector::from_array(c.front_position);
        let target = Vector::from_array(c.front_look_at);
        let front = Camera::look_at("front", eye, target, intr);
        let center = Vector::from_array(c.orbit_center);
        let view_intr = Intrinsics::from_fov(c.view_size, c.view_size, c.fov_deg);
        let views = (0..c.views)
            .map(|k| {
                let a = c.orbit_start_rad + k as f32 * c.orbit_step_rad;
                let orbit = Pose::from_parts(center, Rotation::from_rotation_z(a)) * Pose::from_translation(-center);
                let mut cam = front.clone();
                cam.intrinsics = view_intr;
                cam.name = format!("view{k:02}");
                cam.pose = orbit * front.pose;
                cam
            })
            .collect();
        CameraRig { front, views }
    }

    pub fn all(&self) -> impl Iterator<Item = &Camera> {
        std::iter::once(&self.front).chain(self.views.iter())
    }
}
