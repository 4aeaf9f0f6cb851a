//! Layers built from candle's basic ops, so that autograd reaches every parameter.
//!
//! candle's fused `LayerNorm`/`layer_norm`/`rms_norm` and `softmax_last_dim` return no gradient
//! (stack-notes: they use `apply_op*_no_bwd`, and `backward()` raises nothing), so the norm here
//! and attention's softmax are our fused kernels with their own backward (`src/kernels/`), and a
//! finite-difference test in f64 covers every layer.

use super::clora::{AttnCLora, CLora};
use super::sep::{AttnLora, Codes, Lora};
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

/// A linear layer (`weight [out, in]`, optional `bias [out]`, candle's initialisation and names):
/// leading dims are flattened into one matmul, and the bias is added by the fused op.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// A bias-free layer over a given weight (e.g. stacked projections).
    pub fn from_weight(weight: Tensor) -> Linear {
        Linear { weight, bias: None }
    }
}

pub fn linear(inp: usize, out: usize, vb: VarBuilder) -> Result<Linear> {
    let l = candle_nn::linear(inp, out, vb)?;
    Ok(Linear { weight: l.weight().clone(), bias: l.bias().cloned() })
}

pub fn linear_no_bias(inp: usize, out: usize, vb: VarBuilder) -> Result<Linear> {
    let l = candle_nn::linear_no_bias(inp, out, vb)?;
    Ok(Linear { weight: l.weight().clone(), bias: None })
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let k = *dims.last().ok_or_else(|| candle_core::Error::Msg("linear of a scalar".into()))?;
        let rows = x.elem_count() / k.max(1);
        let y = crate::device::matmul(&x.contiguous()?.reshape((rows, k))?, &self.weight.t()?)?;
        let y = match &self.bias {
            Some(b) => crate::kernels::add_bias(&y, b)?,
            None => y,
        };
        let mut out = dims;
        *out.last_mut().expect("rank >= 1") = self.weight.dim(0)?;
        y.reshape(out)
    }
}

/// LayerNorm over the last dimension: `(x - mean) / sqrt(var + eps) * weight + bias`.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    pub fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.0))?;
        Ok(LayerNorm { weight, bias, eps: 1e-5 })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        crate::kernels::layer_norm(x, &self.weight, &self.bias, self.eps)
    }
}

/// `Linear(dim -> 2 * hidden)`, then `a * gelu(g)` on the two halves (PerceiverIO's GEGLU).
pub fn geglu(x: &Tensor) -> Result<Tensor> {
    crate::kernels::geglu(x)
}

/// The feed-forward block: Linear -> GEGLU -> Linear.
#[derive(Debug, Clone)]
pub struct FeedForward {
    up: Linear,
    down: Linear,
}

impl FeedForward {
    pub fn new(dim: usize, mult: usize, vb: VarBuilder) -> Result<Self> {
        Ok(FeedForward { up: linear(dim, dim * mult * 2, vb.pp("up"))?, down: linear(dim * mult, dim, vb.pp("down"))? })
    }
}

impl Module for FeedForward {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.down.forward(&geglu(&self.up.forward(x)?)?)
    }
}

/// Multi-head attention of `queries` `[b, n, q_dim]` over `context` `[b, m, c_dim]`.
#[derive(Debug, Clone)]
pub struct Attention {
    to_q: Linear,
    to_k: Linear,
    to_v: Linear,
    to_out: Linear,
    heads: usize,
    dim_head: usize,
    lora: Option<AttnLora>,
    clora: Option<AttnCLora>,
}

impl Attention {
    pub fn new(
        q_dim: usize,
        c_dim: usize,
        heads: usize,
        dim_head: usize,
        out_dim: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let inner = heads * dim_head;
        Ok(Attention {
            to_q: linear_no_bias(q_dim, inner, vb.pp("to_q"))?,
            to_k: linear_no_bias(c_dim, inner, vb.pp("to_k"))?,
            to_v: linear_no_bias(c_dim, inner, vb.pp("to_v"))?,
            to_out: linear(inner, out_dim, vb.pp("to_out"))?,
            heads,
            dim_head,
            lora: None,
            clora: None,
        })
    }

