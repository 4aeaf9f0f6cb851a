//! PerAct's PerceiverIO (reference notes section 2), sized by `ModelConfig`: voxel grid (10
//! channels) + proprio -> patch tokens (patchify by reshape + matmul: there are no 3-D ops in
//! candle), language tokens projected and prepended, learned positions; latents with one
//! cross-attention and `depth` self-attention blocks (pre-norm, GEGLU); a decoder
//! cross-attention back to the tokens; translation Q = one logit per voxel (unpatchified to the
//! full grid); rotation (3 x 72), gripper (2) and collision (2) from pooled features. Loss:
//! cross-entropy per head.
//!
//! Simplifications for the CPU, where every full-resolution layer costs more than the whole
//! latent trunk (docs/policy.md): the patch embedding is one linear layer on the raw 10-channel voxels of a patch
//! (PerAct: Conv3d k1 to 64 channels, then Conv3d k5 s5), the translation head is a linear map
//! from each decoded token (with a skip from its patch token) to its `p^3` voxel logits
//! (PerAct: Conv3d upsampling, trilinear, fusion with the full-resolution features, Conv3d k1),
//! plus, with `voxel_skip = k`, a per-voxel term: `k` features of each voxel's own channels
//! (linear + leaky ReLU, PerAct's `d0`) weighed by a gate from its token's decoded features,
//! and the pooled head uses max pools over those token features and the latents instead of
//! spatial soft-argmax features. Each part is a struct with its `new` and `forward`:
//! `Embedding` (inputs to tokens), the trunk in [`PerceiverIO`] (latents, cross- and
//! self-attention, decoder), `TranslationHead` and `PooledHead`.
//!
//! With SEP (`ModelKind::Sep`), the shared latents give way to `bank_slots`
//! skill-specific latent arrays `sep.latents.{h}` and every attention block (encoder cross,
//! self, decoder) gets skill-specific LoRA `sep.lora.<block>.<proj>.{h}.{a,b}` (see `sep.rs`); each
//! sample of a batch picks its slot by its skill code. As in PerAct, the latents are the queries of
//! the encoder cross-attention (the paper's Eq. 13 writes the inputs as queries; its shapes are
//! those of the decoder). With C-LoRA (`ModelKind::CLora`), the same attention projections carry
//! one adapter and anchor each, `clora.<block>.<proj>.{a,b,anchor}` (`clora.rs`), shared by all
//! samples. Parameter groups for freezing: [`Group`].

