//! A sparse 3-D convolution over the voxel grid (`voxel_conv`): each voxel's features from the
//! colour and occupancy of the `s^3` voxels around it (`s` = `voxel_conv_size`, 3 or 5), written
//! in patch order for the translation head's per-voxel skip.
//!
//! PerAct computes its translation logits with convolutions at full resolution over the
//! upsampled decoder output and the `d0` features of each voxel, so a voxel's logit sees what is
//! beside it, translated with the scene. The patch-token head here sees a voxel's neighbourhood
//! only through a 4^3 patch's linear embedding, which does not move with the scene inside a patch;
//! this layer is the equivariant local evidence that was missing (README, "Joint training").
//!
//! Only occupied voxels have content (an empty voxel is all zero, `crate::voxel`), so the
//! convolution scatters from the occupied voxels (under a tenth of a 32^3 workspace grid) instead
//! of gathering at all of them. The inputs are the mean colour (channels 3-5) and the occupancy
//! (9): no absolute position, so the features are the same for a scene moved by whole voxels.
//! The voxels are data, never trained, so the backward gives the weights' gradient only.
//! Samples run on separate threads, and each sums in a fixed order (the occupied voxels in C
//! order, the offsets in C order), so the bits do not depend on the thread count.

use crate::kernels::{cpu, slice, transpose, Real};
use crate::voxel::CHANNELS;
use candle_core::{backend::BackendStorage, CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// The voxel channels the convolution reads: mean rgb and occupancy.
pub const CONV_CHANNELS: [usize; 4] = [3, 4, 5, 9];

/// Inputs of one output feature: `s^3` offsets times the channels read.
pub fn conv_inputs(size: usize) -> usize {
    size.pow(3) * CONV_CHANNELS.len()
}

struct VoxelConv {
    patch: usize,
    size: usize,
}

#[derive(Clone, Copy)]
struct Dims {
    b: usize,
    n: usize,
    p: usize,
    s: usize,
    m: usize,
}

/// The patch-order row of voxel (x, y, z) of an `n^3` grid in patches of `p^3`: token
/// `((x/p) q + y/p) q + z/p`, then the voxel's place in its patch, as `perceiver::patchify`
/// orders them.
#[inline(always)]
pub(crate) fn patch_row(n: usize, p: usize, (x, y, z): (usize, usize, usize)) -> usize {
    let q = n / p;
    let token = ((x / p) * q + y / p) * q + z / p;
    token * p * p * p + ((x % p) * p + y % p) * p + z % p
}

impl Dims {
    #[inline(always)]
    fn row(&self, x: usize, y: usize, z: usize) -> usize {
        patch_row(self.n, self.p, (x, y, z))
    }
}

fn dims(vox: &Layout, wb: &Layout, patch: usize, size: usize) -> Result<Dims> {
    let (vd, wd) = (vox.dims(), wb.dims());
    if vd.len() != 5 || vd[1] != CHANNELS || vd[2] != vd[3] || vd[2] != vd[4] {
        candle_core::bail!("voxel conv: voxels {vd:?}, want [b, {CHANNELS}, n, n, n]");
    }
    if size % 2 != 1 || patch == 0 || vd[2] % patch != 0 {
        candle_core::bail!("voxel conv: kernel side {size} (odd) and patch {patch} (a divisor of {})", vd[2]);
    }
    if wd.len() != 2 || wd[1] != conv_inputs(size) + 1 {
        candle_core::bail!("voxel conv: weights {wd:?}, want [m, {}]", conv_inputs(size) + 1);
    }
    Ok(Dims { b: vd[0], n: vd[2], p: patch, s: size, m: wd[0] })
}

/// The occupied voxels of one sample: `(x, y, z, [r, g, b, occupancy])` in C order.
fn occupied<T: Real>(v: &[T], n: usize) -> Vec<(usize, usize, usize, [T; 4])> {
    let n3 = n * n * n;
    let occ = &v[9 * n3..10 * n3];
    occ.iter()
        .enumerate()
        .filter(|(_, o)| **o != T::zero())
        .map(|(i, _)| {
            let c = CONV_CHANNELS.map(|ch| v[ch * n3 + i]);
            (i / (n * n), i / n % n, i % n, c)
        })
        .collect()
}

/// The patch-order row of every voxel of the grid, in C order.
fn rows(d: &Dims) -> Vec<u32> {
    let n = d.n;
    (0..n * n * n).map(|i| d.row(i / (n * n), i / n % n, i % n) as u32).collect()
}

/// The offsets `(o, v)` of the kernel that take voxel `(x, y, z)` to an output voxel `v` inside
/// the grid (`v = u - d` for offset `d`, so that `out[v] = sum_d W_d c(v + d)`), `o` the offset's
/// index in C order over `(dx, dy, dz)` and `v` its patch-order row (`rows`).
#[inline(always)]
fn each_target(d: &Dims, rows: &[u32], (x, y, z): (usize, usize, usize), mut f: impl FnMut(usize, usize)) {
    let (n, s) = (d.n as isize, d.s as isize);
    let r = s / 2;
    let (x, y, z) = (x as isize, y as isize, z as isize);
    let mut o = 0;
    for dx in -r..=r {
        let vx = x - dx;
        for dy in -r..=r {
            let vy = y - dy;
            for dz in -r..=r {
                let vz = z - dz;
                if (0..n).contains(&vx) && (0..n).contains(&vy) && (0..n).contains(&vz) {
                    f(o, rows[((vx * n + vy) * n + vz) as usize] as usize);
                }
                o += 1;
            }
        }
    }
}

fn fwd<T: Real>(vox: &[T], wb: &[T], d: &Dims) -> Vec<T> {
    let Dims { n, m, .. } = *d;
    let n3 = n * n * n;
    let k = conv_inputs(d.s);
    // [m, K + 1] -> [K + 1, m]: the loops over the m features run over contiguous memory
    let wt = transpose(wb, m);
    let bias = &wt[k * m..(k + 1) * m];
    let table = rows(d);
    let mut out = vec![T::zero(); d.b * n3 * m];
    out.par_chunks_mut(n3 * m).zip(vox.par_chunks(CHANNELS * n3)).for_each(|(o, v)| {
        for row in o.chunks_exact_mut(m) {
            row.copy_from_slice(bias);
        }
        for (x, y, z, c) in occupied(v, n) {
            each_target(d, &table, (x, y, z), |off, row| {
                let w = &wt[off * 4 * m..(off + 1) * 4 * m];
                let orow = &mut o[row * m..(row + 1) * m];
                for (ch, &cv) in c.iter().enumerate() {
                    for (oj, &wj) in orow.iter_mut().zip(&w[ch * m..(ch + 1) * m]) {
                        *oj = *oj + wj * cv;
                    }
                }
            });
        }
    });
    out
}

/// The weights' gradient `[m, K + 1]` for the output gradient `g` (patch order, as the output).
fn bwd<T: Real>(vox: &[T], g: &[T], d: &Dims) -> Vec<T> {
    let Dims { n, m, .. } = *d;
    let n3 = n * n * n;
    let k = conv_inputs(d.s);
    let table = rows(d);
    let parts: Vec<Vec<T>> = g
        .par_chunks(n3 * m)
        .zip(vox.par_chunks(CHANNELS * n3))
        .map(|(gs, v)| {
            let mut dwt = vec![T::zero(); (k + 1) * m];
            for (x, y, z, c) in occupied(v, n) {
                each_target(d, &table, (x, y, z), |off, row| {
                    let grow = &gs[row * m..(row + 1) * m];
                    let dw = &mut dwt[off * 4 * m..(off + 1) * 4 * m];
                    for (ch, &cv) in c.iter().enumerate() {
                        for (dj, &gj) in dw[ch * m..(ch + 1) * m].iter_mut().zip(grow) {
                            *dj = *dj + gj * cv;
                        }
                    }
                });
            }
            let db = &mut dwt[k * m..(k + 1) * m];
            for grow in gs.chunks_exact(m) {
                for (dj, &gj) in db.iter_mut().zip(grow) {
                    *dj = *dj + gj;
                }
            }
            dwt
        })
        .collect();
    let mut dwt = vec![T::zero(); (k + 1) * m];
    for part in &parts {
        for (a, &b) in dwt.iter_mut().zip(part) {
            *a = *a + b;
        }
    }
    // back to [m, K + 1]
    transpose(&dwt, k + 1)
}

impl CustomOp2 for VoxelConv {
    fn name(&self) -> &'static str {
        "nbagent-voxel-conv"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let d = dims(l1, l2, self.patch, self.size)?;
        let t = (d.n / d.p).pow(3);
        let shape = Shape::from((d.b * t, d.p.pow(3), d.m));
        let out = match s1.dtype() {
            DType::F32 => CpuStorage::F32(fwd(slice::<f32>(s1, l1)?, slice(s2, l2)?, &d)),
            DType::F64 => CpuStorage::F64(fwd(slice::<f64>(s1, l1)?, slice(s2, l2)?, &d)),
            dt => candle_core::bail!("voxel conv: dtype {dt:?}"),
        };
        Ok((out, shape))
    }

    fn bwd(&self, vox: &Tensor, wb: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let d = dims(vox.layout(), wb.layout(), self.patch, self.size)?;
        let grad = grad.contiguous()?;
        let (vg, vl) = vox.storage_and_layout();
        let vs = cpu(&vg, "voxel conv bwd")?;
        let (gg, gl) = grad.storage_and_layout();
        let gs = cpu(&gg, "voxel conv bwd")?;
        let dwb = match vox.dtype() {
            DType::F32 => Tensor::from_vec(bwd(slice::<f32>(vs, vl)?, slice(gs, gl)?, &d), wb.shape(), wb.device())?,
            DType::F64 => Tensor::from_vec(bwd(slice::<f64>(vs, vl)?, slice(gs, gl)?, &d), wb.shape(), wb.device())?,
            dt => candle_core::bail!("voxel conv bwd: dtype {dt:?}"),
        };
        Ok((None, Some(dwb)))
    }
}

