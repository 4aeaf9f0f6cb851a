//! SSR's latent-conditioned NeRF head (paper Eq. 1; pixelNeRF's ResNet-FC as GNFactor uses it,
//! `../shared/reference/peract-rlbench-notes.md` section 5): for a point `x` with view direction
//! `d` and the policy's voxel feature `v_s` sampled there, `F(x, d, v_s) = (sigma, c, s)`.
//!
//! - Input: the positional encoding of `x` (normalised to [-1, 1] over the workspace) with
//!   `freqs` octaves from `freq_factor` (pixelNeRF: 6 and 1.5; `[x, sin(2^k f pi x), cos(2^k f pi
//!   x)]`, 39 numbers) and the raw unit direction (3).
//! - `lin_in` to `width`, then `blocks` ResNet-FC blocks `h += W1 relu(W0 relu(h))`; the feature
//!   enters through its own linear layer added before each of the first `combine` blocks.
//! - `lin_out` to `1 + 3 + semantic`: density by ReLU, colour by a sigmoid, the semantic feature
//!   linear. GNFactor: width 512, 5 blocks, combine 3; our CPU preset is smaller (`NerfConfig`).

use super::layers::{linear, Linear};
use candle_core::{Module, Result, Tensor, D};
use candle_nn::VarBuilder;

/// Sizes of the NeRF head.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NerfConfig {
    pub width: usize,
    pub blocks: usize,
    pub combine: usize,
    pub freqs: usize,
    pub freq_factor: f64,
    /// Channels of the rendered semantic feature (the teacher's).
    pub semantic: usize,
    /// Samples along each ray (the renderer's, kept with the head so a checkpoint renders as it
    /// trained).
    pub samples: usize,
}

impl NerfConfig {
    /// Numbers in a point's encoding: the point, sine and cosine per octave and axis.
    pub fn encoded(&self) -> usize {
        3 + 6 * self.freqs
    }
}

/// pixelNeRF's positional encoding of points `[p, 3]`: `[x, sin(2^k f pi x) for k, cos(..) for
/// k]` per axis, `[p, 3 + 6 freqs]`.
pub fn positional_encoding(x: &Tensor, freqs: usize, factor: f64) -> Result<Tensor> {
    let mut parts = vec![x.clone()];
    let mut sins = Vec::with_capacity(freqs);
    let mut coss = Vec::with_capacity(freqs);
    for k in 0..freqs {
        let scaled = (x * (factor * std::f64::consts::PI * (1u64 << k) as f64))?;
        sins.push(scaled.sin()?);
        coss.push(scaled.cos()?);
    }
    parts.extend(sins);
    parts.extend(coss);
    Tensor::cat(&parts, D::Minus1)
}

/// What the head gives per point.
pub struct Field {
    /// `[p]`, non-negative.
    pub sigma: Tensor,
    /// `[p, 3]` in (0, 1).
    pub rgb: Tensor,
    /// `[p, semantic]`.
    pub semantic: Tensor,
}

fn sigmoid(x: &Tensor) -> Result<Tensor> {
    // 1 / (1 + e^-x) from basic ops, so that autograd reaches it
    (x.neg()?.exp()? + 1.0)?.recip()
}

/// The NeRF head.
#[derive(Debug, Clone)]
pub struct NerfHead {
    cfg: NerfConfig,
    lin_in: Linear,
    lin_z: Vec<Linear>,
    blocks: Vec<(Linear, Linear)>,
    lin_out: Linear,
}

impl NerfHead {
    /// The head for features of `feature` channels, under `vb` (`nerf.*`).
    pub fn new(cfg: NerfConfig, feature: usize, vb: VarBuilder) -> Result<NerfHead> {
        let w = cfg.width;
        if cfg.combine > cfg.blocks {
            candle_core::bail!("nerf: combine {} > blocks {}", cfg.combine, cfg.blocks);
        }
        Ok(NerfHead {
            cfg,
            lin_in: linear(cfg.encoded() + 3, w, vb.pp("lin_in"))?,
            lin_z: (0..cfg.combine).map(|i| linear(feature, w, vb.pp(format!("lin_z{i}")))).collect::<Result<_>>()?,
            blocks: (0..cfg.blocks)
                .map(|i| {
                    Ok((linear(w, w, vb.pp(format!("block{i}.fc0")))?, linear(w, w, vb.pp(format!("block{i}.fc1")))?))
                })
                .collect::<Result<_>>()?,
            lin_out: linear(w, 4 + cfg.semantic, vb.pp("lin_out"))?,
        })
    }

    pub fn config(&self) -> &NerfConfig {
        &self.cfg
    }