    /// Add C-LoRA's adapters (rank `rank`) on `W_q, W_k, W_v, W_o`, under `vb` (`model::clora`).
    pub fn with_clora(mut self, rank: usize, vb: VarBuilder) -> Result<Self> {
        let (q_dim, c_dim) = (self.to_q.weight().dim(1)?, self.to_k.weight().dim(1)?);
        let inner = self.heads * self.dim_head;
        let out = self.to_out.weight().dim(0)?;
        self.clora = Some(AttnCLora {
            q: CLora::new(q_dim, inner, rank, vb.pp("to_q"))?,
            k: CLora::new(c_dim, inner, rank, vb.pp("to_k"))?,
            v: CLora::new(c_dim, inner, rank, vb.pp("to_v"))?,
            o: CLora::new(inner, out, rank, vb.pp("to_out"))?,
        });
        Ok(self)
    }

    /// A projection as the forward uses it: with C-LoRA, its weight is `W + S + B A`.
    fn effective(&self, lin: &Linear, pick: fn(&AttnCLora) -> &CLora) -> Result<Linear> {
        match &self.clora {
            Some(c) => Ok(Linear { weight: pick(c).weight(lin.weight())?, bias: lin.bias.clone() }),
            None => Ok(lin.clone()),
        }
    }

    /// Add SEP's skill-specific LoRA (`slots` of rank `rank`) on `W_q, W_k, W_v, W_o`, under `vb`.
    pub fn with_lora(mut self, slots: usize, rank: usize, vb: VarBuilder) -> Result<Self> {
        let (q_dim, c_dim) = (self.to_q.weight().dim(1)?, self.to_k.weight().dim(1)?);
        let inner = self.heads * self.dim_head;
        let out = self.to_out.weight().dim(0)?;
        self.lora = Some(AttnLora {
            q: Lora::new(slots, q_dim, inner, rank, vb.pp("to_q"))?,
            k: Lora::new(slots, c_dim, inner, rank, vb.pp("to_k"))?,
            v: Lora::new(slots, c_dim, inner, rank, vb.pp("to_v"))?,
            o: Lora::new(slots, inner, out, rank, vb.pp("to_out"))?,
        });
        Ok(self)
    }

    /// `[b, n, q_dim]` x `[b, m, c_dim]` -> `[b, n, out_dim]`.
    pub fn forward(&self, queries: &Tensor, context: &Tensor) -> Result<Tensor> {
        self.forward_coded(queries, context, None)
    }

    /// As [`Attention::forward`], adding each sample's skill LoRA when `codes` is given (Eq. 14).
    pub fn forward_coded(&self, queries: &Tensor, context: &Tensor, codes: Option<&Codes>) -> Result<Tensor> {
        let lora = match (&self.lora, codes) {
            (Some(l), Some(c)) => Some((l, c)),
            _ => None,
        };
        let proj = |lin: &Linear, x: &Tensor, pick: fn(&AttnLora) -> &Lora| -> Result<Tensor> {
            let y = lin.forward(x)?;
            match lora {
                Some((l, c)) => y + pick(l).forward(x, c)?,
                None => Ok(y),
            }
        };
        let (b, _, _) = queries.dims3()?;
        let (b2, _, _) = context.dims3()?;
        if b != b2 {
            candle_core::bail!("attention: batch {b} of queries vs {b2} of context");
        }
        let (h, d) = (self.heads, self.dim_head);
        let to_q = self.effective(&self.to_q, |c| &c.q)?;
        let to_k = self.effective(&self.to_k, |c| &c.k)?;
        let to_v = self.effective(&self.to_v, |c| &c.v)?;
        // q, k and v (k and v in cross-attention) in one matmul over the stacked weights: one
        // pass over the input and one gradient into it; the fused attention reads the heads in
        // place from the stacked projection (`attn.rs`). SEP's LoRA adds to the stacked columns.
        let out = if queries.id() == context.id() {
            let w = Tensor::cat(&[to_q.weight(), to_k.weight(), to_v.weight()], 0)?;
            let mut qkv = Linear::from_weight(w).forward(queries)?;
            if let Some((l, c)) = lora {
                let delta =
                    Tensor::cat(&[l.q.forward(queries, c)?, l.k.forward(queries, c)?, l.v.forward(queries, c)?], 2)?;
                qkv = (qkv + delta)?;
            }
            super::attn::self_attention(&qkv, h, d)?
        } else {
            let w = Tensor::cat(&[to_k.weight(), to_v.weight()], 0)?;
            let mut kv = Linear::from_weight(w).forward(context)?;
            if let Some((l, c)) = lora {
                kv = (kv + Tensor::cat(&[l.k.forward(context, c)?, l.v.forward(context, c)?], 2)?)?;
            }
            super::attn::cross_attention(&proj(&to_q, queries, |l| &l.q)?, &kv, h, d)?
        };
        proj(&self.effective(&self.to_out, |c| &c.o)?, &out, |l| &l.o)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};
    use candle_nn::VarMap;

