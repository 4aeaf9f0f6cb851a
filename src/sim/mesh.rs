//! Triangle meshes of collider shapes, in the collider's local frame, for the rasteriser.
//! Curved shapes are tessellated (cylinders 24 sides, balls 16 x 8), so their depth is
//! exact up to the facets (under 1% of the radius for cylinders).

use rapier3d::parry::shape::{Shape, TypedShape};
use rapier3d::prelude::*;

#[derive(Debug, Clone, Default)]
pub struct Mesh {
    pub vertices: Vec<Vector>,
    pub triangles: Vec<[u32; 3]>,
    /// Bounding sphere (local frame), for frustum culling.
    pub center: Vector,
    pub radius: f32,
}

pub const CYLINDER_SIDES: u32 = 24;

impl Mesh {
    /// Tessellate a shape; `None` for shapes that have no closed surface to draw (half-spaces,
    /// segments, polylines) or that we do not draw.
    pub fn of_shape(shape: &dyn Shape) -> Option<Mesh> {
        let (vertices, triangles) = match shape.as_typed_shape() {
            TypedShape::Cuboid(c) => c.to_trimesh(),
            TypedShape::RoundCuboid(c) => c.inner_shape.to_trimesh(),
            TypedShape::Cylinder(c) => c.to_trimesh(CYLINDER_SIDES),
            TypedShape::RoundCylinder(c) => c.inner_shape.to_trimesh(CYLINDER_SIDES),
            TypedShape::Cone(c) => c.to_trimesh(CYLINDER_SIDES),
            TypedShape::Ball(b) => b.to_trimesh(16, 8),
            TypedShape::Capsule(c) => c.to_trimesh(16, 8),
            TypedShape::ConvexPolyhedron(c) => c.to_trimesh(),
            TypedShape::TriMesh(t) => (t.vertices().to_vec(), t.indices().to_vec()),
            TypedShape::Compound(c) => {
                let mut out = Mesh::default();
                for (pose, sub) in c.shapes() {
                    if let Some(m) = Mesh::of_shape(sub.as_ref()) {
                        out.append(&m, pose);
                    }
                }
                return (!out.triangles.is_empty()).then(|| Mesh::new(out.vertices, out.triangles));
            }
            _ => return None,
        };
        Some(Mesh::new(vertices, triangles))
    }

    pub fn new(vertices: Vec<Vector>, triangles: Vec<[u32; 3]>) -> Mesh {
        let (lo, hi) = vertices
            .iter()
            .fold((Vector::splat(f32::MAX), Vector::splat(f32::MIN)), |(lo, hi), v| (lo.min(*v), hi.max(*v)));
        let center = if vertices.is_empty() { Vector::ZERO } else { (lo + hi) * 0.5 };
        let radius = vertices.iter().map(|v| (*v - center).length()).fold(0.0, f32::max);
        Mesh { vertices, triangles, center, radius }
    }

    /// Append `other` transformed by `pose`.
    pub fn append(&mut self, other: &Mesh, pose: &Pose) {
        let base = self.vertices.len() as u32;
        self.vertices.extend(other.vertices.iter().map(|v| pose.transform_point(*v)));
        self.triangles.extend(other.triangles.iter().map(|t| [t[0] + base, t[1] + base, t[2] + base]));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cuboid_mesh_spans_its_extents() {
        let shape = SharedShape::cuboid(0.1, 0.2, 0.3);
        let m = Mesh::of_shape(shape.as_ref()).unwrap();
        assert_eq!(m.triangles.len(), 12);
        let max = m.vertices.iter().fold(Vector::splat(-9.0), |a, v| a.max(*v));
        assert!((max - Vector::new(0.1, 0.2, 0.3)).length() < 1e-6);
    }

    #[test]
    fn compound_mesh_applies_sub_poses() {
        let shape = SharedShape::compound(vec![
            (Pose::translation(1.0, 0.0, 0.0), SharedShape::cuboid(0.5, 0.5, 0.5)),
            (Pose::translation(-1.0, 0.0, 0.0), SharedShape::ball(0.5)),
        ]);
        let m = Mesh::of_shape(shape.as_ref()).unwrap();
        let max_x = m.vertices.iter().map(|v| v.x).fold(f32::MIN, f32::max);
        let min_x = m.vertices.iter().map(|v| v.x).fold(f32::MAX, f32::min);
        assert!((max_x - 1.5).abs() < 1e-5 && (min_x + 1.5).abs() < 1e-3, "{min_x} {max_x}");
    }
}