    /// `x [p, 3]` (workspace-normalised), `dir [p, 3]` (unit), `feature [p, c]` -> the field.
    pub fn forward(&self, x: &Tensor, dir: &Tensor, feature: &Tensor) -> Result<Field> {
        let enc = positional_encoding(x, self.cfg.freqs, self.cfg.freq_factor)?;
        let mut h = self.lin_in.forward(&Tensor::cat(&[&enc, dir], D::Minus1)?)?;
        for (i, (fc0, fc1)) in self.blocks.iter().enumerate() {
            if let Some(z) = self.lin_z.get(i) {
                h = (h + z.forward(feature)?)?;
            }
            let dx = fc1.forward(&fc0.forward(&h.relu()?)?.relu()?)?;
            h = (h + dx)?;
        }
        let out = self.lin_out.forward(&h.relu()?)?;
        Ok(Field {
            sigma: out.narrow(1, 0, 1)?.squeeze(1)?.relu()?,
            rgb: sigmoid(&out.narrow(1, 1, 3)?)?,
            semantic: out.narrow(1, 4, self.cfg.semantic)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn positional_encoding_by_hand() {
        let dev = Device::Cpu;
        let x = Tensor::new(&[[0.25f64, -0.5, 1.0]], &dev).unwrap();
        let e: Vec<f64> = positional_encoding(&x, 2, 1.5).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(e.len(), 3 + 12);
        let pi = std::f64::consts::PI;
        let want_sin1 = [(1.5 * pi * 0.25).sin(), (1.5 * pi * -0.5).sin(), (1.5 * pi).sin()];
        let want_cos2 = [(3.0 * pi * 0.25).cos(), (3.0 * pi * -0.5).cos(), (3.0 * pi).cos()];
        for a in 0..3 {
            assert!((e[3 + a] - want_sin1[a]).abs() < 1e-12);
            assert!((e[12 + a] - want_cos2[a]).abs() < 1e-12);
        }
        assert_eq!(&e[..3], &[0.25, -0.5, 1.0]);
    }

    /// d(sum of every output times fixed weights)/d(every weight, the feature and the point)
    /// against f64 central differences.
    #[test]
    fn nerf_head_gradients_are_right() {
        let dev = Device::Cpu;
        let map = candle_nn::VarMap::new();
        let vb = crate::model::init::seeded_builder(&map, 0, DType::F64, &dev);
        let cfg = NerfConfig { width: 6, blocks: 2, combine: 1, freqs: 2, freq_factor: 1.5, semantic: 2, samples: 4 };
        let head = NerfHead::new(cfg, 4, vb).unwrap();
        let r = |l: &str, s: (usize, usize)| crate::util::randn(l, 0.0, 0.7, s, DType::F64, &dev).unwrap();
        let x = candle_core::Var::from_tensor(&r("nerf:x", (5, 3))).unwrap();
        let dir = r("nerf:d", (5, 3));
        let feat = candle_core::Var::from_tensor(&r("nerf:f", (5, 4))).unwrap();
        let (ws, wc, wm) = (r("nerf:ws", (5, 1)).squeeze(1).unwrap(), r("nerf:wc", (5, 3)), r("nerf:wm", (5, 2)));
        let loss = |x: &Tensor, f: &Tensor| -> Tensor {
            let out = head.forward(x, &dir, f).unwrap();
            let a = (out.sigma * &ws).unwrap().sum_all().unwrap();
            let b = (out.rgb * &wc).unwrap().sum_all().unwrap();
            let c = (out.semantic * &wm).unwrap().sum_all().unwrap();
            ((a + b).unwrap() + c).unwrap()
        };
        let grads = loss(x.as_tensor(), feat.as_tensor()).backward().unwrap();
        let mut vars: Vec<(String, candle_core::Var)> =
            map.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        vars.push(("x".into(), x.clone()));
        vars.push(("feature".into(), feat.clone()));
        let h = 1e-6;
        for (name, var) in &vars {
            let g: Vec<f64> = grads.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let base: Vec<f64> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            let shape = var.as_tensor().shape().clone();
            for i in (0..base.len()).step_by((base.len() / 6).max(1)) {
                let at = |d: f64| {
                    let mut v = base.clone();
                    v[i] += d;
                    var.set(&Tensor::from_vec(v, shape.clone(), &dev).unwrap()).unwrap();
                    loss(x.as_tensor(), feat.as_tensor()).to_scalar::<f64>().unwrap()
                };
                let num = (at(h) - at(-h)) / (2.0 * h);
                var.set(&Tensor::from_vec(base.clone(), shape.clone(), &dev).unwrap()).unwrap();
                assert!((num - g[i]).abs() < 1e-6 * (1.0 + num.abs()), "{name}[{i}]: {} vs {num}", g[i]);
            }
        }
    }
}
