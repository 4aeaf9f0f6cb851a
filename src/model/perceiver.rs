//! PerAct's PerceiverIO (reference notes section 2), sized by `ModelConfig`: voxel grid (10
//! channels) + proprio -> patch tokens (patchify by reshape + matmul: there are no 3-D ops in
//! candle), language tokens projected and prepended, learned positions; latents with one
//! cross-attention and `depth` self-attention blocks (pre-norm, GEGLU); a decoder
//! cross-attention back to the tokens; translation Q = one logit per voxel (unpatchified to the
//! full grid and fused with the input features); rotation (3 x 72), gripper (2) and collision (2)
//! from pooled features. Loss: cross-entropy per head.
//!
//! Simplifications for the CPU: the input and patch layers are linear (PerAct's Conv3d k1 and
//! k5-s5 are exactly that on a voxel grid), the upsampling is a linear unpatchify instead of
//! Conv3d + trilinear, and the pooled head uses max pools of the fused features and the latents
//! instead of spatial soft-argmax features. SEP's skill latents and LoRA come next.

use super::layers::{Attention, FeedForward, LayerNorm};
use crate::config::ModelConfig;
use crate::voxel::{CHANNELS, ROTATION_BINS};
use candle_core::{Module, Result, Tensor, D};
use candle_nn::{Linear, VarBuilder};

const LRELU: f64 = 0.02;

fn lrelu(x: &Tensor) -> Result<Tensor> {
    candle_nn::ops::leaky_relu(x, LRELU)
}

/// A pre-norm attention block with its feed-forward.
#[derive(Debug, Clone)]
struct Block {
    norm_q: LayerNorm,
    norm_ctx: Option<LayerNorm>,
    attn: Attention,
    norm_ff: LayerNorm,
    ff: FeedForward,
}

impl Block {
    fn new(
        dim: usize,
        ctx_dim: Option<usize>,
        heads: usize,
        dim_head: usize,
        ff_mult: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let c = ctx_dim.unwrap_or(dim);
        Ok(Block {
            norm_q: LayerNorm::new(dim, vb.pp("norm_q"))?,
            norm_ctx: ctx_dim.map(|c| LayerNorm::new(c, vb.pp("norm_ctx"))).transpose()?,
            attn: Attention::new(dim, c, heads, dim_head, dim, vb.pp("attn"))?,
            norm_ff: LayerNorm::new(dim, vb.pp("norm_ff"))?,
            ff: FeedForward::new(dim, ff_mult, vb.pp("ff"))?,
        })
    }

    fn forward(&self, x: &Tensor, ctx: Option<&Tensor>) -> Result<Tensor> {
        let q = self.norm_q.forward(x)?;
        let a = match (ctx, &self.norm_ctx) {
            (Some(c), Some(n)) => self.attn.forward(&q, &n.forward(c)?)?,
            _ => self.attn.forward(&q, &q)?,
        };
        let x = (x + a)?;
        &x + self.ff.forward(&self.norm_ff.forward(&x)?)?
    }
}

/// The four heads' logits.
#[derive(Debug)]
pub struct QOutput {
    /// `[b, grid^3]`, C order over (x, y, z).
    pub translation: Tensor,
    /// `[b, 3, 72]`.
    pub rotation: Tensor,
    /// `[b, 2]` each.
    pub gripper: Tensor,
    pub collision: Tensor,
}

/// Discrete targets of a batch: flat voxel index, three rotation bins, gripper, collision.
pub struct QTargets {
    pub voxel: Tensor,
    pub rotation: Tensor,
    pub gripper: Tensor,
    pub collision: Tensor,
}

#[derive(Debug, Clone)]
pub struct PerceiverIO {
    cfg: ModelConfig,
    input: Linear,
    patch: Linear,
    proprio: Linear,
    lang: Linear,
    pos: Tensor,
    latents: Tensor,
    cross: Block,
    blocks: Vec<Block>,
    decoder_norm_q: LayerNorm,
    decoder_norm_ctx: LayerNorm,
    decoder: Attention,
    unpatch: Linear,
    fuse: Linear,
    trans_head: Linear,
    pooled_hidden: Linear,
    pooled_out: Linear,
}

