//! SSR's rendering (paper Eq. 1-3, GNFactor's neural renderer): camera rays through the pixels of
//! a recorded view, points along each ray inside the workspace, trilinear sampling of a feature
//! volume at those points, and volume rendering with one transmittance shared by the colour and
//! the semantic field.
//!
//! Conventions: a view is its row-major K (3x3) and camera-to-world pose (4x4, column-major, as
//! the episodes store them), OpenCV axes (x right, y down, z forward); pixel `(u, v)`'s ray passes
//! through its centre `(u + 0.5, v + 0.5)`, as the rasteriser's do. A feature volume is `[b, q^3,
//! c]`: cell `(i, j, k)` of a `q^3` grid over the workspace bounds at flat index `(i q + j) q + k`
//! (the policy's token order), its value taken at the cell's centre; points are clamped to the
//! centres' hull (border cells extend to the bounds, as `grid_sample`'s border padding).

use candle_core::{Device, Result, Tensor, D};
use rand::Rng;

/// One view: row-major K and the camera-to-world pose, column-major.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    pub k: [f32; 9],
    pub c2w: [f32; 16],
}

impl View {
    /// The ray through the centre of pixel `(u, v)`: origin and unit direction, world frame.
    pub fn ray(&self, u: usize, v: usize) -> ([f32; 3], [f32; 3]) {
        let (fx, cx, fy, cy) = (self.k[0], self.k[2], self.k[4], self.k[5]);
        let c = [(u as f32 + 0.5 - cx) / fx, (v as f32 + 0.5 - cy) / fy, 1.0];
        let m = &self.c2w;
        // column-major: column j is m[4j..4j+3]
        let mut d = [0f32; 3];
        for (r, dr) in d.iter_mut().enumerate() {
            *dr = m[r] * c[0] + m[4 + r] * c[1] + m[8 + r] * c[2];
        }
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        ([m[12], m[13], m[14]], [d[0] / n, d[1] / n, d[2] / n])
    }

    /// The camera's optical axis (its z) in the world frame.
    pub fn axis(&self) -> [f32; 3] {
        [self.c2w[8], self.c2w[9], self.c2w[10]]
    }
}

/// Where the ray `o + t d` (t >= 0) is inside the box `bounds` = [min xyz, max xyz]: `(t_in,
/// t_out)`, or `None` if it misses (slab method).
pub fn box_span(o: [f32; 3], d: [f32; 3], bounds: &[f32; 6]) -> Option<(f32, f32)> {
    let (mut t0, mut t1) = (0f32, f32::INFINITY);
    for a in 0..3 {
        let (lo, hi) = (bounds[a], bounds[3 + a]);
        if d[a].abs() < 1e-12 {
            if o[a] < lo || o[a] > hi {
                return None;
            }
            continue;
        }
        let (mut ta, mut tb) = ((lo - o[a]) / d[a], (hi - o[a]) / d[a]);
        if ta > tb {
            std::mem::swap(&mut ta, &mut tb);
        }
        t0 = t0.max(ta);
        t1 = t1.min(tb);
    }
    (t1 > t0).then_some((t0, t1))
}

/// Rays with `n` samples each over their span inside the workspace.
#[derive(Debug, Clone)]
pub struct Rays {
    /// The batch sample each ray belongs to.
    pub sample: Vec<usize>,
    pub origin: Vec<[f32; 3]>,
    pub dir: Vec<[f32; 3]>,
    /// Per ray, `n` distances along it (the samples' places) and the segment each stands for.
    pub t: Vec<f32>,
    pub delta: Vec<f32>,
    pub n: usize,
}

impl Rays {
    pub fn new(n: usize) -> Rays {
        Rays { sample: Vec::new(), origin: Vec::new(), dir: Vec::new(), t: Vec::new(), delta: Vec::new(), n }
    }

    pub fn len(&self) -> usize {
        self.origin.len()
    }

