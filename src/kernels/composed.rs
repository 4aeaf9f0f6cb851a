//! The fused kernels as compositions of candle ops, for tensors that are not on the CPU (a CUDA
//! GPU with `--features cuda`): candle runs each op with its own CUDA kernel and autograd gives
//! the backward. Each function computes what its fused CPU kernel computes, and a test checks both
//! on the CPU, values and gradients, in f64 (the fused kernels are the reference). Dispatch is by
//! the input's device in each kernel's public function, so CPU runs never come here and keep
//! their bits.

use candle_core::{DType, Result, Tensor, D};

/// Softmax over the last dimension (max-subtracted, so large logits do not overflow).
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    let m = x.max_keepdim(D::Minus1)?.detach();
    let e = x.broadcast_sub(&m)?.exp()?;
    e.broadcast_div(&e.sum_keepdim(D::Minus1)?)
}

/// LayerNorm over the last dimension with the biased variance, as the fused kernel.
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
    xc.broadcast_div(&(var + eps)?.sqrt()?)?.broadcast_mul(w)?.broadcast_add(b)
}

/// `x + b` over the last dimension.
pub fn add_bias(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    x.broadcast_add(b)
}

/// `a * gelu(g)`, `a` the first half of the last dimension and `g` the second (erf GELU). The GELU
/// is `g (1 + erf(g / sqrt 2)) / 2` from candle's `erf`, whose backward is exact; candle's own
/// `gelu_erf` rounds `1 / sqrt(2 pi)` to 0.398942 in its backward (2e-7 off).
pub fn geglu(x: &Tensor) -> Result<Tensor> {
    let h = x.dim(D::Minus1)? / 2;
    let a = x.narrow(D::Minus1, 0, h)?;
    let g = x.narrow(D::Minus1, h, h)?;
    let gelu = ((g.clone() * 0.5)? * ((g * std::f64::consts::FRAC_1_SQRT_2)?.erf()? + 1.0)?)?;
    a * gelu
}

/// Leaky ReLU, `max(x, 0) + slope * min(x, 0)` (candle-nn's form).
pub fn leaky_relu(x: &Tensor, slope: f64) -> Result<Tensor> {
    let z = x.zeros_like()?;
    x.maximum(&z)? + (x.minimum(&z)? * slope)?
}

/// The gated voxel skip: `out [R, P] = sum_j g[r, j] lrelu(w_j . x[r, v] + b_j)` from `x [R, P, f]`,
/// `wb [k, f + 1]` and `g [R, k]`; `x`'s channels before `dx_from` get no gradient.
pub fn voxel_skip(x: &Tensor, wb: &Tensor, g: &Tensor, slope: f64, dx_from: usize) -> Result<Tensor> {
    let (r, p, f) = x.dims3()?;
    let k = wb.dim(0)?;
    let x = if dx_from > 0 && dx_from < f {
        Tensor::cat(&[x.narrow(2, 0, dx_from)?.detach(), x.narrow(2, dx_from, f - dx_from)?], 2)?
    } else if dx_from >= f {
        x.detach()
    } else {
        x.clone()
    };
    let w = wb.narrow(1, 0, f)?;
    let bias = wb.narrow(1, f, 1)?.squeeze(1)?;
    let h = crate::device::matmul(&x.reshape((r * p, f))?, &w.t()?)?.broadcast_add(&bias)?;
    let h = leaky_relu(&h, slope)?.reshape((r, p, k))?;
    h.broadcast_mul(&g.unsqueeze(1)?)?.sum(2)
}