/// `out [b t, p^3, m]`: for each voxel (in patch order, as `perceiver::patchify`), the bias plus
/// `sum_d W_d . c(v + d)` over the `size^3` offsets `d`, `c` a voxel's mean rgb and occupancy
/// (zero outside the grid and at empty voxels), from `voxels [b, 10, n, n, n]` and
/// `wb [m, size^3 * 4 + 1]` (`[w | b]`, the inputs in C order over the offsets, then channel).
/// The voxels get no gradient (they are data).
pub fn voxel_conv(voxels: &Tensor, wb: &Tensor, patch: usize, size: usize) -> Result<Tensor> {
    if crate::kernels::composed::off_cpu(voxels) {
        return crate::kernels::composed::voxel_conv(voxels, wb, patch, size, &CONV_CHANNELS);
    }
    voxels.contiguous()?.apply_op2(&wb.contiguous()?, VoxelConv { patch, size })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// A sparse random grid: about one voxel in five occupied, the others all zero.
    fn grid(b: usize, n: usize, seed: u64) -> Tensor {
        use rand::Rng;
        let mut rng = crate::util::rng_for(seed, "vconv-test");
        let n3 = n * n * n;
        let mut v = vec![0f64; b * CHANNELS * n3];
        for s in 0..b {
            for i in 0..n3 {
                if rng.random::<f64>() < 0.2 {
                    for ch in 0..CHANNELS {
                        v[(s * CHANNELS + ch) * n3 + i] = if ch == 9 { 1.0 } else { rng.random_range(-1.0..1.0) };
                    }
                }
            }
        }
        Tensor::from_vec(v, (b, CHANNELS, n, n, n), &Device::Cpu).unwrap()
    }

    /// The convolution by its definition, gathering at every voxel, in grid order `[b, n^3, m]`.
    fn dense(vox: &Tensor, wb: &Tensor, s: usize) -> Vec<f64> {
        let (b, _, n, _, _) = vox.dims5().unwrap();
        let v: Vec<f64> = vox.flatten_all().unwrap().to_vec1().unwrap();
        let w: Vec<Vec<f64>> = wb.to_vec2().unwrap();
        let (m, k) = (w.len(), conv_inputs(s));
        let n3 = n * n * n;
        let r = (s / 2) as isize;
        let mut out = vec![0.0; b * n3 * m];
        for bi in 0..b {
            for i in 0..n3 {
                let (x, y, z) = ((i / (n * n)) as isize, (i / n % n) as isize, (i % n) as isize);
                for j in 0..m {
                    let mut acc = w[j][k];
                    let mut o = 0;
                    for dx in -r..=r {
                        for dy in -r..=r {
                            for dz in -r..=r {
                                let (ux, uy, uz) = (x + dx, y + dy, z + dz);
                                let inside = [ux, uy, uz].iter().all(|c| (0..n as isize).contains(c));
                                for (ci, &ch) in CONV_CHANNELS.iter().enumerate() {
                                    if inside {
                                        let u = ((ux * n as isize + uy) * n as isize + uz) as usize;
                                        acc += w[j][o * 4 + ci] * v[(bi * CHANNELS + ch) * n3 + u];
                                    }
                                }
                                o += 1;
                            }
                        }
                    }
                    out[(bi * n3 + i) * m + j] = acc;
                }
            }
        }
        out
    }

    /// Patch-order output back to grid order `[b, n^3, m]`.
    fn to_grid(out: &Tensor, b: usize, n: usize, p: usize) -> Vec<f64> {
        let m = out.dim(2).unwrap();
        let o: Vec<f64> = out.flatten_all().unwrap().to_vec1().unwrap();
        let d = Dims { b, n, p, s: 3, m };
        let n3 = n * n * n;
        let mut g = vec![0.0; b * n3 * m];
        for bi in 0..b {
            for i in 0..n3 {
                let row = d.row(i / (n * n), i / n % n, i % n);
                for j in 0..m {
                    g[(bi * n3 + i) * m + j] = o[(bi * n3 + row) * m + j];
                }
            }
        }
        g
    }

    #[test]
    fn sparse_scatter_equals_the_dense_convolution() {
        for (n, p, s, m) in [(8, 4, 3, 5), (6, 2, 5, 3), (4, 4, 3, 16)] {
            let vox = grid(2, n, n as u64 + s as u64);
            let k = conv_inputs(s);
            let wb = crate::util::randn("vconv.rs:315", 0.0, 1.0, (m, k + 1), candle_core::DType::F64, &Device::Cpu)
                .unwrap();
            let got = to_grid(&voxel_conv(&vox, &wb, p, s).unwrap(), 2, n, p);
            let want = dense(&vox, &wb, s);
            for (a, b) in got.iter().zip(&want) {
                assert!((a - b).abs() < 1e-10, "n {n} p {p} s {s}: {a} against {b}");
            }
        }
    }

    #[test]
    fn shifting_the_scene_by_a_voxel_shifts_the_features() {
        // translation equivariance away from the border: the reason for the layer
        let n = 8;
        let vox = grid(1, n, 3);
        // clear a border of two voxels so nothing leaves the grid, then move by +1 in y
        let v: Vec<f64> = vox.flatten_all().unwrap().to_vec1().unwrap();
        let n3 = n * n * n;
        let (mut a, mut b) = (vec![0.0; v.len()], vec![0.0; v.len()]);
        for ch in 0..CHANNELS {
            for x in 2..n - 2 {
                for y in 2..n - 3 {
                    for z in 2..n - 2 {
                        let i = (x * n + y) * n + z;
                        a[ch * n3 + i] = v[ch * n3 + i];
                        b[ch * n3 + i + n] = v[ch * n3 + i];
                    }
                }
            }
        }
        let t = |v: Vec<f64>| Tensor::from_vec(v, (1, CHANNELS, n, n, n), &Device::Cpu).unwrap();
        let wb = crate::util::randn(
            "vconv.rs:345",
            0.0,
            1.0,
            (4, conv_inputs(3) + 1),
            candle_core::DType::F64,
            &Device::Cpu,
        )
        .unwrap();
        let fa = to_grid(&voxel_conv(&t(a), &wb, 4, 3).unwrap(), 1, n, 4);
        let fb = to_grid(&voxel_conv(&t(b), &wb, 4, 3).unwrap(), 1, n, 4);
        for x in 0..n {
            for y in 0..n - 1 {
                for z in 0..n {
                    let (i, j) = ((x * n + y) * n + z, (x * n + y + 1) * n + z);
                    for f in 0..4 {
                        assert!((fa[i * 4 + f] - fb[j * 4 + f]).abs() < 1e-12);
                    }
                }
            }
        }
    }

    #[test]
    fn weight_gradient_matches_finite_differences_and_threads_keep_the_bits() {
        let (n, p, s, m) = (6, 3, 3, 4);
        let vox = grid(3, n, 11);
        let wb = Var::from_tensor(
            &crate::util::randn(
                "vconv.rs:364",
                0.0,
                0.5,
                (m, conv_inputs(s) + 1),
                candle_core::DType::F64,
                &Device::Cpu,
            )
            .unwrap(),
        )
        .unwrap();
        let probe = crate::util::randn(
            "vconv.rs:365",
            0.0,
            1.0,
            (3 * (n / p).pow(3), p.pow(3), m),
            candle_core::DType::F64,
            &Device::Cpu,
        )
        .unwrap();
        let loss = |w: &Tensor| (voxel_conv(&vox, w, p, s).unwrap() * &probe).unwrap().sum_all().unwrap();
        let grads = loss(wb.as_tensor()).backward().unwrap();
        let g: Vec<Vec<f64>> = grads.get(&wb).unwrap().to_vec2().unwrap();
        let w0: Vec<Vec<f64>> = wb.as_tensor().to_vec2().unwrap();
        let eps = 1e-5;
        for (j, c) in [(0, 0), (1, 13), (3, 107), (2, conv_inputs(s))] {
            let at = |delta: f64| {
                let mut w = w0.clone();
                w[j][c] += delta;
                loss(&Tensor::new(w, &Device::Cpu).unwrap()).to_scalar::<f64>().unwrap()
            };
            let fd = (at(eps) - at(-eps)) / (2.0 * eps);
            assert!((fd - g[j][c]).abs() < 1e-6 * (1.0 + fd.abs()), "w[{j}][{c}]: {fd} against {}", g[j][c]);
        }
        // one thread and two give the same bits, forward and backward
        let on = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let vf = vox.to_dtype(DType::F32).unwrap();
                let wf = Var::from_tensor(&wb.as_tensor().to_dtype(DType::F32).unwrap()).unwrap();
                let out = voxel_conv(&vf, wf.as_tensor(), p, s).unwrap();
                let pf = probe.to_dtype(DType::F32).unwrap();
                let gw = (&out * &pf).unwrap().sum_all().unwrap().backward().unwrap().get(&wf).unwrap().clone();
                let bits = |t: &Tensor| -> Vec<u32> {
                    t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|x| x.to_bits()).collect()
                };
                (bits(&out), bits(&gw))
            })
        };
        assert_eq!(on(1), on(2));
    }
}
