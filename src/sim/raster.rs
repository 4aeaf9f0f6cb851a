//! A z-buffer rasteriser for the simulator's cameras: RGB (flat Lambert shading in object
//! colours), metric depth and segmentation ids, one pass.
//!
//! Rasterising the colliders' triangle meshes gives the same depth as ray casting them
//! (1/z is interpolated, which is exact on planar triangles; a test compares against rapier's
//! ray caster), at a fraction of the cost: rapier's BVH ray casts run at ~2.3 M rays/s on this
//! machine, ~7 ms for a 128x128 frame, where the 2 ms budget needs ~8 M.

use super::camera::{Camera, Frame};
use super::world::World;
use rapier3d::math::Vector;

pub const BACKGROUND: [u8; 3] = [40, 42, 50];
const NEAR: f32 = 0.01;
const AMBIENT: f32 = 0.35;

/// Reusable scratch buffers; one renderer per thread.
#[derive(Default)]
pub struct Renderer {
    cam_verts: Vec<Vector>,
}

impl Renderer {
    pub fn new() -> Renderer {
        Renderer::default()
    }

    /// Render `world` through `cam` into `frame` (resized to the camera's image size).
    pub fn render(&mut self, world: &World, cam: &Camera, frame: &mut Frame) {
        let k = cam.intrinsics;
        let (w, h) = (k.width, k.height);
        if frame.width != w || frame.height != h {
            *frame = Frame::new(w, h);
        }
        frame.depth.fill(f32::INFINITY);
        frame.seg.fill(0);
        for px in frame.rgb.chunks_exact_mut(3) {
            px.copy_from_slice(&BACKGROUND);
        }
        let world_to_cam = cam.pose.inverse();
        // key light from above, a little to the front-left; expressed in camera coordinates
        let light = world_to_cam.rotation * Vector::new(0.35, 0.25, 1.0).normalize();
        let tan_x = (0.5 * w as f32 + 1.0) / k.fx;
        let tan_y = (0.5 * h as f32 + 1.0) / k.fy;

        for (idx, part) in world.parts.iter().enumerate() {
            let Some(mesh) = &part.mesh else { continue };
            let Some(collider) = world.physics.colliders.get(part.collider) else {
                continue;
            };
            let to_cam = world_to_cam * *collider.position();
            // cull by bounding sphere against the near plane and the side planes
            let c = to_cam.transform_point(mesh.center);
            let r = mesh.radius;
            if c.z + r < NEAR
                || c.x - r > c.z.max(0.0) * tan_x + r * tan_x
                || -c.x - r > c.z.max(0.0) * tan_x + r * tan_x
                || c.y - r > c.z.max(0.0) * tan_y + r * tan_y
                || -c.y - r > c.z.max(0.0) * tan_y + r * tan_y
            {
                continue;
            }
            self.cam_verts.clear();
            self.cam_verts.extend(mesh.vertices.iter().map(|v| to_cam.transform_point(*v)));
            let seg = (idx + 1) as u16;
            for t in &mesh.triangles {
                let a = self.cam_verts[t[0] as usize];
                let b = self.cam_verts[t[1] as usize];
                let cc = self.cam_verts[t[2] as usize];
                let mut n = (b - a).cross(cc - a);
                let len = n.length();
                if len <= 0.0 {
                    continue;
                }
                n /= len;
                if n.dot(a) > 0.0 {
                    n = -n; // shade the side facing the camera
                }
                let head = (-n.dot(a.normalize())).max(0.0);
                let shade = AMBIENT + 0.5 * n.dot(light).max(0.0) + 0.15 * head;
                let shade = shade.min(1.0);
                let color = [
                    (part.color[0] as f32 * shade) as u8,
                    (part.color[1] as f32 * shade) as u8,
                    (part.color[2] as f32 * shade) as u8,
                ];
                let za = a.z < NEAR;
                let zb = b.z < NEAR;
                let zc = cc.z < NEAR;
                if za && zb && zc {
                    continue;
                }
                if za || zb || zc {
                    let poly = clip_near([a, b, cc]);
                    for i in 1..poly.len().saturating_sub(1) {
                        raster_tri(frame, &k, [poly[0], poly[i], poly[i + 1]], seg, color);
                    }
                } else {
                    raster_tri(frame, &k, [a, b, cc], seg, color);
                }
            }
        }
        for d in frame.depth.iter_mut() {
            if !d.is_finite() {
                *d = 0.0;
            }
        }
    }
}