    pub fn is_empty(&self) -> bool {
        self.origin.is_empty()
    }

    /// Add the ray through pixel `(u, v)` of `view` for batch sample `sample`, if it meets the
    /// workspace: its span split into `n` equal segments, each sampled at a uniform place inside
    /// it (`jitter`, NeRF's stratified sampling) or at its middle. Returns whether it was added.
    pub fn push(
        &mut self,
        view: &View,
        (u, v): (usize, usize),
        sample: usize,
        bounds: &[f32; 6],
        jitter: Option<&mut rand_chacha::ChaCha8Rng>,
    ) -> bool {
        let (o, d) = view.ray(u, v);
        let Some((t0, t1)) = box_span(o, d, bounds) else { return false };
        let step = (t1 - t0) / self.n as f32;
        let mut jitter = jitter;
        for i in 0..self.n {
            let f = match jitter.as_deref_mut() {
                Some(rng) => rng.random::<f32>(),
                None => 0.5,
            };
            self.t.push(t0 + (i as f32 + f) * step);
        }
        // each sample stands for the distance to the next (the last to the span's end)
        let first = self.t.len() - self.n;
        for i in 0..self.n {
            let next = if i + 1 < self.n { self.t[first + i + 1] } else { t1 };
            self.delta.push(next - self.t[first + i]);
        }
        self.sample.push(sample);
        self.origin.push(o);
        self.dir.push(d);
        true
    }

    /// Every sample's world point, `[rays * n]`, ray-major.
    pub fn points(&self) -> Vec<[f32; 3]> {
        let mut out = Vec::with_capacity(self.t.len());
        for r in 0..self.len() {
            let (o, d) = (self.origin[r], self.dir[r]);
            for i in 0..self.n {
                let t = self.t[r * self.n + i];
                out.push([o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]]);
            }
        }
        out
    }
}

/// Trilinear sampling weights of points in a `q^3` cell grid over `bounds`: for each point, the
/// flat indices (into a `[b q^3, c]` volume, `batch[p]` choosing the sample) of its 8 corner cells
/// and their weights, corner-major (`[8, points]`). The volume's cells are in C order within
/// `patch^3` blocks, the blocks in C order (`patch = 1`: plain C order; the policy's per-voxel
/// features are in patch order).
#[derive(Debug, Clone)]
pub struct Corners {
    pub index: Tensor,
    pub weight: Tensor,
}

impl Corners {
    pub fn new(
        points: &[[f32; 3]],
        batch: &[usize],
        (q, patch): (usize, usize),
        bounds: &[f32; 6],
        dev: &Device,
    ) -> Result<Corners> {
        if points.len() != batch.len() {
            candle_core::bail!("{} points with {} batch indices", points.len(), batch.len());
        }
        if patch == 0 || q % patch != 0 {
            candle_core::bail!("a {q}^3 grid in patches of {patch}");
        }
        let blocks = q / patch;
        let flat = |i: usize, j: usize, k: usize| {
            let block = ((i / patch) * blocks + j / patch) * blocks + k / patch;
            block * patch * patch * patch + ((i % patch) * patch + j % patch) * patch + k % patch
        };
        let np = points.len();
        let mut index = vec![0u32; 8 * np];
        let mut weight = vec![0f32; 8 * np];
        let hi = (q - 1) as f32;
        for (p, x) in points.iter().enumerate() {
            let mut lo_i = [0usize; 3];
            let mut frac = [0f32; 3];
            for a in 0..3 {
                let cell = (bounds[3 + a] - bounds[a]) / q as f32;
                // continuous index of the cell centres, clamped to their hull
                let f = ((x[a] - bounds[a]) / cell - 0.5).clamp(0.0, hi);
                let i = (f.floor() as usize).min(q.saturating_sub(2));
                lo_i[a] = i;
                frac[a] = if q > 1 { f - i as f32 } else { 0.0 };
            }
            for c in 0..8 {
                let bit = |a: usize| (c >> (2 - a)) & 1;
                let idx = |a: usize| (lo_i[a] + bit(a)).min(q - 1);
                let w = (0..3).map(|a| if bit(a) == 1 { frac[a] } else { 1.0 - frac[a] }).product::<f32>();
                index[c * np + p] = (batch[p] * q * q * q + flat(idx(0), idx(1), idx(2))) as u32;
                weight[c * np + p] = w;
            }
        }
        Ok(Corners { index: Tensor::from_vec(index, 8 * np, dev)?, weight: Tensor::from_vec(weight, (8, np, 1), dev)? })
    }