    /// Check d(loss)/d(every variable and the input) against central differences in f64, where
    /// loss = sum(f(x) * w) for a fixed random `w`.
    fn grad_check(build: &dyn Fn(VarBuilder) -> Result<Box<dyn Fn(&Tensor) -> Result<Tensor>>>, input_shape: &[usize]) {
        let dev = Device::Cpu;
        let map = VarMap::new();
        let vb = crate::model::init::seeded_builder(&map, 0, DType::F64, &dev);
        let f = build(vb).unwrap();
        // move every variable off its initial value (LoRA's B starts at zero, LayerNorm at 1 and 0),
        // so that no gradient is checked only where it is trivially zero
        for var in map.all_vars() {
            let t = var.as_tensor();
            var.set(
                &(t + crate::util::randn("layers.rs:219", 0.0, 0.3, t.shape(), candle_core::DType::F64, &dev).unwrap())
                    .unwrap(),
            )
            .unwrap();
        }
        let x = Var::from_tensor(
            &crate::util::randn("layers.rs:221", 0.0, 1.0, input_shape, candle_core::DType::F64, &dev).unwrap(),
        )
        .unwrap();
        let y = f(x.as_tensor()).unwrap();
        let w = crate::util::randn("layers.rs:223", 0.0, 1.0, y.shape(), candle_core::DType::F64, &dev).unwrap();
        let loss_of = |f: &dyn Fn(&Tensor) -> Result<Tensor>, x: &Tensor| -> f64 {
            f(x).unwrap().mul(&w).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()
        };
        let loss = y.mul(&w).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let mut vars: Vec<(String, Var)> =
            map.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        vars.push(("input".to_string(), x.clone()));
        let h = 1e-6;
        for (name, var) in &vars {
            let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{name}: no gradient at all"));
            let g: Vec<f64> = g.flatten_all().unwrap().to_vec1().unwrap();
            let base: Vec<f64> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            // a handful of entries per tensor keeps the test fast
            for i in (0..base.len()).step_by((base.len() / 5).max(1)) {
                let mut plus = base.clone();
                plus[i] += h;
                let mut minus = base.clone();
                minus[i] -= h;
                let shape = var.as_tensor().shape().clone();
                var.set(&Tensor::from_vec(plus, shape.clone(), &dev).unwrap()).unwrap();
                let lp = loss_of(&*f, x.as_tensor());
                var.set(&Tensor::from_vec(minus, shape.clone(), &dev).unwrap()).unwrap();
                let lm = loss_of(&*f, x.as_tensor());
                var.set(&Tensor::from_vec(base.clone(), shape, &dev).unwrap()).unwrap();
                let numeric = (lp - lm) / (2.0 * h);
                let err = (numeric - g[i]).abs() / (1.0 + numeric.abs());
                assert!(err < 1e-6, "{name}[{i}]: autograd {} vs finite difference {numeric}", g[i]);
            }
        }
    }

