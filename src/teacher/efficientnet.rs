//! EfficientNet-Lite0 (Tan & Le; the Lite variant: no squeeze-and-excitation, ReLU6, the stem and
//! head of fixed width) as inference only, on the weights of `lite0_weights` (lukemelas-style
//! names: `_conv_stem`, `_bn0`, `_blocks.N._expand_conv / _bn0 / _depthwise_conv / _bn1 /
//! _project_conv / _bn2`, `_conv_head`, `_bn1`, `_fc`).
//!
//! The 16 MBConv blocks are EfficientNet-B0's: stages of (repeats, stride) (1, 1), (2, 2), (2, 2),
//! (3, 2), (3, 1), (4, 2), (1, 1); the kernel sizes, expansions and widths are read from the
//! weights' shapes. Convolutions use TensorFlow's "same" padding (the weights come from the TF
//! release, and the PyTorch port pads statically the same way: at stride 2 on an even side, one
//! row and column after, none before). Batch norm (eps 1e-3, the TF models') is folded into the
//! weights (its scale, per output channel) and a bias (its shift); a pointwise convolution runs as
//! a matmul over the pixels. Assumed, not checked against the original code: the input
//! normalisation `(x - 0.5) / 0.5` for RGB in [0, 1] (the Lite models' `(x - 127) / 128`).

use anyhow::{bail, Context, Result};
use candle_core::{Tensor, D};
use std::collections::BTreeMap;

const BN_EPS: f64 = 1e-3;
/// Each block's stride: the first of stages 2, 3, 4 and 6 halve the resolution.
const STRIDE2: [usize; 4] = [1, 3, 5, 11];
const BLOCKS: usize = 16;

/// A convolution with its batch norm folded in: the norm's scale into the weight (per output
/// channel), its shift as the bias.
#[derive(Debug, Clone)]
struct ConvBn {
    weight: Tensor,
    shift: Tensor,
    stride: usize,
    groups: usize,
}

impl ConvBn {
    fn new(w: &BTreeMap<String, Tensor>, conv: &str, bn: &str, stride: usize, depthwise: bool) -> Result<ConvBn> {
        let get = |n: &str| w.get(n).cloned().with_context(|| format!("EfficientNet-Lite0: no weight {n}"));
        let weight = get(&format!("{conv}.weight"))?;
        let gamma = get(&format!("{bn}.weight"))?;
        let beta = get(&format!("{bn}.bias"))?;
        let mean = get(&format!("{bn}.running_mean"))?;
        let var = get(&format!("{bn}.running_var"))?;
        let scale = (gamma / (var + BN_EPS)?.sqrt()?)?;
        let shift = (beta - (&mean * &scale)?)?;
        let groups = if depthwise { weight.dim(0)? } else { 1 };
        let o = weight.dim(0)?;
        let weight = weight.broadcast_mul(&scale.reshape((o, 1, 1, 1))?)?;
        Ok(ConvBn { weight, shift, stride, groups })
    }

    /// `[b, c, h, w]` -> convolution with TF "same" padding, then the folded batch norm.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let k = self.weight.dim(3)?;
        let c = self.shift.dim(0)?;
        if k == 1 && self.stride == 1 && self.groups == 1 {
            // a pointwise convolution is a matmul over the pixels: [o, i] x [b, i, h w]
            let (b, i, h, w) = x.dims4()?;
            let y = self.weight.reshape((1, c, i))?.broadcast_matmul(&x.reshape((b, i, h * w))?)?;
            return Ok(y.broadcast_add(&self.shift.reshape((1, c, 1))?)?.reshape((b, c, h, w))?);
        }
        let mut x = x.clone();
        for dim in [2, 3] {
            let n = x.dim(dim)?;
            let out = n.div_ceil(self.stride);
            let total = ((out - 1) * self.stride + k).saturating_sub(n);
            if total > 0 {
                x = x.pad_with_zeros(dim, total / 2, total - total / 2)?;
            }
        }
        let y = if self.groups > 1 {
            depthwise(&x, &self.weight, self.stride)?
        } else {
            x.conv2d(&self.weight, 0, self.stride, 1, 1)?
        };
        Ok(y.broadcast_add(&self.shift.reshape((1, c, 1, 1))?)?)
    }
}

