//! PerAct's PerceiverIO (reference notes section 2), sized by `ModelConfig`: voxel grid (10
//! channels) + proprio -> patch tokens (patchify by reshape + matmul: there are no 3-D ops in
//! candle), language tokens projected and prepended, learned positions; latents with one
//! cross-attention and `depth` self-attention blocks (pre-norm, GEGLU); a decoder
//! cross-attention back to the tokens; translation Q = one logit per voxel (unpatchified to the
//! full grid); rotation (3 x 72), gripper (2) and collision (2) from pooled features. Loss:
//! cross-entropy per head.
//!
//! Simplifications for the CPU, where every full-resolution layer costs more than the whole
//! latent trunk (measured: per-voxel input, fusion and head layers at 32^3 made a step 10x
//! slower): the patch embedding is one linear layer on the raw 10-channel voxels of a patch
//! (PerAct: Conv3d k1 to 64 channels, then Conv3d k5 s5), the translation head is a linear map
//! from each decoded token (with a skip from its patch token) to its `p^3` voxel logits
//! (PerAct: Conv3d upsampling, trilinear, fusion with the full-resolution features, Conv3d k1),
//! plus, with `voxel_skip = k`, a per-voxel term: `k` features of each voxel's own channels
//! (linear + leaky ReLU, PerAct's `d0`) weighed by a gate from its token's decoded features,
//! and the pooled head uses max pools over those token features and the latents instead of
//! spatial soft-argmax features.
//!
//! With SEP (`PerceiverIO::new(.., sep = true, ..)`), the shared latents give way to `bank_slots`
//! skill-specific latent arrays `sep.latents.{h}` and every attention block (encoder cross,
//! self, decoder) gets skill-specific LoRA `sep.lora.<block>.<proj>.{h}.{a,b}` (see `sep.rs`); each
//! sample of a batch picks its slot by its skill code. As in PerAct, the latents are the queries of
//! the encoder cross-attention (the paper's Eq. 13 writes the inputs as queries; its shapes are
//! those of the decoder). Parameter groups for freezing: [`Group`].

use super::layers::{linear, Linear};
use super::layers::{Attention, FeedForward, LayerNorm};
use super::sep::Codes;
use crate::config::ModelConfig;
use crate::voxel::{CHANNELS, ROTATION_BINS};
use candle_core::{Module, Result, Tensor, D};
use candle_nn::VarBuilder;

const LRELU: f64 = 0.02;