    #[test]
    fn layer_norm_gradients_are_right() {
        grad_check(
            &|vb| {
                let ln = LayerNorm::new(6, vb)?;
                // move weight and bias off their initial values so both matter
                Ok(Box::new(move |x: &Tensor| ln.forward(&(x * 1.5)?)))
            },
            &[2, 3, 6],
        );
    }

    #[test]
    fn fused_softmax_and_geglu_gradients_are_right() {
        grad_check(&|_vb| Ok(Box::new(|x: &Tensor| crate::kernels::softmax_last(&(x * 3.0)?))), &[2, 3, 5]);
        grad_check(&|_vb| Ok(Box::new(|x: &Tensor| crate::kernels::geglu(&(x * 2.0)?))), &[2, 3, 8]);
    }

    #[test]
    fn linear_with_fused_bias_gradients_are_right() {
        grad_check(
            &|vb| {
                let l = linear(4, 3, vb)?;
                Ok(Box::new(move |x: &Tensor| l.forward(x)))
            },
            &[2, 5, 4],
        );
    }

    #[test]
    fn feed_forward_gradients_are_right() {
        grad_check(
            &|vb| {
                let ff = FeedForward::new(4, 2, vb)?;
                Ok(Box::new(move |x: &Tensor| ff.forward(x)))
            },
            &[2, 3, 4],
        );
    }

    #[test]
    fn attention_gradients_are_right() {
        grad_check(
            &|vb| {
                let ctx =
                    crate::util::randn("layers.rs:301", 0.0, 1.0, (2, 5, 3), candle_core::DType::F64, &Device::Cpu)?;
                let att = Attention::new(4, 3, 2, 3, 4, vb)?;
                Ok(Box::new(move |x: &Tensor| att.forward(x, &ctx)))
            },
            &[2, 3, 4],
        );
    }

    #[test]
    fn self_attention_gradients_are_right() {
        grad_check(
            &|vb| {
                let att = Attention::new(4, 4, 2, 3, 4, vb.pp("att"))?.with_lora(2, 2, vb.pp("lora"))?;
                let codes = Codes::new(&[0, 1], &Device::Cpu)?;
                Ok(Box::new(move |x: &Tensor| att.forward_coded(x, x, Some(&codes))))
            },
            &[2, 3, 4],
        );
    }

    #[test]
    fn lora_attention_gradients_are_right() {
        grad_check(
            &|vb| {
                let ctx =
                    crate::util::randn("layers.rs:325", 0.0, 1.0, (2, 5, 3), candle_core::DType::F64, &Device::Cpu)?;
                let att = Attention::new(4, 3, 2, 3, 4, vb.pp("att"))?.with_lora(2, 2, vb.pp("lora"))?;
                let codes = Codes::new(&[1, 0], &Device::Cpu)?;
                Ok(Box::new(move |x: &Tensor| att.forward_coded(x, &ctx, Some(&codes))))
            },
            &[2, 3, 4],
        );
    }

    /// C-LoRA's `W + S + B A` on every projection, self- and cross-attention (the check moves `B`
    /// and the anchor off zero, so every term is exercised).
    #[test]
    fn clora_attention_gradients_are_right() {
        grad_check(
            &|vb| {
                let att = Attention::new(4, 4, 2, 3, 4, vb.pp("att"))?.with_clora(2, vb.pp("clora.att"))?;
                Ok(Box::new(move |x: &Tensor| att.forward(x, x)))
            },
            &[2, 3, 4],
        );
        grad_check(
            &|vb| {
                let ctx =
                    crate::util::randn("layers.rs:clora", 0.0, 1.0, (2, 5, 3), candle_core::DType::F64, &Device::Cpu)?;
                let att = Attention::new(4, 3, 2, 3, 4, vb.pp("att"))?.with_clora(2, vb.pp("clora.att"))?;
                Ok(Box::new(move |x: &Tensor| att.forward(x, &ctx)))
            },
            &[2, 3, 4],
        );
    }