/// A depthwise convolution (one `k x k` filter per channel, `weight [c, 1, k, k]`) of an already
/// padded `[b, c, h, w]` input at `stride`, as plain loops: candle's grouped `conv2d` runs one
/// small convolution per group, which made the network's depthwise layers most of its time.
fn depthwise(x: &Tensor, weight: &Tensor, stride: usize) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let k = weight.dim(3)?;
    let (oh, ow) = ((h - k) / stride + 1, (w - k) / stride + 1);
    let xs: Vec<f32> = x.flatten_all()?.to_vec1()?;
    let ws: Vec<f32> = weight.flatten_all()?.to_vec1()?;
    let mut out = vec![0f32; b * c * oh * ow];
    for (plane, o) in out.chunks_mut(oh * ow).enumerate() {
        let ch = plane % c;
        let img = &xs[plane * h * w..(plane + 1) * h * w];
        let f = &ws[ch * k * k..(ch + 1) * k * k];
        // an output row accumulates each tap times a slice of an input row (contiguous at
        // stride 1, so the inner loop vectorises), taps in the same order as a per-pixel sum
        for r in 0..oh {
            let orow = &mut o[r * ow..(r + 1) * ow];
            for dr in 0..k {
                let irow = &img[(r * stride + dr) * w..(r * stride + dr + 1) * w];
                for dq in 0..k {
                    let fv = f[dr * k + dq];
                    if stride == 1 {
                        for (a, &x) in orow.iter_mut().zip(&irow[dq..dq + ow]) {
                            *a += fv * x;
                        }
                    } else {
                        for (q, a) in orow.iter_mut().enumerate() {
                            *a += fv * irow[q * stride + dq];
                        }
                    }
                }
            }
        }
    }
    Ok(Tensor::from_vec(out, (b, c, oh, ow), x.device())?)
}

fn relu6(x: &Tensor) -> Result<Tensor> {
    Ok(x.clamp(0f32, 6f32)?)
}

#[derive(Debug, Clone)]
struct Block {
    expand: Option<ConvBn>,
    depthwise: ConvBn,
    project: ConvBn,
    skip: bool,
}

/// EfficientNet-Lite0's feature extractor and classifier.
#[derive(Debug, Clone)]
pub struct Lite0 {
    stem: ConvBn,
    blocks: Vec<Block>,
    head: ConvBn,
    fc: (Tensor, Tensor),
}

impl Lite0 {
    pub fn new(w: &BTreeMap<String, Tensor>) -> Result<Lite0> {
        let stem = ConvBn::new(w, "_conv_stem", "_bn0", 2, false)?;
        let mut blocks = Vec::with_capacity(BLOCKS);
        for i in 0..BLOCKS {
            let p = format!("_blocks.{i}");
            let stride = if STRIDE2.contains(&i) { 2 } else { 1 };
            let expand = if w.contains_key(&format!("{p}._expand_conv.weight")) {
                Some(ConvBn::new(w, &format!("{p}._expand_conv"), &format!("{p}._bn0"), 1, false)?)
            } else {
                None
            };
            let depthwise = ConvBn::new(w, &format!("{p}._depthwise_conv"), &format!("{p}._bn1"), stride, true)?;
            let project = ConvBn::new(w, &format!("{p}._project_conv"), &format!("{p}._bn2"), 1, false)?;
            let inp = match &expand {
                Some(e) => e.weight.dim(1)?,
                None => depthwise.weight.dim(0)?,
            };
            let skip = stride == 1 && inp == project.weight.dim(0)?;
            blocks.push(Block { expand, depthwise, project, skip });
        }
        if w.contains_key(&format!("_blocks.{BLOCKS}._project_conv.weight")) {
            bail!("EfficientNet-Lite0: the weights have more than {BLOCKS} blocks");
        }
        let head = ConvBn::new(w, "_conv_head", "_bn1", 1, false)?;
        let fc = (w["_fc.weight"].clone(), w["_fc.bias"].clone());
        Ok(Lite0 { stem, blocks, head, fc })
    }