/// The sparse voxel convolution as a dense one: `out [b t, p^3, m]` (patch order) with
/// `out[v] = bias + sum_d W_d . c(v + d)`, `c` channels 3, 4, 5 and 9 of `voxels [b, 10, n, n, n]`
/// (zero outside the grid), `wb [m, s^3 * 4 + 1]`, offsets `d` in C order. One `[b n^3, 4] x
/// [4, m]` product per offset; the voxels get no gradient.
pub fn voxel_conv(voxels: &Tensor, wb: &Tensor, patch: usize, size: usize, channels: &[usize]) -> Result<Tensor> {
    let (b, _, n, _, _) = voxels.dims5()?;
    let m = wb.dim(0)?;
    let c_len = channels.len();
    let r = size / 2;
    let idx = Tensor::new(channels.iter().map(|&c| c as u32).collect::<Vec<_>>(), voxels.device())?;
    let c = voxels.detach().index_select(&idx, 1)?;
    let c = c.pad_with_zeros(2, r, r)?.pad_with_zeros(3, r, r)?.pad_with_zeros(4, r, r)?;
    // [b, n + 2r, n + 2r, n + 2r, 4]: a voxel's channels last
    let c = c.permute((0, 2, 3, 4, 1))?;
    let taps = size.pow(3) * c_len;
    let mut out = wb.narrow(1, taps, 1)?.squeeze(1)?.reshape((1, m))?.broadcast_as((b * n * n * n, m))?.contiguous()?;
    let mut o = 0;
    for dx in 0..size {
        for dy in 0..size {
            for dz in 0..size {
                let shifted = c.narrow(1, dx, n)?.narrow(2, dy, n)?.narrow(3, dz, n)?.contiguous()?;
                let w = wb.narrow(1, o * c_len, c_len)?;
                let term = crate::device::matmul(&shifted.reshape((b * n * n * n, c_len))?, &w.t()?)?;
                out = (out + term)?;
                o += 1;
            }
        }
    }
    // C order [b, x, y, z, m] to patch order [b, tokens, voxels of a patch, m]
    let q = n / patch;
    let out = out.reshape((b * q, patch, q, patch, q, patch * m))?;
    let out = out.permute((0, 2, 4, 1, 3, 5))?.contiguous()?;
    out.reshape((b * q * q * q, patch * patch * patch, m))
}

/// Multi-head attention of `q [b, n, h d]` over `k, v [b, m, h d]`, scores scaled by `d^-1/2`.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, heads: usize, d: usize) -> Result<Tensor> {
    let (b, n, _) = q.dims3()?;
    let m = k.dim(1)?;
    let split =
        |t: &Tensor, len: usize| -> Result<Tensor> { t.reshape((b, len, heads, d))?.transpose(1, 2)?.contiguous() };
    let scores = crate::device::matmul(&(split(q, n)? * (d as f64).powf(-0.5))?, &split(k, m)?.t()?.contiguous()?)?;
    let att = softmax_last(&scores)?;
    crate::device::matmul(&att, &split(v, m)?)?.transpose(1, 2)?.reshape((b, n, heads * d))
}

/// Self-attention over the stacked `qkv [b, n, 3 h d]` (q, k, v in that order).
pub fn self_attention(qkv: &Tensor, heads: usize, d: usize) -> Result<Tensor> {
    let inner = heads * d;
    attention(&qkv.narrow(2, 0, inner)?, &qkv.narrow(2, inner, inner)?, &qkv.narrow(2, 2 * inner, inner)?, heads, d)
}

/// Cross-attention of `q [b, n, h d]` over the stacked `kv [b, m, 2 h d]` (k then v).
pub fn cross_attention(q: &Tensor, kv: &Tensor, heads: usize, d: usize) -> Result<Tensor> {
    let inner = heads * d;
    attention(q, &kv.narrow(2, 0, inner)?, &kv.narrow(2, inner, inner)?, heads, d)
}

/// Does this tensor take the composition (it is not on the CPU)?
pub fn off_cpu(x: &Tensor) -> bool {
    !x.device().is_cpu()
}