    #[test]
    fn fused_voxel_skip_gradients_are_right() {
        // all three inputs: the voxels (as the input), [w | b] and the gate as variables
        grad_check(
            &|vb| {
                let wb = vb.get_with_hints((4, 5), "wb", candle_nn::Init::Randn { mean: 0.0, stdev: 1.0 })?;
                let g = vb.get_with_hints((6, 4), "g", candle_nn::Init::Randn { mean: 0.0, stdev: 1.0 })?;
                Ok(Box::new(move |x: &Tensor| crate::kernels::voxel_skip(x, &wb, &g, 0.02)))
            },
            &[6, 7, 4],
        );
    }

    /// The vendored candle-core's backward (`GradStore::accumulate`) stores a first gradient as it
    /// is and makes strided ones contiguous: a variable reached through a transpose, a broadcast,
    /// a gather (whose backward scatter-adds into the sum) and twice directly still gets the sum
    /// of all its paths' gradients.
    #[test]
    fn backward_sums_every_path_including_strided_ones() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::new(&[[1.0f64, 2.0, 3.0], [4.0, 5.0, 6.0]], &dev).unwrap()).unwrap();
        let xt = x.as_tensor();
        let w = Tensor::new(&[[1.0f64, -1.0], [0.5, 2.0], [3.0, 0.0]], &dev).unwrap();
        // sum(x^T^T w) + sum(2 x) + sum(x * x) + sum(gather rows [1, 1] of x) + sum(broadcast of x's row 0)
        let idx = Tensor::new(&[1u32, 1], &dev).unwrap();
        let row0 = xt.narrow(0, 0, 1).unwrap().broadcast_as((4, 3)).unwrap();
        let loss = (xt.t().unwrap().t().unwrap().matmul(&w).unwrap().sum_all().unwrap()
            + (xt * 2.0).unwrap().sum_all().unwrap()
            + xt.sqr().unwrap().sum_all().unwrap()
            + xt.index_select(&idx, 0).unwrap().sum_all().unwrap()
            + row0.sum_all().unwrap())
        .unwrap();
        let g: Vec<Vec<f64>> = loss.backward().unwrap().get(xt).unwrap().to_vec2().unwrap();
        let x0: Vec<Vec<f64>> = xt.to_vec2().unwrap();
        for i in 0..2 {
            for j in 0..3 {
                let want = (w.get(j).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap())
                    + 2.0
                    + 2.0 * x0[i][j]
                    + if i == 1 { 2.0 } else { 0.0 }
                    + if i == 0 { 4.0 } else { 0.0 };
                assert!((g[i][j] - want).abs() < 1e-12, "d/dx[{i}][{j}] = {} want {want}", g[i][j]);
            }
        }
    }

    /// Why `LayerNorm` is ours: candle's fused one gives its weight no gradient, silently.
    #[test]
    fn candle_fused_layer_norm_drops_gradients() {
        let dev = Device::Cpu;
        let map = VarMap::new();
        // (the fused kernel has no f64 path: f32)
        let vb = VarBuilder::from_varmap(&map, DType::F32, &dev);
        let ln = candle_nn::layer_norm(6, 1e-5, vb.pp("ln")).unwrap();
        let x = crate::util::randn("layers.rs:388", 0.0, 1.0, (2, 6), candle_core::DType::F32, &dev).unwrap();
        let loss = ln.forward(&x).unwrap().mul(&x).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let vars = map.all_vars();
        let reached = vars.iter().filter(|v| grads.get(v.as_tensor()).is_some()).count();
        assert_eq!(reached, 0, "candle's fused LayerNorm now passes gradients: ours may be retired");
    }

    #[test]
    fn layer_norm_normalises() {
        let dev = Device::Cpu;
        let map = VarMap::new();
        let ln = LayerNorm::new(4, VarBuilder::from_varmap(&map, DType::F32, &dev)).unwrap();
        let x = Tensor::new(&[[1.0f32, 2.0, 3.0, 4.0]], &dev).unwrap();
        let y: Vec<f32> = ln.forward(&x).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        // (x - 2.5) / sqrt(1.25 + 1e-5)
        let want = [-1.341635, -0.447212, 0.447212, 1.341635];
        for (a, b) in y.iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{y:?}");
        }
    }
}