fn lrelu(x: &Tensor) -> Result<Tensor> {
    crate::kernels::leaky_relu(x, LRELU)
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

    fn with_lora(mut self, slots: usize, rank: usize, vb: VarBuilder) -> Result<Self> {
        self.attn = self.attn.with_lora(slots, rank, vb)?;
        Ok(self)
    }

    fn forward(&self, x: &Tensor, ctx: Option<&Tensor>, codes: Option<&Codes>) -> Result<Tensor> {
        let q = self.norm_q.forward(x)?;
        let a = match (ctx, &self.norm_ctx) {
            (Some(c), Some(n)) => self.attn.forward_coded(&q, &n.forward(c)?, codes)?,
            _ => self.attn.forward_coded(&q, &q, codes)?,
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
enum Latents {
    Shared(Tensor),
    Skill(Vec<Tensor>),
}

/// Which part of the model a variable belongs to (for freezing in continual stages).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Group {
    /// The latent trunk: encoder cross-attention, self-attention blocks, decoder attention (their
    /// projections, feed-forwards and norms) and PerAct's shared latents.
    Trunk,
    /// Patch, proprio and language layers, positions and the heads.
    Io,
    /// SEP slot `h`: its latents and its LoRA on every attention block.
    Slot(usize),
}

impl Group {
    pub fn of(name: &str) -> Group {
        if let Some(rest) = name.strip_prefix("sep.") {
            // sep.latents.{h} | sep.lora.<block...>.<proj>.{h}.{a|b}
            let parts: Vec<&str> = rest.split('.').collect();
            let h = if parts[0] == "latents" { parts.get(1) } else { parts.iter().rev().nth(1) };
            if let Some(h) = h.and_then(|h| h.parse().ok()) {
                return Group::Slot(h);
            }
        }
        let trunk = name == "latents"
            || name.starts_with("cross_attn.")
            || name.starts_with("self_attn")
            || name.starts_with("decoder.");
        if trunk {
            Group::Trunk
        } else {
            Group::Io
        }
    }
}

/// Fourier bands per axis of [`fourier_positions`] at most: frequencies pi, 2 pi, 4 pi, 8 pi over the grid.
pub const FOURIER_BANDS: usize = 4;

/// The channel-first grid `[b, f, n, n, n]` in patches of `p^3` voxels, channels last:
/// `[b, q, q, q, p, p, p, f]` with `q = n / p` (the token order of the perceiver). For data (the
/// observed voxels, which need no gradient) a direct loop that walks the grid in order, reading
/// the channels' rows side by side and writing each voxel's channels together; candle's 8-D
/// strided copy was 4-5% of a training step at 64^3. A tracked input (the
/// gradient checks) takes the reshape-permute composition, which has a backward.
pub fn patchify(voxels: &Tensor, p: usize) -> Result<Tensor> {
    let (b, f, n, _, _) = voxels.dims5()?;
    let q = n / p;
    if voxels.track_op() || voxels.dtype() != candle_core::DType::F32 {
        return voxels
            .reshape(vec![b, f, q, p, q, p, q, p])?
            .permute(vec![0, 2, 4, 6, 3, 5, 7, 1])?
            .contiguous()?
            .reshape(vec![b, q, q, q, p, p, p, f]);
    }
    // read in place (a contiguous grid is every observed batch; anything else is copied first)
    let voxels = voxels.contiguous()?;
    let (storage, layout) = voxels.storage_and_layout();
    let src: &[f32] = crate::kernels::slice(crate::kernels::cpu(&storage, "patchify")?, layout)?;
    let n3 = n * n * n;
    if src.len() != b * f * n3 {
        candle_core::bail!("patchify: {} voxel values for [{b}, {f}, {n}, {n}, {n}]", src.len());
    }
    // every element written: the loop visits each voxel of each sample once and writes its f channels
    let mut dst = crate::kernels::filled_by_kernel::<f32>(src.len());
    for bi in 0..b {
        let s = &src[bi * f * n3..(bi + 1) * f * n3];
        let d = &mut dst[bi * f * n3..(bi + 1) * f * n3];
        for x in 0..n {
            let (qx, px) = (x / p, x % p);
            for y in 0..n {
                let (qy, py) = (y / p, y % p);
                let from = (x * n + y) * n;
                if f == CHANNELS {
                    // the channels' rows of this (x, y) line, each n long: no bounds check per value
                    let line: [&[f32]; CHANNELS] = std::array::from_fn(|c| &s[c * n3 + from..][..n]);
                    for z in 0..n {
                        let (qz, pz) = (z / p, z % p);
                        let at = ((((qx * q + qy) * q + qz) * p + px) * p + py) * p + pz;
                        let o: &mut [f32; CHANNELS] =
                            (&mut d[at * CHANNELS..][..CHANNELS]).try_into().expect("CHANNELS values");
                        for c in 0..CHANNELS {
                            o[c] = line[c][z];
                        }
                    }
                    continue;
                }
                for z in 0..n {
                    let (qz, pz) = (z / p, z % p);
                    let at = ((((qx * q + qy) * q + qz) * p + px) * p + py) * p + pz;
                    for (c, o) in d[at * f..(at + 1) * f].iter_mut().enumerate() {
                        *o = s[c * n3 + from + z];
                    }
                }
            }
        }
    }
    Tensor::from_vec(dst, vec![b, q, q, q, p, p, p, f], voxels.device())
}

/// Bands per axis for a config: at most [`FOURIER_BANDS`], as many as fit in the token (6 channels
/// a band), and none finer than one half-cycle per token (`2^k <= q`).
pub fn fourier_bands(cfg: &ModelConfig) -> usize {
    let q = (cfg.grid / cfg.patch).max(1);
    let finest = (usize::BITS - 1 - q.leading_zeros()) as usize + 1; // floor(log2 q) + 1
    FOURIER_BANDS.min(cfg.token_dim / 6).min(finest)
}

/// `[1, lang_len + tokens, token_dim]`: zero on the language positions; on voxel token
/// `(ix, iy, iz)` (the patchify order), `sin` and `cos` of `2^k pi u` for each axis's centre
/// `u = (i + 0.5) / q` and `k <` [`fourier_bands`], in the first `6 * bands` channels.
///
/// Difference from PerAct, whose positions are learned only: with 10-40x fewer iterations a
/// learned embedding initialised at N(0, 0.02) tells the decoder almost nothing about where a
/// token is, and the translation head must find targets in free space (above a handle, over a
/// rack) by position. The learned embedding is kept and adds to these.
pub fn fourier_positions(cfg: &ModelConfig, dev: &candle_core::Device) -> Result<Tensor> {
    let td = cfg.token_dim;
    let q = cfg.grid / cfg.patch;
    let seq = cfg.lang_len + cfg.tokens();
    let mut v = vec![0f32; seq * td];
    let nb = fourier_bands(cfg);
    for ix in 0..q {
        for iy in 0..q {
            for iz in 0..q {
                let t = (ix * q + iy) * q + iz;
                let row = &mut v[(cfg.lang_len + t) * td..][..td];
                for (a, i) in [ix, iy, iz].into_iter().enumerate() {
                    let u = (i as f32 + 0.5) / q as f32;
                    for k in 0..nb {
                        let w = std::f32::consts::PI * (1u32 << k) as f32 * u;
                        let c = (a * nb + k) * 2;
                        row[c] = w.sin();
                        row[c + 1] = w.cos();
                    }
                }
            }
        }
    }
    Tensor::from_vec(v, (1, seq, td), dev)
}

/// The 3x3x3 neighbours of every token of a `q^3` token grid (patchify order), 27 per token in
/// (dx, dy, dz) order from -1 to 1, as row indices into the `q^3` token rows followed by one zero
/// row (index `q^3`) that stands for every neighbour outside the grid.
pub fn neighbour_index(q: usize, dev: &candle_core::Device) -> Result<Tensor> {
    let t = q * q * q;
    let mut v = Vec::with_capacity(t * 27);
    for ix in 0..q as i64 {
        for iy in 0..q as i64 {
            for iz in 0..q as i64 {
                for dx in -1..=1 {
                    for dy in -1..=1 {
                        for dz in -1..=1 {
                            let (x, y, z) = (ix + dx, iy + dy, iz + dz);
                            let inside = [x, y, z].iter().all(|&a| (0..q as i64).contains(&a));
                            let qi = q as i64;
                            v.push(if inside { ((x * qi + y) * qi + z) as u32 } else { t as u32 });
                        }
                    }
                }
            }
        }
    }
    Tensor::from_vec(v, t * 27, dev)
}

#[derive(Debug, Clone)]
pub struct PerceiverIO {
    cfg: ModelConfig,
    patch: Linear,
    proprio: Linear,
    lang: Linear,
    pos: Tensor,
    /// Fixed 3-D Fourier features of each voxel token's place in the grid (zero on the language
    /// positions, and everywhere without `fourier_positions`), added to the learned positions:
    /// not a parameter.
    pos_fixed: Tensor,
    /// PerAct's shared latents, or SEP's skill latents (one per slot).
    latents: Latents,
    cross: Block,
    blocks: Vec<Block>,
    decoder_norm_q: LayerNorm,
    decoder_norm_ctx: LayerNorm,
    decoder: Attention,
    trans: Linear,
    /// PerAct's `d0` skip (`voxel_skip` channels): each voxel's own features, weighed into its
    /// translation logit by a gate from its token's decoded features.
    skip: Option<(Linear, Linear)>,
    /// `voxel_conv`: the sparse convolution's `[w | b]` (`model::vconv`), whose features join each
    /// voxel's channels at the skip's input.
    vconv: Option<Linear>,
    /// `token_conv`: the reduction, the mixing layer over the 27 neighbours, and the gather
    /// index into the zero-padded token rows (`[t * 27]`, `t` = the zero row).
    conv: Option<(Linear, Linear, Tensor)>,
    pooled_norm: LayerNorm,
    pooled_hidden: Linear,
    pooled_out: Linear,
    /// Coarse-to-fine: the learned vector added to every input position on the second pass.
    level: Option<Tensor>,
}

impl PerceiverIO {
    /// The model of `cfg`, with SEP's skill latents and LoRA when `sep`.
    pub fn new(cfg: &ModelConfig, sep: bool, vb: VarBuilder) -> Result<Self> {
        let (td, p) = (cfg.token_dim, cfg.patch);
        let seq = cfg.lang_len + cfg.tokens();
        let init = candle_nn::Init::Randn { mean: 0.0, stdev: 0.02 };
        let (slots, rank) = (cfg.bank_slots, cfg.lora_rank);
        let lora_vb = vb.pp("sep.lora");
        let lora = |b: Block, name: &str| if sep { b.with_lora(slots, rank, lora_vb.pp(name)) } else { Ok(b) };
        let blocks = (0..cfg.depth)
            .map(|i| {
                let b = Block::new(
                    cfg.latent_dim,
                    None,
                    cfg.self_heads,
                    cfg.dim_head,
                    cfg.ff_mult,
                    vb.pp(format!("self_attn{i}")),
                )?;
                lora(b, &format!("self_attn{i}"))
            })
            .collect::<Result<Vec<_>>>()?;
        let latents = if sep {
            let shape = (cfg.latents, cfg.latent_dim);
            Latents::Skill(
                (0..slots)
                    .map(|h| vb.pp("sep.latents").get_with_hints(shape, &h.to_string(), init))
                    .collect::<Result<Vec<_>>>()?,
            )
        } else {
            Latents::Shared(vb.get_with_hints((cfg.latents, cfg.latent_dim), "latents", init)?)
        };
        let mut decoder = Attention::new(td, cfg.latent_dim, cfg.cross_heads, cfg.dim_head, td, vb.pp("decoder.attn"))?;
        if sep {
            decoder = decoder.with_lora(slots, rank, lora_vb.pp("decoder"))?;
        }
        let cross =
            Block::new(cfg.latent_dim, Some(td), cfg.cross_heads, cfg.dim_head, cfg.ff_mult, vb.pp("cross_attn"))?;
        // max pools over the token features and the latents, and with `local_head` the target token's features
        let pooled_dim = td
            + td / 2
            + cfg.latent_dim
            + if cfg.local_head { td + td / 2 } else { 0 }
            + cfg.local_window.pow(3) * cfg.voxel_conv;
        Ok(PerceiverIO {
            cfg: cfg.clone(),
            patch: linear(p * p * p * CHANNELS, td / 2, vb.pp("patch"))?,
            proprio: linear(4, td / 2, vb.pp("proprio"))?,
            lang: linear(cfg.lang_dim, td, vb.pp("lang"))?,
            pos: vb.get_with_hints((1, seq, td), "pos", init)?,
            pos_fixed: if cfg.fourier_positions {
                fourier_positions(cfg, vb.device())?.to_dtype(vb.dtype())?
            } else {
                Tensor::zeros((1, seq, td), vb.dtype(), vb.device())?
            },
            latents,
            cross: lora(cross, "cross_attn")?,
            blocks,
            decoder_norm_q: LayerNorm::new(td, vb.pp("decoder.norm_q"))?,
            decoder_norm_ctx: LayerNorm::new(cfg.latent_dim, vb.pp("decoder.norm_ctx"))?,
            decoder,
            trans: linear(td + td / 2, (p * cfg.trans_up).pow(3), vb.pp("trans"))?,
            skip: match cfg.voxel_skip {
                0 => None,
                k => Some((
                    linear(CHANNELS + cfg.voxel_conv, k, vb.pp("skip.voxel"))?,
                    linear(td + td / 2, k, vb.pp("skip.gate"))?,
                )),
            },
            vconv: match cfg.voxel_conv {
                0 => None,
                m => Some(linear(super::vconv::conv_inputs(cfg.voxel_conv_size), m, vb.pp("skip.conv"))?),
            },
            conv: match cfg.token_conv {
                0 => None,
                k => Some((
                    linear(td + td / 2, k, vb.pp("conv.reduce"))?,
                    linear(27 * k, td + td / 2, vb.pp("conv.mix"))?,
                    neighbour_index(cfg.grid / p, vb.device())?,
                )),
            },
            pooled_norm: LayerNorm::new(pooled_dim, vb.pp("pooled.norm"))?,
            pooled_hidden: linear(pooled_dim, 64, vb.pp("pooled.hidden"))?,
            pooled_out: linear(64, 3 * ROTATION_BINS + 4, vb.pp("pooled.out"))?,
            level: if cfg.levels() > 1 { Some(vb.get_with_hints(td, "c2f.level", init)?) } else { None },
        })
    }

    pub fn has_sep(&self) -> bool {
        matches!(self.latents, Latents::Skill(_))
    }

    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// `voxels [b, 10, n, n, n]`, `proprio [b, 4]`, `lang [b, lang_len, lang_dim]`; `codes` are
    /// the samples' skill codes, required with SEP and ignored without. With `local_head`, the
    /// pooled heads read the token of each sample's translation argmax (inference).
    pub fn forward(&self, voxels: &Tensor, proprio: &Tensor, lang: &Tensor, codes: Option<&Codes>) -> Result<QOutput> {
        self.forward_at(voxels, proprio, lang, codes, None)
    }

    /// [`Self::forward`] with the voxel (`[b]`, flat C-order index into the grid, as
    /// [`QTargets::voxel`]) whose token the pooled heads read under `local_head`: training passes
    /// the demonstrated target, as RVT does; `None` takes the translation argmax. Without
    /// `local_head`, `at` is ignored.
    pub fn forward_at(
        &self,
        voxels: &Tensor,
        proprio: &Tensor,
        lang: &Tensor,
        codes: Option<&Codes>,
        at: Option<&Tensor>,
    ) -> Result<QOutput> {
        self.forward_level(voxels, proprio, lang, codes, at, 0)
    }

    /// [`Self::forward_at`] on pass `level` of coarse-to-fine: 0 reads the workspace grid, 1 a
    /// crop (`ModelConfig::c2f_extent`), with the level vector added to the input sequence.
    pub fn forward_level(
        &self,
        voxels: &Tensor,
        proprio: &Tensor,
        lang: &Tensor,
        codes: Option<&Codes>,
        at: Option<&Tensor>,
        level: usize,
    ) -> Result<QOutput> {
        let c = &self.cfg;
        if level >= c.levels() {
            candle_core::bail!("pass {level} of a model with {} pass(es)", c.levels());
        }
        let (n, p) = (c.grid, c.patch);
        let f = CHANNELS;
        let (b, ch, nx, ny, nz) = voxels.dims5()?;
        if ch != CHANNELS || nx != n || ny != n || nz != n {
            candle_core::bail!("voxels: got [{b}, {ch}, {nx}, {ny}, {nz}], want [b, {CHANNELS}, {n}, {n}, {n}]");
        }
        let q = n / p;
        let t = c.tokens();
        // patchify the channel-first grid: [b, f, q, p, q, p, q, p] -> [b, q, q, q, p, p, p, f] -> [b, t, p^3 f]
        let patches = patchify(voxels, p)?.reshape((b, t, p * p * p * f))?;
        let vox_tokens = lrelu(&self.patch.forward(&patches)?)?;
        let prop = lrelu(&self.proprio.forward(proprio)?)?.unsqueeze(1)?.broadcast_as((b, t, c.token_dim / 2))?;
        let tokens = Tensor::cat(&[&vox_tokens, &prop.contiguous()?], D::Minus1)?;
        let lang = self.lang.forward(lang)?;
        let seq = Tensor::cat(&[&lang, &tokens], 1)?;
        let (_, sl, sd) = seq.dims3()?;
        // the positions as a bias over the flattened sequence: its gradient is one column sum
        let pos = (&self.pos + &self.pos_fixed)?.reshape(sl * sd)?;
        let mut seq = crate::kernels::add_bias(&seq.reshape((b, sl * sd))?, &pos)?.reshape((b, sl, sd))?;
        if level == 1 {
            let l =
                self.level.as_ref().ok_or_else(|| candle_core::Error::Msg("a second pass without c2f.level".into()))?;
            seq = seq.broadcast_add(l)?;
        }
        // latents
        let (mut x, codes) = match (&self.latents, codes) {
            (Latents::Shared(l), _) => {
                (l.unsqueeze(0)?.broadcast_as((b, c.latents, c.latent_dim))?.contiguous()?, None)
            }
            (Latents::Skill(per), Some(codes)) => {
                if codes.index.dim(0)? != b {
                    candle_core::bail!("{} skill codes for a batch of {b}", codes.index.dim(0)?);
                }
                (codes.gather(per)?, Some(codes))
            }
            (Latents::Skill(_), None) => candle_core::bail!("a model with SEP needs the samples' skill codes"),
        };
        x = self.cross.forward(&x, Some(&seq), codes)?;
        for blk in &self.blocks {
            x = blk.forward(&x, None, codes)?;
        }
        // decoder back to the voxel tokens (no residual); PerAct decodes the language positions too
        // and drops them, which changes nothing else, so they are not decoded here
        let dec = self.decoder.forward_coded(
            &self.decoder_norm_q.forward(&seq.narrow(1, c.lang_len, t)?)?,
            &self.decoder_norm_ctx.forward(&x)?,
            codes,
        )?;
        // translation: each token's p^3 voxel logits from its decoded features and its patch token,
        // unpatchified to the grid: [b, q, q, q, p, p, p] -> [b, q, p, q, p, q, p]
        let mut u = Tensor::cat(&[&dec, &vox_tokens], D::Minus1)?;
        if let Some((reduce, mix, idx)) = &self.conv {
            // 3x3x3 over the token grid: gather the 27 neighbours' reduced features (zero row at t)
            let r = lrelu(&reduce.forward(&u)?)?;
            let k = c.token_conv;
            let padded = Tensor::cat(&[&r, &Tensor::zeros((b, 1, k), r.dtype(), r.device())?], 1)?;
            let nb = padded.index_select(idx, 1)?.reshape((b, t, 27 * k))?;
            u = (&u + lrelu(&mix.forward(&nb)?)?)?;
        }
        let mut logits = self.trans.forward(&u)?;
        // `voxel_conv`: each voxel's features from its neighbourhood, [b t, p^3, m] in patch order
        let vfeat = match &self.vconv {
            Some(conv) => {
                Some(lrelu(&super::vconv::voxel_conv(voxels, &with_bias(conv, "skip.conv")?, p, c.voxel_conv_size)?)?)
            }
            None => None,
        };
        if let Some((voxel, gate)) = &self.skip {
            // sum_j gate(u)[j] * lrelu(d0_j(voxel)), fused (`kernels::voxel_skip`)
            let wb = with_bias(voxel, "skip.voxel")?;
            let g = gate.forward(&u)?.reshape((b * t, c.voxel_skip))?;
            let mut x = patches.reshape((b * t, p * p * p, f))?;
            if let Some(h) = &vfeat {
                // each voxel's neighbourhood features join its own channels
                x = Tensor::cat(&[&x, h], 2)?;
            }
            // the voxels' own channels are data: the backward's dx covers the convolution's features
            let s = crate::kernels::voxel_skip_dx_from(&x, &wb, &g, LRELU, CHANNELS)?;
            let s = match c.trans_up {
                1 => s.reshape((b, t, p * p * p))?,
                // each voxel's term on its up^3 cells: (p, up) per axis merges into the token's p * up
                up => s
                    .reshape(vec![b, t, p, 1, p, 1, p, 1])?
                    .broadcast_as(vec![b, t, p, up, p, up, p, up])?
                    .contiguous()?
                    .reshape((b, t, (p * up).pow(3)))?,
            };
            logits = (logits + s)?;
        }
        // on the action grid: with trans_up, each token has (p * up)^3 cells of an (n * up)^3 grid
        let (n, p) = (c.action_grid(), p * c.trans_up);
        let translation =
            logits.reshape(vec![b, q, q, q, p, p, p])?.permute(vec![0, 1, 4, 2, 5, 3, 6])?.reshape((b, n * n * n))?;
        // pooled features: max over tokens and over latents (and the target token's features)
        let mut feats = vec![u.max(1)?, x.max(1)?];
        if c.local_head {
            let flat = match at {
                Some(v) => v.to_vec1::<u32>()?,
                None => translation.argmax(D::Minus1)?.to_vec1::<u32>()?,
            };
            if flat.len() != b {
                candle_core::bail!("{} target voxels for a batch of {b}", flat.len());
            }
            let rows = flat
                .iter()
                .enumerate()
                .map(|(i, &v)| {
                    let v = v as usize;
                    let (vx, vy, vz) = (v / (n * n), v / n % n, v % n);
                    if vx >= n {
                        candle_core::bail!("target voxel {v} outside a {n}^3 grid");
                    }
                    Ok((i * t + ((vx / p) * q + vy / p) * q + vz / p) as u32)
                })
                .collect::<Result<Vec<u32>>>()?;
            let idx = Tensor::from_vec(rows, b, u.device())?;
            feats.push(u.reshape((b * t, u.dim(2)?))?.index_select(&idx, 0)?);
            if let Some(h) = vfeat.as_ref().filter(|_| c.local_window > 0) {
                feats.push(window(h, &flat, n, c.patch, c.local_window)?);
            }
        }
        let pooled = self.pooled_norm.forward(&Tensor::cat(&feats, D::Minus1)?)?;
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

/// A linear layer's `[w | b]` (`[out, in + 1]`), as the fused voxel kernels take it.
fn with_bias(l: &Linear, name: &str) -> Result<Tensor> {
    let b = l.bias().ok_or_else(|| candle_core::Error::Msg(format!("{name} has no bias")))?;
    Tensor::cat(&[l.weight(), &b.unsqueeze(1)?], 1)
}

/// `local_window`: the features (`h [b t, p^3, m]`, patch order) of the `w^3` voxels centred on
/// each sample's voxel `at` (flat C-order index into the `n^3` grid), `[b, w^3 m]` in C order
/// over the offsets, zero outside the grid.
fn window(h: &Tensor, at: &[u32], n: usize, p: usize, w: usize) -> Result<Tensor> {
    let m = h.dim(2)?;
    let b = at.len();
    let n3 = n * n * n;
    let r = (w / 2) as isize;
    let mut rows = Vec::with_capacity(b * w.pow(3));
    for (i, &v) in at.iter().enumerate() {
        let v = v as usize;
        let (x, y, z) = ((v / (n * n)) as isize, (v / n % n) as isize, (v % n) as isize);
        for dx in -r..=r {
            for dy in -r..=r {
                for dz in -r..=r {
                    let (a, bb, c) = (x + dx, y + dy, z + dz);
                    let inside = [a, bb, c].iter().all(|k| (0..n as isize).contains(k));
                    rows.push(if inside {
                        (i * n3 + super::vconv::patch_row(n, p, (a as usize, bb as usize, c as usize))) as u32
                    } else {
                        (b * n3) as u32
                    });
                }
            }
        }
    }
    let flat = h.reshape((b * n3, m))?;
    let padded = Tensor::cat(&[&flat, &Tensor::zeros((1, m), h.dtype(), h.device())?], 0)?;
    let idx = Tensor::from_vec(rows, b * w.pow(3), h.device())?;
    padded.index_select(&idx, 0)?.reshape((b, w.pow(3) * m))
}

/// The Gaussian target of one demonstrated cell `v` on an `n^3` grid: `(cell, weight)` for the
/// cells within `2 sigma` of it (a ball, cut at the grid's faces), weights
/// `exp(-d^2 / (2 sigma^2))` normalised to sum to one.
pub fn gaussian_target(v: usize, n: usize, sigma: f64) -> Vec<(usize, f64)> {
    let r = (2.0 * sigma).floor() as i64;
    let (x, y, z) = ((v / (n * n)) as i64, (v / n % n) as i64, (v % n) as i64);
    let mut cells = Vec::new();
    for dx in -r..=r {
        for dy in -r..=r {
            for dz in -r..=r {
                let d2 = (dx * dx + dy * dy + dz * dz) as f64;
                let (a, b, c) = (x + dx, y + dy, z + dz);
                let inside = [a, b, c].iter().all(|&u| (0..n as i64).contains(&u));
                if inside && d2 <= 4.0 * sigma * sigma {
                    cells.push((((a * n as i64 + b) * n as i64 + c) as usize, (-d2 / (2.0 * sigma * sigma)).exp()));
                }
            }
        }
    }
    let total: f64 = cells.iter().map(|c| c.1).sum();
    cells.iter_mut().for_each(|c| c.1 /= total);
    cells
}

/// Cross-entropy of translation logits `[b, n^3]` against [`gaussian_target`]s of the target
/// cells, averaged over the batch.
fn soft_translation_ce(logits: &Tensor, voxel: &Tensor, sigma: f64) -> Result<Tensor> {
    let (b, cells) = logits.dims2()?;
    let n = (cells as f64).cbrt().round() as usize;
    if n * n * n != cells {
        candle_core::bail!("translation logits of {cells} cells are not a cube");
    }
    let mut q = vec![0f64; b * cells];
    for (i, &v) in voxel.to_vec1::<u32>()?.iter().enumerate() {
        if v as usize >= cells {
            candle_core::bail!("target cell {v} outside a {n}^3 grid");
        }
        for (c, w) in gaussian_target(v as usize, n, sigma) {
            q[i * cells + c] = w;
        }
    }
    let q = Tensor::from_vec(q, (b, cells), logits.device())?.to_dtype(logits.dtype())?;
    let lsm = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    lsm.mul(&q)?.sum_all()?.neg()? / b as f64
}

/// PerAct's loss: cross-entropy of each head, summed, each averaged over the batch.
pub fn q_loss(out: &QOutput, t: &QTargets) -> Result<Tensor> {
    let [a, b, c, d] = q_loss_parts(out, t)?;
    (a + b)? + (c + d)?
}

/// The four terms of [`q_loss`]: translation, rotation (the three axes summed), gripper, collision.
pub fn q_loss_parts(out: &QOutput, t: &QTargets) -> Result<[Tensor; 4]> {
    q_loss_parts_soft(out, t, 0.0)
}

/// [`q_loss_parts`] with a Gaussian translation target of `sigma` cells (`trans_sigma`; 0 is
/// the one-hot cross-entropy of [`q_loss_parts`]).
pub fn q_loss_parts_soft(out: &QOutput, t: &QTargets, sigma: f64) -> Result<[Tensor; 4]> {
    let ce = candle_nn::loss::cross_entropy;
    let trans = if sigma > 0.0 {
        soft_translation_ce(&out.translation, &t.voxel, sigma)?
    } else {
        ce(&out.translation, &t.voxel)?
    };
    let mut rot: Option<Tensor> = None;
    for axis in 0..3 {
        let logits = out.rotation.narrow(1, axis, 1)?.squeeze(1)?.contiguous()?;
        let target = t.rotation.narrow(1, axis, 1)?.squeeze(1)?.contiguous()?;
        let l = ce(&logits, &target)?;
        rot = Some(match rot {
            Some(r) => (r + l)?,
            None => l,
        });
    }
    let rot = rot.expect("three axes");
    let grip = ce(&out.gripper.contiguous()?, &t.gripper)?;
    let coll = ce(&out.collision.contiguous()?, &t.collision)?;
    Ok([trans, rot, grip, coll])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::{Lamb, LambConfig};
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    /// The Gaussian translation target is a normalised ball of radius 2 sigma around the
    /// demonstrated cell, cut at the grid's faces; with sigma < 0.5 it is the one-hot target and
    /// the loss is PerAct's cross-entropy; its gradient is softmax minus the target, over b.
    #[test]
    fn gaussian_translation_target_and_its_gradient() {
        let n = 8;
        let v = (3 * n + 4) * n + 5;
        let g = gaussian_target(v, n, 1.0);
        // 1 + 6 (d^2 = 1) + 12 (2) + 8 (3) + 6 (4)
        assert_eq!(g.len(), 33);
        assert!((g.iter().map(|c| c.1).sum::<f64>() - 1.0).abs() < 1e-12);
        let top = g.iter().cloned().fold((0, 0.0), |a, c| if c.1 > a.1 { c } else { a });
        assert_eq!(top.0, v);
        let w = |cell: usize| g.iter().find(|c| c.0 == cell).map(|c| c.1).unwrap();
        assert!((w(v + 1) - w(v - 1)).abs() < 1e-15 && (w(v + n * n) - w(v - n)).abs() < 1e-15);
        assert!((w(v + 1) / w(v) - (-0.5f64).exp()).abs() < 1e-12);
        // in a corner only the octant inside the grid: 1 + 3 + 3 + 1 + 3
        assert_eq!(gaussian_target(0, n, 1.0).len(), 11);
        assert_eq!(gaussian_target(v, n, 0.4), vec![(v, 1.0)]);

        let dev = Device::Cpu;
        let b = 2;
        let logits = candle_core::Var::from_tensor(
            &Tensor::arange(0f64, (b * n * n * n) as f64, &dev)
                .unwrap()
                .affine(0.37, 0.0)
                .unwrap()
                .sin()
                .unwrap()
                .reshape((b, n * n * n))
                .unwrap(),
        )
        .unwrap();
        let target = Tensor::new(&[v as u32, 7], &dev).unwrap();
        let hard = candle_nn::loss::cross_entropy(logits.as_tensor(), &target).unwrap().to_scalar::<f64>().unwrap();
        let soft0 = soft_translation_ce(logits.as_tensor(), &target, 0.4).unwrap().to_scalar::<f64>().unwrap();
        assert!((hard - soft0).abs() < 1e-12, "{hard} vs {soft0}");
        let loss = soft_translation_ce(logits.as_tensor(), &target, 1.5).unwrap();
        let grad = loss.backward().unwrap().get(logits.as_tensor()).unwrap().to_vec2::<f64>().unwrap();
        let sm = candle_nn::ops::softmax(logits.as_tensor(), candle_core::D::Minus1).unwrap().to_vec2::<f64>().unwrap();
        for (i, &t) in [v, 7].iter().enumerate() {
            let mut q = vec![0f64; n * n * n];
            for (c, wt) in gaussian_target(t, n, 1.5) {
                q[c] = wt;
            }
            for c in 0..n * n * n {
                let want = (sm[i][c] - q[c]) / b as f64;
                assert!((grad[i][c] - want).abs() < 1e-12, "cell {c}: {} vs {want}", grad[i][c]);
            }
        }
    }

    /// The direct patchify loop (data) gives exactly the reshape-permute composition (tracked).
    #[test]
    fn patchify_loop_equals_the_composition() {
        let dev = Device::Cpu;
        for (n, p) in [(8, 2), (8, 4), (12, 3)] {
            let vox = Tensor::arange(0f32, (2 * CHANNELS * n * n * n) as f32, &dev)
                .unwrap()
                .reshape((2, CHANNELS, n, n, n))
                .unwrap();
            let fast = patchify(&vox, p).unwrap();
            let var = candle_core::Var::from_tensor(&vox).unwrap();
            let slow = patchify(var.as_tensor(), p).unwrap();
            assert_eq!(fast.dims(), slow.dims());
            let (a, b): (Vec<f32>, Vec<f32>) =
                (fast.flatten_all().unwrap().to_vec1().unwrap(), slow.flatten_all().unwrap().to_vec1().unwrap());
            assert_eq!(a, b, "n {n}, p {p}");
            // token (0, 0, 1), voxel (0, 0, 0), channel 1: grid voxel (0, 0, p) of channel 1
            assert_eq!(a[p * p * p * CHANNELS + 1], (n * n * n + p) as f32);
        }
    }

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

    /// Central differences (f64, step 1e-6) against autograd for every `step`-th entry (about
    /// `per_var` a variable) of the variables `keep` selects; a variable without a gradient fails
    /// unless `missing_ok`. Returns how many entries were checked.
    fn check_grads(
        map: &VarMap,
        loss_of: &dyn Fn() -> Tensor,
        keep: &dyn Fn(&str) -> bool,
        per_var: usize,
        missing_ok: bool,
    ) -> usize {
        let dev = Device::Cpu;
        let grads = loss_of().backward().unwrap();
        let vars: Vec<(String, candle_core::Var)> =
            map.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        let h = 1e-6;
        let mut checked = 0;
        for (name, var) in vars.iter().filter(|(n, _)| keep(n)) {
            let g = match grads.get(var.as_tensor()) {
                Some(g) => g,
                None if missing_ok => continue,
                None => panic!("{name} has no gradient"),
            };
            let g: Vec<f64> = g.flatten_all().unwrap().to_vec1().unwrap();
            let base: Vec<f64> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            let shape = var.as_tensor().shape().clone();
            for i in (0..base.len()).step_by((base.len() / per_var).max(1)) {
                let at = |d: f64| {
                    let mut x = base.clone();
                    x[i] += d;
                    var.set(&Tensor::from_vec(x, shape.clone(), &dev).unwrap()).unwrap();
                    loss_of().to_scalar::<f64>().unwrap()
                };
                let numeric = (at(h) - at(-h)) / (2.0 * h);
                var.set(&Tensor::from_vec(base.clone(), shape.clone(), &dev).unwrap()).unwrap();
                let err = (numeric - g[i]).abs() / (1.0 + numeric.abs());
                assert!(err < 1e-6, "{name}[{i}]: autograd {} vs finite difference {numeric}", g[i]);
                checked += 1;
            }
        }
        checked
    }

    #[test]
    fn fourier_positions_are_zero_on_language_and_distinct_on_voxel_tokens() {
        let cfg = crate::config::setting::load_model("tiny").unwrap();
        let f = fourier_positions(&cfg, &candle_core::Device::Cpu).unwrap();
        let (q, td, l) = (cfg.grid / cfg.patch, cfg.token_dim, cfg.lang_len);
        let v: Vec<Vec<f32>> = f.squeeze(0).unwrap().to_vec2().unwrap();
        assert_eq!(v.len(), l + q * q * q);
        assert!(v[..l].iter().flatten().all(|&x| x == 0.0));
        // token (ix, iy, iz) = (1, 0, 2): x band 0 is sin/cos(pi * 1.5 / q), z band 1 is 2 pi * 2.5 / q
        let row = &v[l + q * q + 2];
        let u = |i: f32| (i + 0.5) / q as f32;
        assert!((row[0] - (std::f32::consts::PI * u(1.0)).sin()).abs() < 1e-6);
        assert!((row[1] - (std::f32::consts::PI * u(1.0)).cos()).abs() < 1e-6);
        let nb = fourier_bands(&cfg);
        assert!(nb >= 2, "tiny has {nb} bands");
        let zb1 = (2 * nb + 1) * 2;
        assert!((row[zb1] - (2.0 * std::f32::consts::PI * u(2.0)).sin()).abs() < 1e-6);
        assert!(row[6 * nb..].iter().all(|&x| x == 0.0));
        assert!(6 * nb <= td);
        let cpu = crate::config::setting::load_model("cpu").unwrap();
        assert_eq!(fourier_bands(&cpu), 4, "cpu: 8 tokens an axis, 64 channels");
        for a in l..v.len() {
            for b in a + 1..v.len() {
                let d: f32 = v[a].iter().zip(&v[b]).map(|(x, y)| (x - y).powi(2)).sum();
                assert!(d > 1e-3, "tokens {a} and {b} share a position code");
            }
        }
    }

    /// The whole tiny model in f64: the translation loss's gradient with respect to the voxel
    /// skip, the head and the patch layer against central differences, and the skip carries a
    /// voxel's own contents to its own logit only.
    #[test]
    fn voxel_skip_gradients_are_right_and_local() {
        let dev = Device::Cpu;
        let cfg = ModelConfig::tiny();
        assert!(cfg.voxel_skip > 0);
        let map = VarMap::new();
        let m = PerceiverIO::new(&cfg, false, VarBuilder::from_varmap(&map, DType::F64, &dev)).unwrap();
        let (v, p, l, t) = batch(&cfg, 2, &dev);
        let (v, p, l) =
            (v.to_dtype(DType::F64).unwrap(), p.to_dtype(DType::F64).unwrap(), l.to_dtype(DType::F64).unwrap());
        let loss_of = |m: &PerceiverIO| q_loss_parts(&m.forward(&v, &p, &l, None).unwrap(), &t).unwrap()[0].clone();
        let keep = |n: &str| n.starts_with("skip.") || n == "trans.weight" || n == "patch.weight";
        let checked = check_grads(&map, &|| loss_of(&m), &keep, 4, false);
        assert!(checked >= 20, "{checked} entries checked");
        // with the patch embedding zeroed, the voxels reach the logits through the skip alone:
        // changing voxel (1, 2, 3) moves its own logit and no other
        let patch = map.data().lock().unwrap().get("patch.weight").unwrap().clone();
        patch.set(&patch.as_tensor().zeros_like().unwrap()).unwrap();
        let n = cfg.grid;
        let idx = (n + 2) * n + 3;
        let logits = |v: &Tensor| -> Vec<f64> {
            m.forward(v, &p, &l, None).unwrap().translation.get(0).unwrap().to_vec1().unwrap()
        };
        let before = logits(&v);
        let mut flat: Vec<f64> = v.flatten_all().unwrap().to_vec1().unwrap();
        for c in 0..CHANNELS {
            flat[c * n * n * n + idx] += 3.0;
        }
        let after = logits(&Tensor::from_vec(flat, v.shape(), &dev).unwrap());
        let own = (after[idx] - before[idx]).abs();
        let others = (0..before.len()).filter(|&j| j != idx).map(|j| (after[j] - before[j]).abs()).fold(0.0, f64::max);
        assert!(own > 1e-6 && others == 0.0, "own logit moved {own}, another {others}");
    }

    /// `voxel_conv`: the gradients through the sparse convolution into the skip are right, and
    /// (patch embedding zeroed) a voxel's colour moves the logits of its 3x3x3 neighbourhood and
    /// of no voxel further away.
    #[test]
    fn voxel_conv_gradients_are_right_and_reach_the_neighbours_only() {
        let dev = Device::Cpu;
        let cfg = ModelConfig { voxel_conv: 4, ..ModelConfig::tiny() };
        let map = VarMap::new();
        let m = PerceiverIO::new(&cfg, false, VarBuilder::from_varmap(&map, DType::F64, &dev)).unwrap();
        assert!(map.data().lock().unwrap().contains_key("skip.conv.weight"));
        let (v, p, l, t) = batch(&cfg, 2, &dev);
        let (v, p, l) =
            (v.to_dtype(DType::F64).unwrap(), p.to_dtype(DType::F64).unwrap(), l.to_dtype(DType::F64).unwrap());
        let loss_of = |m: &PerceiverIO| q_loss_parts(&m.forward(&v, &p, &l, None).unwrap(), &t).unwrap()[0].clone();
        let checked = check_grads(&map, &|| loss_of(&m), &|n: &str| n.starts_with("skip."), 6, false);
        assert!(checked >= 30, "{checked} entries checked");
        let patch = map.data().lock().unwrap().get("patch.weight").unwrap().clone();
        patch.set(&patch.as_tensor().zeros_like().unwrap()).unwrap();
        let n = cfg.grid;
        let (x0, y0, z0) = (4, 5, 6);
        let idx = (x0 * n + y0) * n + z0;
        let logits = |v: &Tensor| -> Vec<f64> {
            m.forward(v, &p, &l, None).unwrap().translation.get(0).unwrap().to_vec1().unwrap()
        };
        let before = logits(&v);
        let mut flat: Vec<f64> = v.flatten_all().unwrap().to_vec1().unwrap();
        flat[3 * n * n * n + idx] += 3.0; // red only: the voxel's own skip channels move too
        let after = logits(&Tensor::from_vec(flat, v.shape(), &dev).unwrap());
        let mut moved = 0;
        for j in 0..before.len() {
            let (x, y, z) = (j / (n * n), j / n % n, j % n);
            let near = x.abs_diff(x0) <= 1 && y.abs_diff(y0) <= 1 && z.abs_diff(z0) <= 1;
            let d = (after[j] - before[j]).abs();
            assert!(near || d == 0.0, "voxel ({x}, {y}, {z}) moved by {d}");
            moved += (near && d > 1e-9) as usize;
        }
        assert!(moved >= 20, "{moved} of the 27 neighbours moved");
    }

    /// `local_window`: the window holds the convolution's features of the voxels around the
    /// given one, in C order over the offsets, zero outside the grid; the rotation loss's gradient
    /// through it (and the convolution) is right.
    #[test]
    fn local_window_reads_the_features_around_the_target() {
        let dev = Device::Cpu;
        let (n, p, m): (usize, usize, usize) = (8, 4, 3);
        let h = Tensor::randn(0f64, 1.0, (2 * (n / p).pow(3), p.pow(3), m), &dev).unwrap();
        let hv: Vec<f64> = h.flatten_all().unwrap().to_vec1().unwrap();
        let at = [7 * n * n + 3, (2 * n + 5) * n + 6];
        let got: Vec<Vec<f64>> = window(&h, &at.map(|a| a as u32), n, p, 3).unwrap().to_vec2().unwrap();
        assert_eq!(got[0].len(), 27 * m);
        let row = |x: usize, y: usize, z: usize| ((x / p) * 2 + y / p) * 2 + z / p;
        for (i, &a) in at.iter().enumerate() {
            let (x, y, z) = (a / (n * n), a / n % n, a % n);
            let mut o = 0;
            for dx in -1i64..=1 {
                for dy in -1i64..=1 {
                    for dz in -1i64..=1 {
                        let c = [x as i64 + dx, y as i64 + dy, z as i64 + dz];
                        for f in 0..m {
                            let want = if c.iter().all(|k| (0..n as i64).contains(k)) {
                                let (cx, cy, cz) = (c[0] as usize, c[1] as usize, c[2] as usize);
                                let r = row(cx, cy, cz) * p.pow(3) + ((cx % p) * p + cy % p) * p + cz % p;
                                hv[(i * n * n * n + r) * m + f]
                            } else {
                                0.0
                            };
                            assert_eq!(got[i][o * m + f], want, "sample {i} offset {o}");
                        }
                        o += 1;
                    }
                }
            }
        }
        let cfg = ModelConfig { voxel_conv: 4, local_head: true, local_window: 3, ..ModelConfig::tiny() };
        let map = VarMap::new();
        let model = PerceiverIO::new(&cfg, false, VarBuilder::from_varmap(&map, DType::F64, &dev)).unwrap();
        let (v, pr, l, t) = batch(&cfg, 2, &dev);
        let (v, pr, l) =
            (v.to_dtype(DType::F64).unwrap(), pr.to_dtype(DType::F64).unwrap(), l.to_dtype(DType::F64).unwrap());
        let loss_of = || {
            let out = model.forward_at(&v, &pr, &l, None, Some(&t.voxel)).unwrap();
            q_loss_parts(&out, &t).unwrap()[1].clone()
        };
        let keep = |name: &str| name.starts_with("skip.conv") || name == "pooled.hidden.weight";
        let checked = check_grads(&map, &loss_of, &keep, 8, false);
        assert!(checked >= 16, "{checked} entries checked");
    }

    /// `trans_up = 2`: the translation names cells of a (2 grid)^3 grid, and through the voxel
    /// skip (patch embedding zeroed) a voxel's contents move exactly its own 8 cells' logits.
    #[test]
    fn trans_up_gives_each_voxel_its_eight_cells() {
        let dev = Device::Cpu;
        let cfg = ModelConfig { trans_up: 2, local_head: true, ..ModelConfig::tiny() };
        assert_eq!(cfg.action_grid(), 32);
        let map = VarMap::new();
        let m = PerceiverIO::new(&cfg, false, VarBuilder::from_varmap(&map, DType::F64, &dev)).unwrap();
        let (v, p, l, _) = batch(&cfg, 2, &dev);
        let (v, p, l) =
            (v.to_dtype(DType::F64).unwrap(), p.to_dtype(DType::F64).unwrap(), l.to_dtype(DType::F64).unwrap());
        let out = m.forward(&v, &p, &l, None).unwrap();
        assert_eq!(out.translation.dims(), &[2, 32 * 32 * 32]);
        let patch = map.data().lock().unwrap().get("patch.weight").unwrap().clone();
        patch.set(&patch.as_tensor().zeros_like().unwrap()).unwrap();
        let (n, na) = (cfg.grid, cfg.action_grid());
        let logits = |v: &Tensor| -> Vec<f64> {
            m.forward(v, &p, &l, None).unwrap().translation.get(0).unwrap().to_vec1().unwrap()
        };
        let before = logits(&v);
        let mut flat: Vec<f64> = v.flatten_all().unwrap().to_vec1().unwrap();
        let (x, y, z) = (5, 2, 11);
        for c in 0..CHANNELS {
            flat[c * n * n * n + (x * n + y) * n + z] += 3.0;
        }
        let after = logits(&Tensor::from_vec(flat, v.shape(), &dev).unwrap());
        for (i, (a, b)) in after.iter().zip(&before).enumerate() {
            let (cx, cy, cz) = (i / (na * na), i / na % na, i % na);
            let own = (cx / 2, cy / 2, cz / 2) == (x, y, z);
            assert_eq!((a - b).abs() > 1e-9, own, "cell ({cx}, {cy}, {cz}) moved: {}", a - b);
        }
    }

    /// `token_conv`: the neighbour index of a 4^3 token grid, and the translation loss's
    /// gradients through the gather (f64, central differences).
    #[test]
    fn token_conv_gathers_neighbours_and_its_gradients_are_right() {
        let dev = Device::Cpu;
        let idx: Vec<u32> = neighbour_index(4, &dev).unwrap().to_vec1().unwrap();
        assert_eq!(idx.len(), 64 * 27);
        // token 0 (corner): 8 neighbours inside, the centre (offset 13) is itself
        let corner = &idx[..27];
        assert_eq!(corner.iter().filter(|&&i| i != 64).count(), 8);
        assert_eq!(corner[13], 0);
        // token (1, 2, 3): offset (+1, -1, 0) is token (2, 1, 3); (.., .., +1) is outside
        let tk = (4 + 2) * 4 + 3;
        let row = &idx[tk * 27..][..27];
        assert_eq!(row[(2 * 3) * 3 + 1], ((2 * 4 + 1) * 4 + 3) as u32);
        assert_eq!(row[(1 * 3 + 1) * 3 + 2], 64);
        let cfg = ModelConfig { token_conv: 4, local_head: true, ..ModelConfig::tiny() };
        let map = VarMap::new();
        let m = PerceiverIO::new(&cfg, false, VarBuilder::from_varmap(&map, DType::F64, &dev)).unwrap();
        let (v, p, l, t) = batch(&cfg, 2, &dev);
        let (v, p, l) =
            (v.to_dtype(DType::F64).unwrap(), p.to_dtype(DType::F64).unwrap(), l.to_dtype(DType::F64).unwrap());
        let loss_of = |m: &PerceiverIO| {
            let parts = q_loss_parts(&m.forward_at(&v, &p, &l, None, Some(&t.voxel)).unwrap(), &t).unwrap();
            (&parts[0] + &parts[1]).unwrap()
        };
        let keep = |n: &str| n.starts_with("conv.") || n == "patch.weight";
        let checked = check_grads(&map, &|| loss_of(&m), &keep, 4, false);
        assert!(checked >= 20, "{checked} entries checked");
    }

    /// `local_head`: the pooled heads read the token of the given voxel (the same outputs for two
    /// voxels of one token, others for a voxel of another token, the translation argmax's token
    /// without one), and the rotation loss's gradients through that gather are right (f64,
    /// central differences).
    #[test]
    fn local_head_reads_the_target_token_and_its_gradients_are_right() {
        let dev = Device::Cpu;
        let cfg = ModelConfig { local_head: true, ..ModelConfig::tiny() };
        let map = VarMap::new();
        let m = PerceiverIO::new(&cfg, false, VarBuilder::from_varmap(&map, DType::F64, &dev)).unwrap();
        let (v, p, l, t) = batch(&cfg, 2, &dev);
        let (v, p, l) =
            (v.to_dtype(DType::F64).unwrap(), p.to_dtype(DType::F64).unwrap(), l.to_dtype(DType::F64).unwrap());
        let n = cfg.grid;
        let flat = |x: usize, y: usize, z: usize| ((x * n + y) * n + z) as u32;
        let rot = |at: Option<&Tensor>| -> Vec<f64> {
            m.forward_at(&v, &p, &l, None, at).unwrap().rotation.flatten_all().unwrap().to_vec1().unwrap()
        };
        // voxels (0,0,0) and (3,2,1) share token 0 (patch 4); (4,0,0) is in another token
        let a = rot(Some(&Tensor::new(&[flat(0, 0, 0), flat(5, 9, 13)], &dev).unwrap()));
        let same = rot(Some(&Tensor::new(&[flat(3, 2, 1), flat(5, 9, 13)], &dev).unwrap()));
        let other = rot(Some(&Tensor::new(&[flat(4, 0, 0), flat(5, 9, 13)], &dev).unwrap()));
        let r = 3 * ROTATION_BINS;
        assert_eq!(a, same);
        assert!(a[..r].iter().zip(&other[..r]).any(|(x, y)| (x - y).abs() > 1e-9), "another token, same output");
        assert_eq!(a[r..], other[r..], "the second sample's output moved with the first's voxel");
        let out = m.forward(&v, &p, &l, None).unwrap();
        let argmax = out.translation.argmax(D::Minus1).unwrap();
        assert_eq!(rot(None), rot(Some(&argmax)));
        assert!(m.forward_at(&v, &p, &l, None, Some(&Tensor::new(&[0u32], &dev).unwrap())).is_err());
        // gradients of the rotation loss with the demonstrated voxels as `at`
        let loss_of = |m: &PerceiverIO| {
            q_loss_parts(&m.forward_at(&v, &p, &l, None, Some(&t.voxel)).unwrap(), &t).unwrap()[1].clone()
        };
        // trans.weight is off the rotation loss's path when `at` is given: no gradient to check
        let keep = |n: &str| {
            n.starts_with("pooled.") || n == "trans.weight" || n == "patch.weight" || n.starts_with("decoder.attn")
        };
        let checked = check_grads(&map, &|| loss_of(&m), &keep, 3, true);
        assert!(checked >= 20, "{checked} entries checked");
    }

    /// Coarse-to-fine: a one-pass model has no level vector and refuses a second pass; a two-pass
    /// model's first pass is the one-pass model's (same weights, same bits), its second differs
    /// by the level vector alone, and that vector's gradient is right (f64, central differences).
    #[test]
    fn c2f_second_pass_adds_the_level_vector_and_its_gradient_is_right() {
        let dev = Device::Cpu;
        let one = ModelConfig::tiny();
        let two = ModelConfig { c2f_extent: 0.32, ..ModelConfig::tiny() };
        let (map1, map2) = (VarMap::new(), VarMap::new());
        let m1 = PerceiverIO::new(&one, false, crate::model::init::seeded_builder(&map1, 3, DType::F64, &dev)).unwrap();
        let m2 = PerceiverIO::new(&two, false, crate::model::init::seeded_builder(&map2, 3, DType::F64, &dev)).unwrap();
        assert!(!map1.data().lock().unwrap().contains_key("c2f.level"));
        assert_eq!(map2.data().lock().unwrap().len(), map1.data().lock().unwrap().len() + 1);
        let (v, p, l, t) = batch(&two, 2, &dev);
        let (v, p, l) =
            (v.to_dtype(DType::F64).unwrap(), p.to_dtype(DType::F64).unwrap(), l.to_dtype(DType::F64).unwrap());
        assert!(m1.forward_level(&v, &p, &l, None, None, 1).is_err(), "a one-pass model ran a second pass");
        assert!(m2.forward_level(&v, &p, &l, None, None, 2).is_err());
        let tr = |m: &PerceiverIO, level: usize| -> Vec<f64> {
            m.forward_level(&v, &p, &l, None, None, level)
                .unwrap()
                .translation
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap()
        };
        // the same seeded weights for every shared name: copy m1's into m2 to compare passes
        for (k, var) in map2.data().lock().unwrap().iter() {
            if let Some(src) = map1.data().lock().unwrap().get(k) {
                var.set(src.as_tensor()).unwrap();
            }
        }
        assert_eq!(tr(&m1, 0), tr(&m2, 0), "the first pass is the one-pass model");
        let second = tr(&m2, 1);
        assert!(second.iter().zip(tr(&m2, 0)).any(|(a, b)| (a - b).abs() > 1e-9), "the level vector did nothing");
        let level = map2.data().lock().unwrap()["c2f.level"].clone();
        level.set(&level.as_tensor().zeros_like().unwrap()).unwrap();
        assert_eq!(tr(&m2, 1), tr(&m2, 0), "with a zero level vector the passes are the same function");
        level.set(&Tensor::randn(0.0, 0.5, one.token_dim, &dev).unwrap().to_dtype(DType::F64).unwrap()).unwrap();
        let loss_of = |m: &PerceiverIO| {
            let parts = q_loss_parts(&m.forward_level(&v, &p, &l, None, Some(&t.voxel), 1).unwrap(), &t).unwrap();
            (&parts[0] + &parts[1]).unwrap()
        };
        let checked = check_grads(&map2, &|| loss_of(&m2), &|n| n == "c2f.level", 16, false);
        assert_eq!(checked, one.token_dim);
    }

    #[test]
    fn tiny_model_has_the_heads_shapes() {
        let dev = Device::Cpu;
        let cfg = ModelConfig::tiny();
        let map = VarMap::new();
        let m = PerceiverIO::new(&cfg, false, VarBuilder::from_varmap(&map, DType::F32, &dev)).unwrap();
        let (v, p, l, _) = batch(&cfg, 2, &dev);
        let out = m.forward(&v, &p, &l, None).unwrap();
        assert_eq!(out.translation.dims(), &[2, 16 * 16 * 16]);
        assert_eq!(out.rotation.dims(), &[2, 3, 72]);
        assert_eq!(out.gripper.dims(), &[2, 2]);
        assert_eq!(out.collision.dims(), &[2, 2]);
        let bad = Tensor::zeros((2, 10, 8, 8, 8), DType::F32, &dev).unwrap();
        let err = m.forward(&bad, &p, &l, None).unwrap_err().to_string();
        assert!(err.contains("want [b, 10, 16, 16, 16]"), "{err}");
    }

    #[test]
    fn patchify_and_unpatchify_address_the_same_voxels() {
        let dev = Device::Cpu;
        let (b, q, p, f) = (1usize, 2usize, 3usize, 2usize);
        let n = q * p;
        // channel-first grid whose value is (channel, flat voxel index) encoded as c * 1000 + i
        let vals: Vec<f32> = (0..f).flat_map(|c| (0..n * n * n).map(move |i| (c * 1000 + i) as f32)).collect();
        let x = Tensor::from_vec(vals, (b, f, n, n, n), &dev).unwrap();
        let patches = x
            .reshape(vec![b, f, q, p, q, p, q, p])
            .unwrap()
            .permute(vec![0, 2, 4, 6, 3, 5, 7, 1])
            .unwrap()
            .reshape((b, q * q * q, p * p * p * f))
            .unwrap();
        let got: Vec<Vec<f32>> = patches.squeeze(0).unwrap().to_vec2().unwrap();
        // token (qx, qy, qz), entry ((px p + py) p + pz) f + c is voxel (qx p + px, ...) of channel c
        let mut logits = vec![0f32; q * q * q * p * p * p];
        for (tok, row) in got.iter().enumerate() {
            let (qx, qy, qz) = (tok / (q * q), tok / q % q, tok % q);
            for k in 0..p * p * p {
                let (px, py, pz) = (k / (p * p), k / p % p, k % p);
                let voxel = ((qx * p + px) * n + (qy * p + py)) * n + (qz * p + pz);
                for c in 0..f {
                    assert_eq!(row[k * f + c], (c * 1000 + voxel) as f32);
                }
                // a logit that names its voxel, laid out as the translation head emits it
                logits[tok * p * p * p + k] = voxel as f32;
            }
        }
        // unpatchify as `forward` does: the grid position of every logit must be its voxel
        let grid = Tensor::from_vec(logits, (b, q * q * q, p * p * p), &dev)
            .unwrap()
            .reshape(vec![b, q, q, q, p, p, p])
            .unwrap()
            .permute(vec![0, 1, 4, 2, 5, 3, 6])
            .unwrap()
            .reshape((b, n * n * n))
            .unwrap();
        let g: Vec<f32> = grid.squeeze(0).unwrap().to_vec1().unwrap();
        let want: Vec<f32> = (0..n * n * n).map(|i| i as f32).collect();
        assert_eq!(g, want);
    }

    #[test]
    fn lamb_steps_lower_the_loss_on_a_fixed_batch() {
        let dev = Device::Cpu;
        let cfg = ModelConfig::tiny();
        let map = VarMap::new();
        let m = PerceiverIO::new(&cfg, false, VarBuilder::from_varmap(&map, DType::F32, &dev)).unwrap();
        let (v, p, l, t) = batch(&cfg, 2, &dev);
        let mut opt = Lamb::new(&map, LambConfig { lr: 5e-3, ..LambConfig::default() }, &|_| true).unwrap();
        let first = q_loss(&m.forward(&v, &p, &l, None).unwrap(), &t).unwrap().to_scalar::<f32>().unwrap();
        for _ in 0..30 {
            let loss = q_loss(&m.forward(&v, &p, &l, None).unwrap(), &t).unwrap();
            opt.backward_step(&loss).unwrap();
        }
        let last = q_loss(&m.forward(&v, &p, &l, None).unwrap(), &t).unwrap().to_scalar::<f32>().unwrap();
        assert!(first.is_finite() && last.is_finite());
        assert!(last < first * 0.5, "loss {first} -> {last}");
    }

    #[test]
    fn tiny_weight_names_are_pinned() {
        let dev = Device::Cpu;
        let cfg = ModelConfig::tiny();
        let map = VarMap::new();
        PerceiverIO::new(&cfg, false, VarBuilder::from_varmap(&map, DType::F32, &dev)).unwrap();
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
                "lang.bias",
                "lang.weight",
                "latents",
                "patch.bias",
                "patch.weight",
                "pooled.hidden.bias",
                "pooled.hidden.weight",
                "pooled.norm.bias",
                "pooled.norm.weight",
                "pooled.out.bias",
                "pooled.out.weight",
                "pos",
                "proprio.bias",
                "proprio.weight",
            ]
            .map(String::from),
        );
        want.extend(block("self_attn0", false));
        want.extend(
            [
                "skip.gate.bias",
                "skip.gate.weight",
                "skip.voxel.bias",
                "skip.voxel.weight",
                "trans.bias",
                "trans.weight",
            ]
            .map(String::from),
        );
        want.sort();
        assert_eq!(names, want);
    }

    #[test]
    fn sep_slots_are_isolated_and_grouped() {
        let dev = Device::Cpu;
        let cfg = ModelConfig::tiny();
        let map = VarMap::new();
        let m = PerceiverIO::new(&cfg, true, VarBuilder::from_varmap(&map, DType::F32, &dev)).unwrap();
        assert!(m.has_sep());
        let names: Vec<String> = map.data().lock().unwrap().keys().cloned().collect();
        assert!(!names.contains(&"latents".to_string()));
        // every slot: its latents + (q, k, v, out) x (a, b) on cross, self_attn0 and the decoder
        for h in 0..cfg.bank_slots {
            let mine: Vec<&String> = names.iter().filter(|n| Group::of(n) == Group::Slot(h)).collect();
            assert_eq!(mine.len(), 1 + 3 * 4 * 2, "slot {h}: {mine:?}");
        }
        assert_eq!(Group::of("sep.lora.self_attn0.to_q.3.a"), Group::Slot(3));
        assert_eq!(Group::of("sep.latents.2"), Group::Slot(2));
        assert_eq!(Group::of("self_attn0.ff.up.weight"), Group::Trunk);
        assert_eq!(Group::of("decoder.attn.to_q.weight"), Group::Trunk);
        assert_eq!(Group::of("trans.bias"), Group::Io);
        let (v, p, l, t) = batch(&cfg, 2, &dev);
        assert!(m.forward(&v, &p, &l, None).is_err(), "SEP without codes must fail");
        // a batch of skill 0 and 2 gives no gradient to slots 1 and 3
        let codes = Codes::new(&[0, 2], &dev).unwrap();
        let loss = q_loss(&m.forward(&v, &p, &l, Some(&codes)).unwrap(), &t).unwrap();
        let grads = loss.backward().unwrap();
        let data = map.data().lock().unwrap();
        for (name, var) in data.iter() {
            let g = grads.get(var.as_tensor());
            match Group::of(name) {
                Group::Slot(1) | Group::Slot(3) => assert!(g.is_none(), "{name} got a gradient"),
                // A of a fresh slot gets none through B = 0 only in value, not in graph
                _ => assert!(g.is_some(), "{name} got no gradient"),
            }
        }
        drop(data);
        // the samples' outputs depend on their own slot: swapping codes changes them
        let a = m.forward(&v, &p, &l, Some(&codes)).unwrap().translation;
        let b = m.forward(&v, &p, &l, Some(&Codes::new(&[1, 2], &dev).unwrap())).unwrap().translation;
        let d0 =
            (a.get(0).unwrap() - b.get(0).unwrap()).unwrap().abs().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        let d1 =
            (a.get(1).unwrap() - b.get(1).unwrap()).unwrap().abs().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        assert!(d0 > 0.0 && d1 == 0.0, "{d0} {d1}");
    }
}