impl PerceiverIO {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let (f, td, p) = (cfg.voxel_features, cfg.token_dim, cfg.patch);
        let seq = cfg.lang_len + cfg.tokens();
        let init = candle_nn::Init::Randn { mean: 0.0, stdev: 0.02 };
        let blocks = (0..cfg.depth)
            .map(|i| {
                Block::new(
                    cfg.latent_dim,
                    None,
                    cfg.self_heads,
                    cfg.dim_head,
                    cfg.ff_mult,
                    vb.pp(format!("self_attn{i}")),
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(PerceiverIO {
            cfg: cfg.clone(),
            input: candle_nn::linear(CHANNELS, f, vb.pp("input"))?,
            patch: candle_nn::linear(p * p * p * f, td / 2, vb.pp("patch"))?,
            proprio: candle_nn::linear(4, td / 2, vb.pp("proprio"))?,
            lang: candle_nn::linear(cfg.lang_dim, td, vb.pp("lang"))?,
            pos: vb.get_with_hints((1, seq, td), "pos", init)?,
            latents: vb.get_with_hints((cfg.latents, cfg.latent_dim), "latents", init)?,
            cross: Block::new(
                cfg.latent_dim,
                Some(td),
                cfg.cross_heads,
                cfg.dim_head,
                cfg.ff_mult,
                vb.pp("cross_attn"),
            )?,
            blocks,
            decoder_norm_q: LayerNorm::new(td, vb.pp("decoder.norm_q"))?,
            decoder_norm_ctx: LayerNorm::new(cfg.latent_dim, vb.pp("decoder.norm_ctx"))?,
            decoder: Attention::new(td, cfg.latent_dim, cfg.cross_heads, cfg.dim_head, td, vb.pp("decoder.attn"))?,
            unpatch: candle_nn::linear(td, p * p * p * f, vb.pp("unpatch"))?,
            fuse: candle_nn::linear(2 * f, f, vb.pp("fuse"))?,
            trans_head: candle_nn::linear(f, 1, vb.pp("trans_head"))?,
            pooled_hidden: candle_nn::linear(f + cfg.latent_dim, 64, vb.pp("pooled.hidden"))?,
            pooled_out: candle_nn::linear(64, 3 * ROTATION_BINS + 4, vb.pp("pooled.out"))?,
        })
    }

    /// `voxels [b, 10, n, n, n]`, `proprio [b, 4]`, `lang [b, lang_len, lang_dim]`.
    pub fn forward(&self, voxels: &Tensor, proprio: &Tensor, lang: &Tensor) -> Result<QOutput> {
        let c = &self.cfg;
        let (n, p, f) = (c.grid, c.patch, c.voxel_features);
        let (b, ch, nx, ny, nz) = voxels.dims5()?;
        if ch != CHANNELS || nx != n || ny != n || nz != n {
            candle_core::bail!("voxels: got [{b}, {ch}, {nx}, {ny}, {nz}], want [b, {CHANNELS}, {n}, {n}, {n}]");
        }
        let q = n / p;
        let t = c.tokens();
        // input layer per voxel: [b, n^3, f]
        let d0 = lrelu(&self.input.forward(&voxels.permute((0, 2, 3, 4, 1))?.reshape((b, n * n * n, CHANNELS))?)?)?;
        // patchify: [b, q, p, q, p, q, p, f] -> [b, q, q, q, p, p, p, f] -> [b, t, p^3 f]
        let patches = d0.reshape(vec![b, q, p, q, p, q, p, f])?.permute(vec![0, 1, 3, 5, 2, 4, 6, 7])?.reshape((
            b,
            t,
            p * p * p * f,
        ))?;
        let vox_tokens = lrelu(&self.patch.forward(&patches)?)?;
        let prop = lrelu(&self.proprio.forward(proprio)?)?.unsqueeze(1)?.broadcast_as((b, t, c.token_dim / 2))?;
        let tokens = Tensor::cat(&[&vox_tokens, &prop.contiguous()?], D::Minus1)?;
        let lang = self.lang.forward(lang)?;
        let seq = Tensor::cat(&[&lang, &tokens], 1)?.broadcast_add(&self.pos)?;
        // latents
        let mut x = self.latents.unsqueeze(0)?.broadcast_as((b, c.latents, c.latent_dim))?.contiguous()?;
        x = self.cross.forward(&x, Some(&seq))?;
        for blk in &self.blocks {
            x = blk.forward(&x, None)?;
        }
        // decoder back to the tokens (no residual), language outputs dropped
        let dec = self.decoder.forward(&self.decoder_norm_q.forward(&seq)?, &self.decoder_norm_ctx.forward(&x)?)?;
        let dec = dec.narrow(1, c.lang_len, t)?;
        // unpatchify to the grid and fuse with the input features
        let up = self
            .unpatch
            .forward(&dec)?
            .reshape(vec![b, q, q, q, p, p, p, f])?
            .permute(vec![0, 1, 4, 2, 5, 3, 6, 7])?
            .reshape((b, n * n * n, f))?;
        let u = lrelu(&self.fuse.forward(&Tensor::cat(&[&d0, &up], D::Minus1)?)?)?;
        let translation = self.trans_head.forward(&u)?.squeeze(D::Minus1)?;
        // pooled features: max over voxels and over latents
        let pooled = Tensor::cat(&[&u.max(1)?, &x.max(1)?], D::Minus1)?;
        let out = self.pooled_out.forward(&lrelu(&self.pooled_hidden.forward(&pooled)?)?)?;
        let r = 3 * ROTATION_BINS;
        Ok(QOutput {
            translation,
            rotation: out.narrow(1, 0, r)?.reshape((b, 3, ROTATION_BINS))?,
            gripper: out.narrow(1, r, 2)?,
            collision: out.narrow(1, r + 2, 2)?,
        })
    }
}

/// PerAct's loss: cross-entropy of each head, summed, each averaged over the batch.
pub fn q_loss(out: &QOutput, t: &QTargets) -> Result<Tensor> {
    let ce = candle_nn::loss::cross_entropy;
    let mut loss = ce(&out.translation, &t.voxel)?;
    for axis in 0..3 {
        let logits = out.rotation.narrow(1, axis, 1)?.squeeze(1)?.contiguous()?;
        let target = t.rotation.narrow(1, axis, 1)?.squeeze(1)?.contiguous()?;
        loss = (loss + ce(&logits, &target)?)?;
    }
    loss = (loss + ce(&out.gripper.contiguous()?, &t.gripper)?)?;
    loss + ce(&out.collision.contiguous()?, &t.collision)?
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::{Lamb, LambConfig};
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    fn batch(cfg: &ModelConfig, b: usize, dev: &Device) -> (Tensor, Tensor, Tensor, QTargets) {
        let n = cfg.grid;
        let vox = Tensor::randn(0.0f32, 1.0, (b, CHANNELS, n, n, n), dev).unwrap();
        let prop = Tensor::randn(0.0f32, 1.0, (b, 4), dev).unwrap();
        let lang = Tensor::randn(0.0f32, 1.0, (b, cfg.lang_len, cfg.lang_dim), dev).unwrap();
        let t = QTargets {
            voxel: Tensor::new(&[5u32, 4000][..b], dev).unwrap(),
            rotation: Tensor::new(&[[0u32, 36, 71], [10, 20, 30]], dev).unwrap().narrow(0, 0, b).unwrap(),
            gripper: Tensor::new(&[1u32, 0][..b], dev).unwrap(),
            collision: Tensor::new(&[0u32, 1][..b], dev).unwrap(),
        };
        (vox, prop, lang, t)
    }

    #[test]
    fn tiny_model_has_the_heads_shapes() {
        let dev = Device::Cpu;
        let cfg = ModelConfig::tiny();
        let map = VarMap::new();
        let m = PerceiverIO::new(&cfg, VarBuilder::from_varmap(&map, DType::F32, &dev)).unwrap();
        let (v, p, l, _) = batch(&cfg, 2, &dev);
        let out = m.forward(&v, &p, &l).unwrap();
        assert_eq!(out.translation.dims(), &[2, 16 * 16 * 16]);
        assert_eq!(out.rotation.dims(), &[2, 3, 72]);
        assert_eq!(out.gripper.dims(), &[2, 2]);
        assert_eq!(out.collision.dims(), &[2, 2]);
        let bad = Tensor::zeros((2, 10, 8, 8, 8), DType::F32, &dev).unwrap();
        let err = m.forward(&bad, &p, &l).unwrap_err().to_string();
        assert!(err.contains("want [b, 10, 16, 16, 16]"), "{err}");
    }

    #[test]
    fn unpatchify_inverts_patchify() {
        // the two permutations must be inverse: a grid of distinct values survives both
        let dev = Device::Cpu;
        let (b, q, p, f) = (1usize, 2usize, 3usize, 2usize);
        let n = q * p;
        let x = Tensor::arange(0f32, (b * n * n * n * f) as f32, &dev).unwrap().reshape((b, n * n * n, f)).unwrap();
        let patches = x.reshape(vec![b, q, p, q, p, q, p, f]).unwrap().permute(vec![0, 1, 3, 5, 2, 4, 6, 7]).unwrap();
        let back = patches.permute(vec![0, 1, 4, 2, 5, 3, 6, 7]).unwrap().reshape((b, n * n * n, f)).unwrap();
        let a: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        let c: Vec<f32> = back.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(a, c);
        // and a patch holds a p^3 block: voxel (0,0,0) and (1,1,1) share patch 0
        let flat = patches.reshape((b, q * q * q, p * p * p * f)).unwrap();
        let first: Vec<f32> = flat.narrow(1, 0, 1).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let v111 = ((n + 1) * n + 1) * f; // voxel (1,1,1), feature 0
        assert!(first.contains(&(v111 as f32)));
    }

    #[test]
    fn lamb_steps_lower_the_loss_on_a_fixed_batch() {
        let dev = Device::Cpu;
        let cfg = ModelConfig::tiny();
        let map = VarMap::new();
        let m = PerceiverIO::new(&cfg, VarBuilder::from_varmap(&map, DType::F32, &dev)).unwrap();
        let (v, p, l, t) = batch(&cfg, 2, &dev);
        let mut opt = Lamb::new(&map, LambConfig { lr: 5e-3, ..LambConfig::default() }, &|_| true).unwrap();
        let first = q_loss(&m.forward(&v, &p, &l).unwrap(), &t).unwrap().to_scalar::<f32>().unwrap();
        for _ in 0..30 {
            let loss = q_loss(&m.forward(&v, &p, &l).unwrap(), &t).unwrap();
            opt.backward_step(&loss).unwrap();
        }
        let last = q_loss(&m.forward(&v, &p, &l).unwrap(), &t).unwrap().to_scalar::<f32>().unwrap();
        assert!(first.is_finite() && last.is_finite());
        assert!(last < first * 0.5, "loss {first} -> {last}");
    }

    #[test]
    fn tiny_weight_names_are_pinned() {
        let dev = Device::Cpu;
        let cfg = ModelConfig::tiny();
        let map = VarMap::new();
        PerceiverIO::new(&cfg, VarBuilder::from_varmap(&map, DType::F32, &dev)).unwrap();
        let mut names: Vec<String> = map.data().lock().unwrap().keys().cloned().collect();
        names.sort();
        let block = |p: &str, ctx: bool| {
            let mut v = vec![
                format!("{p}.attn.to_k.weight"),
                format!("{p}.attn.to_out.bias"),
                format!("{p}.attn.to_out.weight"),
                format!("{p}.attn.to_q.weight"),
                format!("{p}.attn.to_v.weight"),
                format!("{p}.ff.down.bias"),
                format!("{p}.ff.down.weight"),
                format!("{p}.ff.up.bias"),
                format!("{p}.ff.up.weight"),
            ];
            if ctx {
                v.extend([format!("{p}.norm_ctx.bias"), format!("{p}.norm_ctx.weight")]);
            }
            v.extend([
                format!("{p}.norm_ff.bias"),
                format!("{p}.norm_ff.weight"),
                format!("{p}.norm_q.bias"),
                format!("{p}.norm_q.weight"),
            ]);
            v
        };
        let mut want: Vec<String> = block("cross_attn", true);
        want.extend(
            [
                "decoder.attn.to_k.weight",
                "decoder.attn.to_out.bias",
                "decoder.attn.to_out.weight",
                "decoder.attn.to_q.weight",
                "decoder.attn.to_v.weight",
                "decoder.norm_ctx.bias",
                "decoder.norm_ctx.weight",
                "decoder.norm_q.bias",
                "decoder.norm_q.weight",
                "fuse.bias",
                "fuse.weight",
                "input.bias",
                "input.weight",
                "lang.bias",
                "lang.weight",
                "latents",
                "patch.bias",
                "patch.weight",
                "pooled.hidden.bias",
                "pooled.hidden.weight",
                "pooled.out.bias",
                "pooled.out.weight",
                "pos",
                "proprio.bias",
                "proprio.weight",
            ]
            .map(String::from),
        );
        want.extend(block("self_attn0", false));
        want.extend(["trans_head.bias", "trans_head.weight", "unpatch.bias", "unpatch.weight"].map(String::from));
        want.sort();
        assert_eq!(names, want);
    }
}