pub use super::grid::{fourier_bands, fourier_positions, patchify, FOURIER_BANDS};
pub use super::groups::{Group, ModelKind};
use super::layers::{linear, Linear};
use super::layers::{Attention, FeedForward, LayerNorm};
pub use super::loss::{q_loss, Features, QLoss, QOutput, QTargets};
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

    fn with_clora(mut self, rank: usize, vb: VarBuilder) -> Result<Self> {
        self.attn = self.attn.with_clora(rank, vb)?;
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

#[derive(Debug, Clone)]
enum Latents {
    Shared(Tensor),
    Skill(Vec<Tensor>),
}

/// The embedded inputs of a forward pass.
struct Embedded {
    /// `[b, t, p^3 f]`: each token's voxels, channels last.
    patches: Tensor,
    /// `[b, t, token_dim / 2]`: the patch embeddings.
    vox_tokens: Tensor,
    /// `[b, lang_len + t, token_dim]`: language then voxel tokens, positions added.
    seq: Tensor,
    /// `[b, lang_len, token_dim]` and `[b, token_dim / 2]`: the projected language and proprio.
    lang: Tensor,
    proprio: Tensor,
}

/// The inputs as tokens: each voxel patch (one linear map of its raw channels) beside the
/// proprio, after the projected language, with learned (and optionally Fourier) positions.
#[derive(Debug, Clone)]
struct Embedding {
    cfg: ModelConfig,
    patch: Linear,
    /// `teacher_voxels`: the per-voxel map of the teacher's 112 lifted channels to its features,
    /// which join the voxel's own channels (`model::input::lift`).
    lift: Option<Linear>,
    proprio: Linear,
    lang: Linear,
    pos: Tensor,
    /// Fixed 3-D Fourier features of each voxel token's place in the grid (zero on the language
    /// positions, and everywhere without `fourier_positions`), added to the learned positions:
    /// not a parameter.
    pos_fixed: Tensor,
}

impl Embedding {
    fn new(cfg: &ModelConfig, vb: &VarBuilder) -> Result<Self> {
        let (td, p) = (cfg.token_dim, cfg.patch);
        let seq = cfg.lang_len + cfg.tokens();
        Ok(Embedding {
            cfg: cfg.clone(),
            patch: linear(p * p * p * (CHANNELS + cfg.teacher_voxels), td / 2, vb.pp("patch"))?,
            lift: match cfg.teacher_voxels {
                0 => None,
                k => Some(linear(crate::teacher::cache::CHANNELS, k, vb.pp("lift"))?),
            },
            proprio: linear(4, td / 2, vb.pp("proprio"))?,
            lang: linear(cfg.lang_dim, td, vb.pp("lang"))?,
            pos: vb.get_with_hints((1, seq, td), "pos", INIT)?,
            pos_fixed: if cfg.fourier_positions {
                fourier_positions(cfg, vb.device())?.to_dtype(vb.dtype())?
            } else {
                Tensor::zeros((1, seq, td), vb.dtype(), vb.device())?
            },
        })
    }

    /// `lifted`: the teacher's features of the occupied voxels, with `teacher_voxels`.
    fn forward(
        &self,
        voxels: &Tensor,
        lifted: Option<&super::input::LiftedBatch>,
        proprio: &Tensor,
        lang: &Tensor,
    ) -> Result<Embedded> {
        let c = &self.cfg;
        let (p, f) = (c.patch, CHANNELS);
        let b = voxels.dim(0)?;
        let t = c.tokens();
        // patchify the channel-first grid: [b, f, q, p, q, p, q, p] -> [b, q, q, q, p, p, p, f] -> [b, t, p^3 f]
        let mut patches = patchify(voxels, p)?.reshape((b, t, p * p * p * f))?;
        if let (Some(lift), Some(m)) = (&self.lift, lifted) {
            let k = c.teacher_voxels;
            let h = lift_features(lift, m, b * t * p * p * p)?.reshape((b, t, p * p * p, k))?;
            patches =
                Tensor::cat(&[&patches.reshape((b, t, p * p * p, f))?, &h], 3)?.reshape((b, t, p * p * p * (f + k)))?;
        }
        let vox_tokens = lrelu(&self.patch.forward(&patches)?)?;
        let proprio = lrelu(&self.proprio.forward(proprio)?)?;
        let prop = proprio.unsqueeze(1)?.broadcast_as((b, t, c.token_dim / 2))?;
        let tokens = Tensor::cat(&[&vox_tokens, &prop.contiguous()?], D::Minus1)?;
        let lang = self.lang.forward(lang)?;
        let seq = Tensor::cat(&[&lang, &tokens], 1)?;
        let (_, sl, sd) = seq.dims3()?;
        // the positions as a bias over the flattened sequence: its gradient is one column sum
        let pos = (&self.pos + &self.pos_fixed)?.reshape(sl * sd)?;
        let seq = crate::kernels::add_bias(&seq.reshape((b, sl * sd))?, &pos)?.reshape((b, sl, sd))?;
        Ok(Embedded { patches, vox_tokens, seq, lang, proprio })
    }
}

/// `teacher_voxels`: each of `rows` voxels' lifted teacher features through the learnt map and a
/// leaky ReLU, `[rows, k]` in patch order. `lifted` holds the occupied voxels' features; every
/// other voxel's are zero, so its output is `lrelu(bias)`, the dense map's value, without the
/// matmul over the empty voxels (most of the grid).
fn lift_features(lift: &Linear, lifted: &super::input::LiftedBatch, rows: usize) -> Result<Tensor> {
    let bias = lift.bias().ok_or_else(|| candle_core::Error::Msg("lift: a map without a bias".into()))?;
    let k = bias.dim(0)?;
    let at: Vec<u32> = lifted.rows.to_vec1()?;
    let mut empty = vec![1f32; rows];
    for &r in &at {
        *empty.get_mut(r as usize).ok_or_else(|| candle_core::Error::Msg(format!("lift: row {r} of {rows}")))? = 0.0;
    }
    let empty = Tensor::from_vec(empty, (rows, 1), lifted.rows.device())?.to_dtype(bias.dtype())?;
    // empty rows: lrelu(bias); occupied rows: 0 * lrelu(bias) + their own value, exactly
    let base = empty.broadcast_mul(&lrelu(bias)?.reshape((1, k))?)?;
    if at.is_empty() {
        return Ok(base);
    }
    let h = lrelu(&lift.forward(&lifted.feats.to_dtype(bias.dtype())?)?)?;
    base.index_add(&lifted.rows, &h, 0)
}

/// The translation head's result and what the pooled head reads of it.
struct Translated {
    /// Each token's decoded features with its patch token.
    u: Tensor,
    /// `[b, action_grid^3]`.
    translation: Tensor,
    /// `voxel_conv`'s per-voxel features.
    vfeat: Option<Tensor>,
}

/// Translation: each token's `p^3` voxel logits from its decoded features and its patch token
/// (and the per-voxel skip), unpatchified to the action grid.
#[derive(Debug, Clone)]
struct TranslationHead {
    cfg: ModelConfig,
    trans: Linear,
    /// PerAct's `d0` skip (`voxel_skip` channels): each voxel's own features, weighed into its
    /// translation logit by a gate from its token's decoded features.
    skip: Option<(Linear, Linear)>,
    /// `voxel_conv`: the sparse convolution's `[w | b]` (`model::vconv`), whose features join each
    /// voxel's channels at the skip's input.
    vconv: Option<Linear>,
}

impl TranslationHead {
    fn new(cfg: &ModelConfig, vb: &VarBuilder) -> Result<Self> {
        let td = cfg.token_dim;
        Ok(TranslationHead {
            cfg: cfg.clone(),
            trans: linear(td + td / 2, cfg.patch.pow(3), vb.pp("trans"))?,
            skip: match cfg.voxel_skip {
                0 => None,
                k => Some((
                    linear(CHANNELS + cfg.teacher_voxels + cfg.voxel_conv, k, vb.pp("skip.voxel"))?,
                    linear(td + td / 2, k, vb.pp("skip.gate"))?,
                )),
            },
            vconv: match cfg.voxel_conv {
                0 => None,
                m => Some(linear(super::vconv::conv_inputs(cfg.voxel_conv_size), m, vb.pp("skip.conv"))?),
            },
        })
    }

    fn forward(&self, voxels: &Tensor, emb: &Embedded, dec: &Tensor) -> Result<Translated> {
        let c = &self.cfg;
        // the patches hold each voxel's own channels and, with `teacher_voxels`, its lifted features
        let (p, f) = (c.patch, CHANNELS + c.teacher_voxels);
        let q = c.grid / p;
        let t = c.tokens();
        let b = voxels.dim(0)?;
        let u = Tensor::cat(&[dec, &emb.vox_tokens], D::Minus1)?;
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
            let mut x = emb.patches.reshape((b * t, p * p * p, f))?;
            if let Some(h) = &vfeat {
                // each voxel's neighbourhood features join its own channels
                x = Tensor::cat(&[&x, h], 2)?;
            }
            // the voxels' own channels are data: the backward's dx covers the convolution's features
            let s = crate::kernels::voxel_skip_dx_from(&x, &wb, &g, LRELU, CHANNELS)?;
            logits = (logits + s.reshape((b, t, p * p * p))?)?;
        }
        // unpatchified to the grid: [b, q, q, q, p, p, p] -> [b, q, p, q, p, q, p]
        let n = c.grid;
        let translation =
            logits.reshape(vec![b, q, q, q, p, p, p])?.permute(vec![0, 1, 4, 2, 5, 3, 6])?.reshape((b, n * n * n))?;
        Ok(Translated { u, translation, vfeat })
    }
}