/// Clip a triangle against z = NEAR (Sutherland-Hodgman, one plane): up to 4 vertices.
fn clip_near(tri: [Vector; 3]) -> Vec<Vector> {
    let mut out = Vec::with_capacity(4);
    for i in 0..3 {
        let p = tri[i];
        let q = tri[(i + 1) % 3];
        let pin = p.z >= NEAR;
        let qin = q.z >= NEAR;
        if pin {
            out.push(p);
        }
        if pin != qin {
            let t = (NEAR - p.z) / (q.z - p.z);
            out.push(p + (q - p) * t);
        }
    }
    out
}

/// Rasterise one camera-space triangle (all z >= NEAR) with a depth test.
fn raster_tri(frame: &mut Frame, k: &super::camera::Intrinsics, v: [Vector; 3], seg: u16, color: [u8; 3]) {
    let w = frame.width;
    let h = frame.height;
    let proj = |p: Vector| (k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy, 1.0 / p.z);
    let (x0, y0, iz0) = proj(v[0]);
    let (x1, y1, iz1) = proj(v[1]);
    let (x2, y2, iz2) = proj(v[2]);
    let area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0);
    if area.abs() < 1e-12 || !area.is_finite() {
        return;
    }
    let min_x = x0.min(x1).min(x2).floor().max(0.0) as i64;
    let max_x = (x0.max(x1).max(x2).ceil() as i64).min(w as i64 - 1);
    let min_y = y0.min(y1).min(y2).floor().max(0.0) as i64;
    let max_y = (y0.max(y1).max(y2).ceil() as i64).min(h as i64 - 1);
    if min_x > max_x || min_y > max_y {
        return;
    }
    let inv_area = 1.0 / area;
    // edge function e_i(p) = A_i * px + B_i * py + C_i, scaled by 1/area so that inside means
    // all three >= 0 and they are the barycentric weights
    let edge = |xa: f32, ya: f32, xb: f32, yb: f32| {
        let a = (ya - yb) * inv_area;
        let b = (xb - xa) * inv_area;
        let c = (xa * yb - xb * ya) * inv_area;
        (a, b, c)
    };
    let (a0, b0, c0) = edge(x1, y1, x2, y2);
    let (a1, b1, c1) = edge(x2, y2, x0, y0);
    let (a2, b2, c2) = edge(x0, y0, x1, y1);
    const EPS: f32 = -1e-6;
    for py in min_y..=max_y {
        let fy = py as f32 + 0.5;
        let fx0 = min_x as f32 + 0.5;
        let mut l0 = a0 * fx0 + b0 * fy + c0;
        let mut l1 = a1 * fx0 + b1 * fy + c1;
        let mut l2 = a2 * fx0 + b2 * fy + c2;
        let row = py as usize * w;
        for px in min_x..=max_x {
            if l0 >= EPS && l1 >= EPS && l2 >= EPS {
                let iz = l0 * iz0 + l1 * iz1 + l2 * iz2;
                let z = 1.0 / iz;
                let i = row + px as usize;
                if z < frame.depth[i] && z >= NEAR {
                    frame.depth[i] = z;
                    frame.seg[i] = seg;
                    frame.rgb[3 * i..3 * i + 3].copy_from_slice(&color);
                }
            }
            l0 += a0;
            l1 += a1;
            l2 += a2;
        }
    }
}