    /// The volume `[cells, c]` at the points: `[points, c]`, differentiable in the volume.
    pub fn sample(&self, volume: &Tensor) -> Result<Tensor> {
        let c = volume.dim(1)?;
        let np = self.weight.dim(1)?;
        let corners = volume.index_select(&self.index, 0)?.reshape((8, np, c))?;
        // `corners.broadcast_mul(weight).sum(0)`, fused, with its bits
        crate::kernels::corner_sum(&corners, &self.weight)
    }
}

/// What volume rendering gives per ray.
pub struct Rendered {
    /// `[rays, 3]`: the colour, with the background behind what the ray leaves.
    pub rgb: Tensor,
    /// `[rays, s]`: the semantic feature (zero background).
    pub semantic: Tensor,
    /// `[rays]`: the accumulated opacity `1 - T(t_far)`.
    pub opacity: Tensor,
    /// `[rays]`: the expected distance `sum w_i t_i` (over the opacity's share).
    pub depth: Tensor,
}

/// Volume rendering (paper Eq. 2-3, discretised as NeRF does): `alpha_i = 1 - exp(-sigma_i
/// delta_i)`, `T_i = exp(-sum_{j<i} sigma_j delta_j)`, `w_i = T_i alpha_i`, `C = sum w_i c_i + (1 -
/// sum w_i) background`, `M = sum w_i s_i`. `sigma`, `delta`, `t` are `[rays, n]`, `rgb` `[rays, n,
/// 3]`, `semantic` `[rays, n, s]`.
pub fn composite(
    sigma: &Tensor,
    delta: &Tensor,
    t: &Tensor,
    rgb: &Tensor,
    semantic: &Tensor,
    background: [f32; 3],
) -> Result<Rendered> {
    let (r, n) = sigma.dims2()?;
    let dev = sigma.device();
    let tau = (sigma * delta)?;
    // exclusive cumulative sum along the ray as one matmul: upper[j][i] = 1 for j < i
    let upper: Vec<f32> = (0..n * n).map(|x| if x / n < x % n { 1.0 } else { 0.0 }).collect();
    let upper = Tensor::from_vec(upper, (n, n), dev)?.to_dtype(sigma.dtype())?;
    let trans = tau.matmul(&upper)?.neg()?.exp()?;
    let alpha = (1.0 - tau.neg()?.exp()?)?;
    let w = (trans * alpha)?;
    let opacity = w.sum(D::Minus1)?;
    let bg = Tensor::new(&background, dev)?.to_dtype(sigma.dtype())?.reshape((1, 3))?;
    let left = (1.0 - &opacity)?.reshape((r, 1))?;
    let wv = w.unsqueeze(D::Minus1)?;
    let rgb = (rgb.broadcast_mul(&wv)?.sum(1)? + left.broadcast_mul(&bg)?)?;
    let semantic = semantic.broadcast_mul(&wv)?.sum(1)?;
    let depth = (&w * t)?.sum(D::Minus1)?;
    Ok(Rendered { rgb, semantic, opacity, depth })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;

    const BOUNDS: [f32; 6] = [-0.3, -0.5, 0.6, 0.7, 0.5, 1.6];

    /// A slab of constant density and colour between two distances gives the closed form: the
    /// transmittance behind it `exp(-sigma L)`, the colour `c (1 - exp(-sigma L))` plus the
    /// background's share, and the expected depth of an exponential inside the slab.
    #[test]
    fn a_constant_slab_renders_its_closed_form() {
        let dev = Device::Cpu;
        let (n, t0, t1, sigma) = (400usize, 1.0f64, 3.0f64, 0.7f64);
        let (a, b) = (1.5f64, 2.5f64);
        let step = (t1 - t0) / n as f64;
        let t: Vec<f64> = (0..n).map(|i| t0 + (i as f64 + 0.5) * step).collect();
        // density sigma on [a, b] only (the samples tile the segments exactly: a and b on edges)
        let s: Vec<f64> = t.iter().map(|&x| if x > a && x < b { sigma } else { 0.0 }).collect();
        let col = [0.2f64, 0.5, 0.9];
        let rgb: Vec<f64> = (0..n).flat_map(|_| col).collect();
        let sem: Vec<f64> = (0..n).flat_map(|_| [1.0, -2.0]).collect();
        let tt = |v: Vec<f64>, shape: &[usize]| Tensor::from_vec(v, shape, &dev).unwrap();
        let out = composite(
            &tt(s, &[1, n]),
            &tt(vec![step; n], &[1, n]),
            &tt(t.clone(), &[1, n]),
            &tt(rgb, &[1, n, 3]),
            &tt(sem, &[1, n, 2]),
            [0.1, 0.1, 0.1],
        )
        .unwrap();
        let l = b - a;
        let opacity = 1.0 - (-sigma * l).exp();
        let got: f64 = out.opacity.to_vec1::<f64>().unwrap()[0];
        assert!((got - opacity).abs() < 1e-12, "{got} vs {opacity}");
        let rgb: Vec<f64> = out.rgb.flatten_all().unwrap().to_vec1().unwrap();
        for k in 0..3 {
            let want = col[k] * opacity + 0.1 * (1.0 - opacity);
            assert!((rgb[k] - want).abs() < 1e-6, "rgb[{k}] {} vs {want}", rgb[k]);
        }
        let sem: Vec<f64> = out.semantic.flatten_all().unwrap().to_vec1().unwrap();
        assert!((sem[0] - opacity).abs() < 1e-12 && (sem[1] + 2.0 * opacity).abs() < 1e-12);
        // E[t] over the slab's share: a + 1/sigma - L e^{-sigma L} / (1 - e^{-sigma L}), times it
        let mean = a + 1.0 / sigma - l * (-sigma * l).exp() / opacity;
        let depth: f64 = out.depth.to_vec1::<f64>().unwrap()[0];
        assert!((depth / opacity - mean).abs() < 2e-3, "{} vs {mean}", depth / opacity);
    }

    /// Trilinear sampling against a direct computation at random points, and the cell values
    /// themselves at the cell centres.
    #[test]
    fn trilinear_sampling_matches_a_direct_computation() {
        let dev = Device::Cpu;
        let q = 4;
        let vol = crate::util::randn("render.rs:vol", 0.0, 1.0, (2 * q * q * q, 3), DType::F64, &dev).unwrap();
        let v: Vec<Vec<f64>> = vol.to_vec2().unwrap();
        let cell = |a: usize| (BOUNDS[3 + a] - BOUNDS[a]) / q as f32;
        let mut rng = crate::util::rng_for(1, "render.rs:points");
        let mut pts = Vec::new();
        let mut batch = Vec::new();
        for i in 0..40 {
            pts.push([0, 1, 2].map(|a| BOUNDS[a] + rng.random::<f32>() * (BOUNDS[3 + a] - BOUNDS[a])));
            batch.push(i % 2);
        }
        // a cell centre
        pts.push([0, 1, 2].map(|a| BOUNDS[a] + 2.5 * cell(a)));
        batch.push(1);
        let got: Vec<Vec<f64>> =
            Corners::new(&pts, &batch, (q, 1), &BOUNDS, &dev).unwrap().sample(&vol).unwrap().to_vec2().unwrap();
        for (p, x) in pts.iter().enumerate() {
            let f: Vec<f64> =
                (0..3).map(|a| (((x[a] - BOUNDS[a]) / cell(a) - 0.5) as f64).clamp(0.0, (q - 1) as f64)).collect();
            let mut want = [0f64; 3];
            for i in 0..q {
                for j in 0..q {
                    for k in 0..q {
                        let w = [i, j, k]
                            .iter()
                            .zip(&f)
                            .map(|(&c, &fc)| (1.0 - (c as f64 - fc).abs()).max(0.0))
                            .product::<f64>();
                        for ch in 0..3 {
                            want[ch] += w * v[batch[p] * q * q * q + (i * q + j) * q + k][ch];
                        }
                    }
                }
            }
            for ch in 0..3 {
                assert!((got[p][ch] - want[ch]).abs() < 1e-5, "point {p} channel {ch}: {} vs {}", got[p][ch], want[ch]);
            }
        }
        let centre = v[q * q * q + (2 * q + 2) * q + 2].clone();
        for ch in 0..3 {
            assert!((got[40][ch] - centre[ch]).abs() < 1e-5);
        }
        // the same volume in patch order (blocks of 2^3) samples the same
        let mut patched = vec![vec![0f64; 3]; 2 * q * q * q];
        for b in 0..2 {
            for (i, j, k) in (0..q * q * q).map(|x| (x / (q * q), x / q % q, x % q)) {
                let block = ((i / 2) * 2 + j / 2) * 2 + k / 2;
                patched[b * q * q * q + block * 8 + ((i % 2) * 2 + j % 2) * 2 + k % 2] =
                    v[b * q * q * q + (i * q + j) * q + k].clone();
            }
        }
        let pv = Tensor::from_vec(patched.concat(), (2 * q * q * q, 3), &dev).unwrap();
        let again: Vec<Vec<f64>> =
            Corners::new(&pts, &batch, (q, 2), &BOUNDS, &dev).unwrap().sample(&pv).unwrap().to_vec2().unwrap();
        for (a, b) in got.iter().zip(&again) {
            assert!(a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12));
        }
    }

    /// d(weighted sum of the rendered colour, semantic feature, opacity and depth)/d(the density,
    /// colour and semantic samples, and the volume the sampler reads) against f64 central
    /// differences.
    #[test]
    fn rendering_and_sampling_gradients_are_right() {
        let dev = Device::Cpu;
        let (r, n, q) = (3usize, 5usize, 3usize);
        let var = |l: &str, s: &[usize], lo: f64| {
            let t = crate::util::randn(l, 0.0, 1.0, s, DType::F64, &dev).unwrap();
            candle_core::Var::from_tensor(&(t.abs().unwrap() + lo).unwrap()).unwrap()
        };
        let volume = var("g:vol", &[q * q * q, 4], -0.5);
        let rgb = var("g:rgb", &[r, n, 3], 0.0);
        let mut rng = crate::util::rng_for(2, "g:pts");
        let pts: Vec<[f32; 3]> = (0..r * n)
            .map(|_| [0, 1, 2].map(|a| BOUNDS[a] + rng.random::<f32>() * (BOUNDS[3 + a] - BOUNDS[a])))
            .collect();
        let corners = Corners::new(&pts, &vec![0; r * n], (q, 1), &BOUNDS, &dev).unwrap();
        let delta = Tensor::full(0.2f64, (r, n), &dev).unwrap();
        let t =
            Tensor::from_vec((0..r * n).map(|i| 1.0 + 0.2 * (i % n) as f64).collect::<Vec<_>>(), (r, n), &dev).unwrap();
        let w = |l: &str, s: &[usize]| crate::util::randn(l, 0.0, 1.0, s, DType::F64, &dev).unwrap();
        let (wc, wm, wo, wd) = (w("g:wc", &[r, 3]), w("g:wm", &[r, 2]), w("g:wo", &[r]), w("g:wd", &[r]));
        let loss = || -> Tensor {
            // density and the semantic feature from the sampled volume (2 channels each)
            let f = corners.sample(volume.as_tensor()).unwrap().reshape((r, n, 4)).unwrap();
            let sigma = f.narrow(2, 0, 1).unwrap().squeeze(2).unwrap().abs().unwrap();
            let sem = f.narrow(2, 2, 2).unwrap();
            let out = composite(&sigma, &delta, &t, rgb.as_tensor(), &sem, [0.2, 0.3, 0.4]).unwrap();
            let parts = [
                (out.rgb * &wc).unwrap().sum_all().unwrap(),
                (out.semantic * &wm).unwrap().sum_all().unwrap(),
                (out.opacity * &wo).unwrap().sum_all().unwrap(),
                (out.depth * &wd).unwrap().sum_all().unwrap(),
            ];
            parts.iter().skip(1).fold(parts[0].clone(), |a, b| (a + b).unwrap())
        };
        let grads = loss().backward().unwrap();
        for (name, v) in [("volume", &volume), ("rgb", &rgb)] {
            let g: Vec<f64> = grads.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let base: Vec<f64> = v.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            let shape = v.as_tensor().shape().clone();
            for i in 0..base.len() {
                let at = |d: f64| {
                    let mut x = base.clone();
                    x[i] += d;
                    v.set(&Tensor::from_vec(x, shape.clone(), &dev).unwrap()).unwrap();
                    loss().to_scalar::<f64>().unwrap()
                };
                let num = (at(1e-6) - at(-1e-6)) / 2e-6;
                v.set(&Tensor::from_vec(base.clone(), shape.clone(), &dev).unwrap()).unwrap();
                assert!((num - g[i]).abs() < 1e-6 * (1.0 + num.abs()), "{name}[{i}]: {} vs {num}", g[i]);
            }
        }
    }

    /// Rays: through the pixel centre, unit length, their samples inside the workspace and in
    /// order, the segments tiling the span; a ray that misses the box is not added.
    #[test]
    fn rays_sample_their_span_inside_the_workspace() {
        // a camera at (2, 0, 1.1) looking down -x (its z axis), y down = world -z
        let view = View {
            k: [50.0, 0.0, 32.0, 0.0, 50.0, 32.0, 0.0, 0.0, 1.0],
            c2w: [0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 2.0, 0.0, 1.1, 1.0],
        };
        let (o, d) = view.ray(31, 31);
        assert_eq!(o, [2.0, 0.0, 1.1]);
        assert!((d[0] + 1.0).abs() < 1e-3 && d[1].abs() < 0.02 && d[2].abs() < 0.02, "{d:?}");
        let mut rays = Rays::new(8);
        let mut rng = crate::util::rng_for(0, "rays");
        assert!(rays.push(&view, (31, 31), 0, &BOUNDS, Some(&mut rng)));
        let (t0, t1) = box_span(o, d, &BOUNDS).unwrap();
        assert!((t0 - 1.3).abs() < 0.01 && (t1 - 2.3).abs() < 0.01, "{t0} {t1}");
        assert!(rays.t.windows(2).all(|w| w[0] < w[1]) && rays.t[0] >= t0 && rays.t[7] <= t1);
        let span: f32 = rays.delta.iter().sum::<f32>() + (rays.t[0] - t0);
        assert!((span - (t1 - t0)).abs() < 1e-5);
        for p in rays.points() {
            assert!((0..3).all(|a| p[a] >= BOUNDS[a] - 1e-5 && p[a] <= BOUNDS[3 + a] + 1e-5), "{p:?}");
        }
        // looking away from the workspace
        let away =
            View { c2w: [0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 2.0, 0.0, 1.1, 1.0], ..view };
        assert!(!rays.push(&away, (31, 31), 0, &BOUNDS, None));
        assert_eq!(rays.len(), 1);
    }
}