/// Rotation, gripper and collision from pooled features: max over tokens and over latents (and,
/// with `local_head`, the target token's features and its voxel window), a layer norm, a hidden
/// layer.
#[derive(Debug, Clone)]
struct PooledHead {
    cfg: ModelConfig,
    norm: LayerNorm,
    hidden: Linear,
    out: Linear,
}

impl PooledHead {
    fn new(cfg: &ModelConfig, vb: &VarBuilder) -> Result<Self> {
        let td = cfg.token_dim;
        // max pools over the token features and the latents, and with `local_head` the target token's features
        let pooled_dim = td
            + td / 2
            + cfg.latent_dim
            + if cfg.local_head { td + td / 2 } else { 0 }
            + cfg.local_window.pow(3) * cfg.voxel_conv;
        Ok(PooledHead {
            cfg: cfg.clone(),
            norm: LayerNorm::new(pooled_dim, vb.pp("pooled.norm"))?,
            hidden: linear(pooled_dim, 64, vb.pp("pooled.hidden"))?,
            out: linear(64, 3 * ROTATION_BINS + 4, vb.pp("pooled.out"))?,
        })
    }

    /// The heads' output; its features are `partial`'s with the decoded tokens and the pooled
    /// features added.
    fn forward(&self, tr: Translated, latents: &Tensor, at: Option<&Tensor>, partial: Features) -> Result<QOutput> {
        let c = &self.cfg;
        let Translated { u, translation, vfeat } = tr;
        let b = u.dim(0)?;
        let mut feats = vec![u.max(1)?, latents.max(1)?];
        if c.local_head {
            let flat = match at {
                Some(v) => v.to_vec1::<u32>()?,
                None => translation.argmax(D::Minus1)?.to_vec1::<u32>()?,
            };
            feats.push(target_tokens(&u, &flat, c)?);
            if let Some(h) = vfeat.as_ref().filter(|_| c.local_window > 0) {
                feats.push(window(h, &flat, c.grid, c.patch, c.local_window)?);
            }
        }
        let pooled = self.norm.forward(&Tensor::cat(&feats, D::Minus1)?)?;
        let out = self.out.forward(&lrelu(&self.hidden.forward(&pooled)?)?)?;
        let r = 3 * ROTATION_BINS;
        Ok(QOutput {
            translation,
            rotation: out.narrow(1, 0, r)?.reshape((b, 3, ROTATION_BINS))?,
            gripper: out.narrow(1, r, 2)?,
            collision: out.narrow(1, r + 2, 2)?,
            features: Some(Features { tokens: u, pooled, voxel: vfeat, ..partial }),
        })
    }
}