    /// RGB `[b, 3, h, w]` in [0, 1] -> the output of every block (`[b, c_i, h_i, w_i]`, 16 maps).
    pub fn blocks(&self, rgb: &Tensor) -> Result<Vec<Tensor>> {
        self.blocks_to(rgb, self.blocks.len() - 1)
    }

    /// The output of block `last` (0-based) alone, the later blocks not run.
    pub fn block(&self, rgb: &Tensor, last: usize) -> Result<Tensor> {
        self.blocks_to(rgb, last)?.pop().context("no blocks")
    }

    /// The outputs of blocks `0..=last`.
    fn blocks_to(&self, rgb: &Tensor, last: usize) -> Result<Vec<Tensor>> {
        if last >= self.blocks.len() {
            bail!("block {last} of a network of {} blocks", self.blocks.len());
        }
        let mut x = relu6(&self.stem.forward(&((rgb - 0.5)? / 0.5)?)?)?;
        let mut out = Vec::with_capacity(last + 1);
        for b in &self.blocks[..=last] {
            let mut h = x.clone();
            if let Some(e) = &b.expand {
                h = relu6(&e.forward(&h)?)?;
            }
            h = relu6(&b.depthwise.forward(&h)?)?;
            h = b.project.forward(&h)?;
            x = if b.skip { (h + &x)? } else { h };
            out.push(x.clone());
        }
        Ok(out)
    }

