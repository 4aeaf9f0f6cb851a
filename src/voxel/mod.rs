//! PerAct's voxel grid: a world-frame point cloud scattered into an `n^3` grid of 10 channels
//! by scatter-mean (reference notes section 1), and the discretisation of keyframe actions.
//!
//! Channels, channel-first `[10, X, Y, Z]` (C order): 0-2 mean xyz (m), 3-5 mean rgb in [-1, 1],
//! 6-8 voxel index / n, 9 occupancy; empty voxels are all zero. PerAct builds a padded
//! (n+2)^3 grid and crops the shell, which is the same as dropping points outside the bounds.
//!
//! The grid keeps its buffers between frames and clears only the voxels the previous frame
//! touched, so a frame costs O(points) rather than O(n^3): at 100^3 the dense output is 40 MB,
//! more than one memory pass allows in the time budget.

pub mod action;

pub use action::{ActionBins, DiscreteAction, ROTATION_BINS, ROTATION_RESOLUTION_DEG};

pub const CHANNELS: usize = 10;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum VoxelError {
    #[error("voxel grid size {0} is not allowed: a value between 2 and 256")]
    BadSize(usize),
    #[error("voxel bounds {0:?} are not a cube with min < max")]
    BadBounds([f32; 6]),
    #[error("{points} points but {colors} colours (3 bytes a point)")]
    ColorMismatch { points: usize, colors: usize },
}

/// Bounds (min xyz, max xyz) and the number of voxels along each axis.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GridSpec {
    pub bounds: [f32; 6],
    pub size: usize,
}

impl GridSpec {
    /// RLBench's scene bounds with `size` voxels a side.
    pub fn rlbench(size: usize) -> Result<GridSpec, VoxelError> {
        GridSpec::new([-0.3, -0.5, 0.6, 0.7, 0.5, 1.6], size)
    }

    pub fn new(bounds: [f32; 6], size: usize) -> Result<GridSpec, VoxelError> {
        if !(2..=256).contains(&size) {
            return Err(VoxelError::BadSize(size));
        }
        let e = [bounds[3] - bounds[0], bounds[4] - bounds[1], bounds[5] - bounds[2]];
        if e.iter().any(|v| !(*v > 0.0)) || (e[0] - e[1]).abs() > 1e-5 || (e[0] - e[2]).abs() > 1e-5 {
            return Err(VoxelError::BadBounds(bounds));
        }
        Ok(GridSpec { bounds, size })
    }

    /// Edge length of one voxel, m.
    pub fn resolution(&self) -> f32 {
        (self.bounds[3] - self.bounds[0]) / self.size as f32
    }

    pub fn min(&self) -> [f32; 3] {
        [self.bounds[0], self.bounds[1], self.bounds[2]]
    }

    /// Voxels in the grid.
    pub fn len(&self) -> usize {
        self.size * self.size * self.size
    }

    pub fn is_empty(&self) -> bool {
        self.size == 0
    }

    /// The flat C-order index of the voxel holding world point `p`, as [`VoxelGrid::voxelize`]
    /// places it (the same arithmetic); `None` outside the bounds or for NaN.
    pub fn voxel_of(&self, p: [f32; 3]) -> Option<usize> {
        let n = self.size;
        let [x0, y0, z0] = self.min();
        let inv = 1.0 / self.resolution();
        let nf = n as f32;
        let (fx, fy, fz) = ((p[0] - x0) * inv, (p[1] - y0) * inv, (p[2] - z0) * inv);
        if !(fx >= 0.0 && fx < nf && fy >= 0.0 && fy < nf && fz >= 0.0 && fz < nf) {
            return None;
        }
        Some((fx as i32 as usize * n + fy as i32 as usize) * n + fz as i32 as usize)
    }
}

/// A reusable voxeliser for one grid.
pub struct VoxelGrid {
    pub spec: GridSpec,
    /// `[10, X, Y, Z]`, C order.
    out: Vec<f32>,
    /// Per voxel: sums of x, y, z, r, g, b and the count, in one 32-byte cell (one cache-line
    /// touch a point).
    acc: Vec<[f32; 8]>,
    /// Voxels written by the last frame.
    touched: Vec<u32>,
}