/// `local_head`: the features `u [b, t, d]` of the token holding each sample's voxel `flat`
/// (C-order index into the grid), `[b, d]`.
fn target_tokens(u: &Tensor, flat: &[u32], c: &ModelConfig) -> Result<Tensor> {
    let b = u.dim(0)?;
    let t = c.tokens();
    let q = c.grid / c.patch;
    let (n, p) = (c.grid, c.patch);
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
    u.reshape((b * t, u.dim(2)?))?.index_select(&idx, 0)
}

#[derive(Debug, Clone)]
pub struct PerceiverIO {
    cfg: ModelConfig,
    embedding: Embedding,
    /// PerAct's shared latents, or SEP's skill latents (one per slot).
    latents: Latents,
    cross: Block,
    blocks: Vec<Block>,
    decoder_norm_q: LayerNorm,
    decoder_norm_ctx: LayerNorm,
    decoder: Attention,
    translation: TranslationHead,
    pooled: PooledHead,
}

/// Initialisation of the positions and latents: normal, standard deviation 0.02.
pub(crate) const INIT: candle_nn::Init = candle_nn::Init::Randn { mean: 0.0, stdev: 0.02 };

impl PerceiverIO {
    /// The model of `cfg`, with SEP's skill latents and LoRA, or C-LoRA's adapters, as `kind` says.
    pub fn new(cfg: &ModelConfig, kind: ModelKind, vb: VarBuilder) -> Result<Self> {
        let td = cfg.token_dim;
        let sep = kind == ModelKind::Sep;
        let (slots, rank) = (cfg.bank_slots, cfg.lora_rank);
        let lora_vb = vb.pp("sep.lora");
        let clora_vb = vb.pp("clora");
        let lora = |b: Block, name: &str| match kind {
            ModelKind::Sep => b.with_lora(slots, rank, lora_vb.pp(name)),
            ModelKind::CLora => b.with_clora(rank, clora_vb.pp(name)),
            ModelKind::Plain => Ok(b),
        };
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
                    .map(|h| vb.pp("sep.latents").get_with_hints(shape, &h.to_string(), INIT))
                    .collect::<Result<Vec<_>>>()?,
            )
        } else {
            Latents::Shared(vb.get_with_hints((cfg.latents, cfg.latent_dim), "latents", INIT)?)
        };
        let mut decoder = Attention::new(td, cfg.latent_dim, cfg.cross_heads, cfg.dim_head, td, vb.pp("decoder.attn"))?;
        match kind {
            ModelKind::Sep => decoder = decoder.with_lora(slots, rank, lora_vb.pp("decoder"))?,
            ModelKind::CLora => decoder = decoder.with_clora(rank, clora_vb.pp("decoder"))?,
            ModelKind::Plain => {}
        }
        let cross =
            Block::new(cfg.latent_dim, Some(td), cfg.cross_heads, cfg.dim_head, cfg.ff_mult, vb.pp("cross_attn"))?;
        Ok(PerceiverIO {
            cfg: cfg.clone(),
            embedding: Embedding::new(cfg, &vb)?,
            latents,
            cross: lora(cross, "cross_attn")?,
            blocks,
            decoder_norm_q: LayerNorm::new(td, vb.pp("decoder.norm_q"))?,
            decoder_norm_ctx: LayerNorm::new(cfg.latent_dim, vb.pp("decoder.norm_ctx"))?,
            decoder,
            translation: TranslationHead::new(cfg, &vb)?,
            pooled: PooledHead::new(cfg, &vb)?,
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

    /// [`Self::forward_with`] without lifted features (a model without `teacher_voxels`).
    pub fn forward_at(
        &self,
        voxels: &Tensor,
        proprio: &Tensor,
        lang: &Tensor,
        codes: Option<&Codes>,
        at: Option<&Tensor>,
    ) -> Result<QOutput> {
        self.forward_with(voxels, None, proprio, lang, codes, at)
    }

    /// [`Self::forward`] with the voxel (`[b]`, flat C-order index into the grid, as
    /// [`QTargets::voxel`]) whose token the pooled heads read under `local_head`: training passes
    /// the demonstrated target, as RVT does; `None` takes the translation argmax. Without
    /// `local_head`, `at` is ignored.
    /// With `teacher_voxels`, `lifted` holds the teacher's features of the batch's occupied
    /// voxels (`model::input::ModelInput::stack`).
    pub fn forward_with(
        &self,
        voxels: &Tensor,
        lifted: Option<&super::input::LiftedBatch>,
        proprio: &Tensor,
        lang: &Tensor,
        codes: Option<&Codes>,
        at: Option<&Tensor>,
    ) -> Result<QOutput> {
        let c = &self.cfg;
        let (b, ch, nx, ny, nz) = voxels.dims5()?;
        let n = c.grid;
        if ch != CHANNELS || nx != n || ny != n || nz != n {
            candle_core::bail!("voxels: got [{b}, {ch}, {nx}, {ny}, {nz}], want [b, {CHANNELS}, {n}, {n}, {n}]");
        }
        if (c.teacher_voxels > 0) != lifted.is_some() {
            candle_core::bail!(
                "teacher_voxels = {}: lifted features {}",
                c.teacher_voxels,
                if lifted.is_some() { "given to a model without them" } else { "missing" }
            );
        }
        // inputs -> tokens -> latents (cross-attention, self-attention) -> decoded tokens -> heads
        let emb = self.embedding.forward(voxels, lifted, proprio, lang)?;
        let (x, codes) = self.initial_latents(b, codes)?;
        let mut x = self.cross.forward(&x, Some(&emb.seq), codes)?;
        let mut latents = vec![x.clone()];
        for blk in &self.blocks {
            x = blk.forward(&x, None, codes)?;
            latents.push(x.clone());
        }
        // decoder back to the voxel tokens (no residual); PerAct decodes the language positions too
        // and drops them, which changes nothing else, so they are not decoded here
        let dec = self.decoder.forward_coded(
            &self.decoder_norm_q.forward(&emb.seq.narrow(1, c.lang_len, c.tokens())?)?,
            &self.decoder_norm_ctx.forward(&x)?,
            codes,
        )?;
        let tr = self.translation.forward(voxels, &emb, &dec)?;
        let partial = Features {
            vision: emb.vox_tokens.clone(),
            language: emb.lang.clone(),
            proprio: emb.proprio.clone(),
            latents,
            // filled in by the pooled head
            tokens: tr.u.clone(),
            pooled: tr.u.clone(),
            voxel: None,
        };
        self.pooled.forward(tr, &x, at, partial)
    }

    /// PerAct's shared latents, or with SEP each sample's skill latents (and the codes the LoRA
    /// of every attention block reads).
    fn initial_latents<'c>(&self, b: usize, codes: Option<&'c Codes>) -> Result<(Tensor, Option<&'c Codes>)> {
        let c = &self.cfg;
        match (&self.latents, codes) {
            (Latents::Shared(l), _) => {
                Ok((l.unsqueeze(0)?.broadcast_as((b, c.latents, c.latent_dim))?.contiguous()?, None))
            }
            (Latents::Skill(per), Some(codes)) => {
                if codes.index.dim(0)? != b {
                    candle_core::bail!("{} skill codes for a batch of {b}", codes.index.dim(0)?);
                }
                Ok((codes.gather(per)?, Some(codes)))
            }
            (Latents::Skill(_), None) => candle_core::bail!("a model with SEP needs the samples' skill codes"),
        }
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

#[cfg(test)]
#[path = "perceiver_tests.rs"]
mod tests;