    /// ImageNet logits `[b, 1000]` of RGB `[b, 3, h, w]` in [0, 1].
    pub fn classify(&self, rgb: &Tensor) -> Result<Tensor> {
        let last = self.blocks(rgb)?.pop().context("no blocks")?;
        let h = relu6(&self.head.forward(&last)?)?;
        let pooled = h.mean(D::Minus1)?.mean(D::Minus1)?;
        Ok(pooled.matmul(&self.fc.0.t()?)?.broadcast_add(&self.fc.1)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The loop depthwise convolution gives candle's grouped `conv2d` (stride 1 and 2, k 3 and 5).
    #[test]
    fn depthwise_matches_candles_grouped_convolution() {
        let dev = Device::Cpu;
        for (k, stride) in [(3usize, 1usize), (3, 2), (5, 2), (5, 1)] {
            let x = crate::util::randn("dw:x", 0.0, 1.0, (2, 3, 9, 8), candle_core::DType::F32, &dev).unwrap();
            let w = crate::util::randn("dw:w", 0.0, 1.0, (3, 1, k, k), candle_core::DType::F32, &dev).unwrap();
            let a: Vec<f32> = depthwise(&x, &w, stride).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let b: Vec<f32> = x.conv2d(&w, 0, stride, 1, 3).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            assert_eq!(a.len(), b.len());
            assert!(a.iter().zip(&b).all(|(p, q)| (p - q).abs() < 1e-4), "k {k} stride {stride}");
        }
    }

    /// TF "same" padding and the folded batch norm against a direct computation: a 3x3 depthwise
    /// convolution at stride 2 on a 4x4 image pads one row and column after and none before.
    #[test]
    fn same_padding_and_folded_batch_norm_by_hand() {
        let dev = Device::Cpu;
        let mut w = BTreeMap::new();
        // two channels, depthwise: channel c's kernel is all (c + 1)
        let k: Vec<f32> = (0..2).flat_map(|c| vec![(c + 1) as f32; 9]).collect();
        w.insert("c.weight".to_string(), Tensor::from_vec(k, (2, 1, 3, 3), &dev).unwrap());
        w.insert("b.weight".into(), Tensor::new(&[2.0f32, 1.0], &dev).unwrap());
        w.insert("b.bias".into(), Tensor::new(&[0.5f32, -1.0], &dev).unwrap());
        w.insert("b.running_mean".into(), Tensor::new(&[1.0f32, 0.0], &dev).unwrap());
        w.insert("b.running_var".into(), Tensor::new(&[4.0f32 - 1e-3, 1.0 - 1e-3], &dev).unwrap());
        let conv = ConvBn::new(&w, "c", "b", 2, true).unwrap();
        let x: Vec<f32> = (0..32).map(|i| i as f32).collect();
        let x = Tensor::from_vec(x, (1, 2, 4, 4), &dev).unwrap();
        let y: Vec<f32> = conv.forward(&x).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(y.len(), 2 * 2 * 2);
        let img = |c: usize, r: i64, q: i64| {
            if (0..4).contains(&r) && (0..4).contains(&q) {
                (c * 16 + r as usize * 4 + q as usize) as f32
            } else {
                0.0
            }
        };
        for c in 0..2 {
            let (scale, shift) = if c == 0 { (2.0 / 2.0, 0.5 - 1.0) } else { (1.0, -1.0) };
            for (i, (r, q)) in [(0, 0), (0, 1), (1, 0), (1, 1)].iter().enumerate() {
                // output (r, q) covers rows 2r..2r+2 and columns 2q..2q+2 (no padding before)
                let mut s = 0.0;
                for dr in 0..3 {
                    for dq in 0..3 {
                        s += (c + 1) as f32 * img(c, 2 * r + dr, 2 * q + dq);
                    }
                }
                let want = s * scale + shift;
                assert!((y[c * 4 + i] - want).abs() < 1e-3, "channel {c} ({r}, {q}): {} vs {want}", y[c * 4 + i]);
            }
        }
    }

    /// A pointwise (1 x 1) convolution, which runs as a matmul, against a hand computation with
    /// the folded norm: out[o] = (sum_i w[o, i] x[i] - mean) * gamma / sqrt(var + eps) + beta.
    #[test]
    fn pointwise_convolution_by_hand() {
        let dev = Device::Cpu;
        let mut w = BTreeMap::new();
        let k = [1.0f32, -2.0, 0.5, 3.0, 0.0, 1.0]; // [o = 2, i = 3]
        w.insert("c.weight".to_string(), Tensor::from_vec(k.to_vec(), (2, 3, 1, 1), &dev).unwrap());
        w.insert("b.weight".into(), Tensor::new(&[2.0f32, 1.0], &dev).unwrap());
        w.insert("b.bias".into(), Tensor::new(&[0.5f32, -1.0], &dev).unwrap());
        w.insert("b.running_mean".into(), Tensor::new(&[1.0f32, 0.0], &dev).unwrap());
        w.insert("b.running_var".into(), Tensor::new(&[4.0f32 - 1e-3, 1.0 - 1e-3], &dev).unwrap());
        let conv = ConvBn::new(&w, "c", "b", 1, false).unwrap();
        let x: Vec<f32> = (0..2 * 3 * 2 * 2).map(|i| i as f32 * 0.5 - 2.0).collect();
        let xt = Tensor::from_vec(x.clone(), (2, 3, 2, 2), &dev).unwrap();
        let y: Vec<f32> = conv.forward(&xt).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let (gamma, beta, mean, sd) = ([2.0f32, 1.0], [0.5f32, -1.0], [1.0f32, 0.0], [2.0f32, 1.0]);
        for b in 0..2 {
            for o in 0..2 {
                for p in 0..4 {
                    let dot: f32 = (0..3).map(|i| k[o * 3 + i] * x[(b * 3 + i) * 4 + p]).sum();
                    let want = (dot - mean[o]) * gamma[o] / sd[o] + beta[o];
                    let got = y[(b * 2 + o) * 4 + p];
                    assert!((got - want).abs() < 1e-4, "b {b} o {o} p {p}: {got} vs {want}");
                }
            }
        }
    }
}