impl VoxelGrid {
    pub fn new(spec: GridSpec) -> VoxelGrid {
        let n = spec.len();
        VoxelGrid { spec, out: vec![0.0; CHANNELS * n], acc: vec![[0.0; 8]; n], touched: Vec::new() }
    }

    /// The last grid, `[10, X, Y, Z]`.
    pub fn grid(&self) -> &[f32] {
        &self.out
    }

    /// Number of occupied voxels in the last grid.
    pub fn occupied(&self) -> usize {
        self.touched.len()
    }

    /// Scatter-mean `points` (world frame; NaN or out-of-bounds points are dropped) with their
    /// `rgb` colours (3 bytes a point) into the grid.
    pub fn voxelize(&mut self, points: &[[f32; 3]], rgb: &[u8]) -> Result<&[f32], VoxelError> {
        if rgb.len() != 3 * points.len() {
            return Err(VoxelError::ColorMismatch { points: points.len(), colors: rgb.len() });
        }
        let n = self.spec.size;
        let nn = self.spec.len();
        // local bindings: the compiler keeps the buffers in registers
        let out = &mut self.out[..];
        let acc = &mut self.acc[..];
        let touched = &mut self.touched;
        for &v in touched.iter() {
            let v = v as usize;
            for c in 0..CHANNELS {
                out[c * nn + v] = 0.0;
            }
            acc[v] = [0.0; 8];
        }
        touched.clear();
        let [x0, y0, z0] = self.spec.min();
        let inv = 1.0 / self.spec.resolution();
        let nf = n as f32;
        for (p, c) in points.iter().zip(rgb.chunks_exact(3)) {
            let fx = (p[0] - x0) * inv;
            let fy = (p[1] - y0) * inv;
            let fz = (p[2] - z0) * inv;
            // also rejects NaN: every comparison with NaN is false
            if !(fx >= 0.0 && fx < nf && fy >= 0.0 && fy < nf && fz >= 0.0 && fz < nf) {
                continue;
            }
            // through i32: one conversion instruction (a float -> usize cast saturates in software)
            let v = (fx as i32 as usize * n + fy as i32 as usize) * n + fz as i32 as usize;
            let a = &mut acc[v];
            if a[6] == 0.0 {
                touched.push(v as u32);
            }
            a[0] += p[0];
            a[1] += p[1];
            a[2] += p[2];
            a[3] += c[0] as f32;
            a[4] += c[1] as f32;
            a[5] += c[2] as f32;
            a[6] += 1.0;
        }
        let rgb_scale = 2.0 / 255.0;
        for &v in touched.iter() {
            let v = v as usize;
            let a = acc[v];
            let k = 1.0 / a[6];
            let (ix, iy, iz) = (v / (n * n), (v / n) % n, v % n);
            let vals = [
                a[0] * k,
                a[1] * k,
                a[2] * k,
                a[3] * k * rgb_scale - 1.0,
                a[4] * k * rgb_scale - 1.0,
                a[5] * k * rgb_scale - 1.0,
                ix as f32 / nf,
                iy as f32 / nf,
                iz as f32 / nf,
                1.0,
            ];
            for (c, val) in vals.iter().enumerate() {
                out[c * nn + v] = *val;
            }
        }
        Ok(&self.out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The straightforward dense scatter-mean, written independently of the fast path.
    fn reference(spec: &GridSpec, points: &[[f32; 3]], rgb: &[u8]) -> Vec<f32> {
        let n = spec.size;
        let res = spec.resolution();
        let mut sums = vec![[0.0f64; 7]; n * n * n];
        for (p, c) in points.iter().zip(rgb.chunks(3)) {
            let idx: Vec<i64> = (0..3).map(|i| ((p[i] - spec.bounds[i]) / res).floor() as i64).collect();
            if idx.iter().any(|&i| i < 0 || i >= n as i64) || p.iter().any(|v| v.is_nan()) {
                continue;
            }
            let v = (idx[0] as usize * n + idx[1] as usize) * n + idx[2] as usize;
            for i in 0..3 {
                sums[v][i] += p[i] as f64;
                sums[v][3 + i] += c[i] as f64 / 255.0 * 2.0 - 1.0;
            }
            sums[v][6] += 1.0;
        }
        let mut out = vec![0.0; CHANNELS * n * n * n];
        for (v, s) in sums.iter().enumerate() {
            if s[6] == 0.0 {
                continue;
            }
            let idx = [v / (n * n), (v / n) % n, v % n];
            for c in 0..6 {
                out[c * n * n * n + v] = (s[c] / s[6]) as f32;
            }
            for i in 0..3 {
                out[(6 + i) * n * n * n + v] = idx[i] as f32 / n as f32;
            }
            out[9 * n * n * n + v] = 1.0;
        }
        out
    }

    fn cloud(seed: u64, count: usize) -> (Vec<[f32; 3]>, Vec<u8>) {
        use rand::Rng;
        let mut rng = crate::util::rng_for(seed, "voxel-test");
        let mut pts = Vec::new();
        let mut rgb = Vec::new();
        for i in 0..count {
            // some outside the bounds, some NaN, many sharing voxels
            let p = if i % 17 == 0 {
                [f32::NAN, 0.0, 1.0]
            } else {
                [rng.random_range(-0.4..0.8), rng.random_range(-0.6..0.6), rng.random_range(0.5..1.7)]
            };
            pts.push(p);
            rgb.extend([rng.random::<u8>(), rng.random::<u8>(), rng.random::<u8>()]);
        }
        (pts, rgb)
    }

    #[test]
    fn scatter_mean_matches_the_dense_reference() {
        let spec = GridSpec::rlbench(16).unwrap();
        let mut g = VoxelGrid::new(spec);
        for seed in 0..3 {
            let (pts, rgb) = cloud(seed, 5000);
            let fast = g.voxelize(&pts, &rgb).unwrap().to_vec();
            let slow = reference(&spec, &pts, &rgb);
            let worst = fast.iter().zip(&slow).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            assert!(worst < 1e-4, "seed {seed}: max difference {worst}");
        }
    }

    #[test]
    fn a_second_frame_leaves_nothing_of_the_first() {
        let spec = GridSpec::rlbench(16).unwrap();
        let mut g = VoxelGrid::new(spec);
        let (a, ca) = cloud(1, 3000);
        g.voxelize(&a, &ca).unwrap();
        let (b, cb) = cloud(2, 200);
        let got = g.voxelize(&b, &cb).unwrap().to_vec();
        let want = reference(&spec, &b, &cb);
        let stale = got.iter().zip(&want).filter(|(g, w)| (*g - *w).abs() > 1e-4).count();
        assert_eq!(stale, 0, "{stale} values differ from a fresh grid");
    }

    #[test]
    fn one_point_lands_in_its_voxel_with_its_values() {
        let spec = GridSpec::rlbench(100).unwrap();
        let mut g = VoxelGrid::new(spec);
        // 1 cm voxels: (0.205, 0.005, 1.005) is voxel (50, 50, 40)
        let out = g.voxelize(&[[0.205, 0.005, 1.005]], &[255, 0, 127]).unwrap();
        let nn = spec.len();
        let v = (50 * 100 + 50) * 100 + 40;
        assert!((out[v] - 0.205).abs() < 1e-6 && (out[2 * nn + v] - 1.005).abs() < 1e-6);
        assert_eq!(out[3 * nn + v], 1.0);
        assert_eq!(out[4 * nn + v], -1.0);
        assert!((out[6 * nn + v] - 0.5).abs() < 1e-6 && (out[8 * nn + v] - 0.4).abs() < 1e-6);
        assert_eq!(out[9 * nn + v], 1.0);
        assert_eq!(out.iter().filter(|x| **x != 0.0).count(), 10, "one voxel, all ten channels set");
    }

    #[test]
    fn points_on_the_max_bound_are_dropped() {
        let spec = GridSpec::rlbench(16).unwrap();
        let mut g = VoxelGrid::new(spec);
        g.voxelize(&[[0.7, 0.5, 1.6], [-0.3, -0.5, 0.6]], &[0; 6]).unwrap();
        assert_eq!(g.occupied(), 1, "max bound excluded, min bound included");
    }

    #[test]
    fn bad_specs_are_refused() {
        assert_eq!(GridSpec::rlbench(1), Err(VoxelError::BadSize(1)));
        assert!(matches!(GridSpec::new([0.0, 0.0, 0.0, 1.0, 2.0, 1.0], 8), Err(VoxelError::BadBounds(_))));
    }
}