/// f64 values of a tensor (tests).
pub fn values(t: &Tensor) -> Result<Vec<f64>> {
    t.flatten_all()?.to_dtype(DType::F64)?.to_vec1()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::voxel::CHANNELS;
    use candle_core::{Device, Var};

    fn randn(label: &str, shape: &[usize]) -> Var {
        Var::from_tensor(&crate::util::randn(label, 0.0, 1.0, shape, DType::F64, &Device::Cpu).unwrap()).unwrap()
    }

    /// The device the compositions run on in `agree` (the CPU; a GPU in the `cuda` test) and the
    /// relative tolerance there.
    #[derive(Clone)]
    struct On(Device, f64);

    fn cpu() -> On {
        On(Device::Cpu, 1e-9)
    }

    /// Forward values and the gradients of every input of `fused` (on the CPU) and `composed`
    /// (on `on`'s device, from the same values) agree to `on`'s tolerance under a random linear
    /// loss of the output. The composition receives the inputs already on its device.
    fn agree_on(
        on: &On,
        name: &str,
        inputs: &[&Var],
        fused: impl Fn(&[Tensor]) -> Tensor,
        composed: impl Fn(&[Tensor]) -> Tensor,
    ) {
        let xs: Vec<Tensor> = inputs.iter().map(|v| v.as_tensor().clone()).collect();
        let there: Vec<Var> = xs.iter().map(|x| Var::from_tensor(&x.to_device(&on.0).unwrap()).unwrap()).collect();
        let ys: Vec<Tensor> = there.iter().map(|v| v.as_tensor().clone()).collect();
        let (a, b) = (fused(&xs), composed(&ys));
        assert_eq!(a.dims(), b.dims(), "{name}: shapes");
        let r = crate::util::randn(&format!("composed/{name}"), 0.0, 1.0, a.dims(), DType::F64, &Device::Cpu).unwrap();
        let ga = (&a * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let gb = (&b * &r.to_device(&on.0).unwrap()).unwrap().sum_all().unwrap().backward().unwrap();
        let close = |what: &str, x: &Tensor, y: &Tensor| {
            let (x, y) = (values(x).unwrap(), values(y).unwrap());
            assert_eq!(x.len(), y.len());
            let worst = x.iter().zip(&y).map(|(p, q)| (p - q).abs() / (1.0 + q.abs())).fold(0.0, f64::max);
            assert!(worst < on.1, "{name} {what}: worst relative difference {worst:e}");
        };
        close("forward", &a, &b);
        assert!(values(&a).unwrap().iter().any(|v| *v != 0.0), "{name}: an all-zero output checks nothing");
        for (i, (v, w)) in inputs.iter().zip(&there).enumerate() {
            match (ga.get(v.as_tensor()), gb.get(w.as_tensor())) {
                (Some(x), Some(y)) => close(&format!("gradient {i}"), x, y),
                (None, None) => {}
                // a gradient that is zero on one side may be missing on the other
                (Some(x), None) | (None, Some(x)) => {
                    assert!(values(x).unwrap().iter().all(|e| *e == 0.0), "{name}: gradient {i} on one side only")
                }
            }
        }
    }

    #[test]
    fn the_gpu_compositions_match_the_fused_cpu_kernels_values_and_gradients() {
        every_composition(&cpu());
    }

    /// Where a GPU is present (a `cuda` build on a machine with one), the compositions on the
    /// GPU against the fused kernels on the CPU, in f64; skipped with a note where none is.
    #[cfg(feature = "cuda")]
    #[test]
    fn the_compositions_on_a_gpu_match_the_fused_cpu_kernels() {
        // opened as `--device cuda` opens it: a missing driver is an error, not cudarc's panic
        match crate::device::DeviceSpec::Cuda(0).open() {
            Ok(dev) => {
                let on = On(dev, 1e-7);
                every_composition(&on);
                dense_convolution(&on);
            }
            Err(e) => eprintln!("no GPU here ({e}): the GPU comparison is skipped"),
        }
    }

    fn every_composition(on: &On) {
        let x = randn("c/x", &[3, 5, 8]);
        agree_on(
            on,
            "softmax",
            &[&x],
            |t| crate::kernels::softmax_last(&(&t[0] * 4.0).unwrap()).unwrap(),
            |t| softmax_last(&(&t[0] * 4.0).unwrap()).unwrap(),
        );
        let (w, b) = (randn("c/w", &[8]), randn("c/b", &[8]));
        agree_on(
            on,
            "layer norm",
            &[&x, &w, &b],
            |t| crate::kernels::layer_norm(&t[0], &t[1], &t[2], 1e-5).unwrap(),
            |t| layer_norm(&t[0], &t[1], &t[2], 1e-5).unwrap(),
        );
        agree_on(
            on,
            "bias",
            &[&x, &b],
            |t| crate::kernels::add_bias(&t[0], &t[1]).unwrap(),
            |t| add_bias(&t[0], &t[1]).unwrap(),
        );
        agree_on(on, "geglu", &[&x], |t| crate::kernels::geglu(&t[0]).unwrap(), |t| geglu(&t[0]).unwrap());
        agree_on(
            on,
            "leaky relu",
            &[&x],
            |t| crate::kernels::leaky_relu(&t[0], 0.02).unwrap(),
            |t| leaky_relu(&t[0], 0.02).unwrap(),
        );
        // the voxel skip, with and without the data channels' gradient cut
        let (sx, swb, sg) = (randn("c/sx", &[6, 8, 5]), randn("c/swb", &[4, 6]), randn("c/sg", &[6, 4]));
        for from in [0, 2] {
            agree_on(
                on,
                &format!("voxel skip from {from}"),
                &[&sx, &swb, &sg],
                |t| crate::kernels::voxel_skip_dx_from(&t[0], &t[1], &t[2], 0.02, from).unwrap(),
                |t| voxel_skip(&t[0], &t[1], &t[2], 0.02, from).unwrap(),
            );
        }
        // attention, self and cross
        let (h, d) = (2, 3);
        let qkv = randn("c/qkv", &[2, 5, 3 * h * d]);
        agree_on(
            on,
            "self-attention",
            &[&qkv],
            |t| crate::model::attn::self_attention(&t[0], h, d).unwrap(),
            |t| self_attention(&t[0], h, d).unwrap(),
        );
        let (q, kv) = (randn("c/q", &[2, 4, h * d]), randn("c/kv", &[2, 7, 2 * h * d]));
        agree_on(
            on,
            "cross-attention",
            &[&q, &kv],
            |t| crate::model::attn::cross_attention(&t[0], &t[1], h, d).unwrap(),
            |t| cross_attention(&t[0], &t[1], h, d).unwrap(),
        );
    }

    #[test]
    fn the_dense_voxel_convolution_matches_the_sparse_one() {
        dense_convolution(&cpu());
    }

    fn dense_convolution(on: &On) {
        use crate::model::vconv::{conv_inputs, voxel_conv as sparse, CONV_CHANNELS};
        use rand::Rng;
        let (b, n, p) = (2, 4, 2);
        let mut rng = crate::util::rng_for(7, "composed-vconv");
        let n3 = n * n * n;
        let mut v = vec![0f64; b * CHANNELS * n3];
        for s in 0..b {
            for i in 0..n3 {
                if rng.random::<f64>() < 0.3 {
                    for ch in 0..CHANNELS {
                        v[(s * CHANNELS + ch) * n3 + i] = if ch == 9 { 1.0 } else { rng.random_range(-1.0..1.0) };
                    }
                }
            }
        }
        let vox = Var::from_tensor(&Tensor::from_vec(v, (b, CHANNELS, n, n, n), &Device::Cpu).unwrap()).unwrap();
        for size in [3, 5] {
            let wb = randn(&format!("c/vwb{size}"), &[5, conv_inputs(size) + 1]);
            agree_on(
                on,
                &format!("voxel conv {size}"),
                &[&vox, &wb],
                |t| sparse(&t[0], &t[1], p, size).unwrap(),
                |t| voxel_conv(&t[0], &t[1], p, size, &CONV_CHANNELS).unwrap(),
            );
        }
    }
}
