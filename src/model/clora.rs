//! C-LoRA's adapters (Smith et al., "Continual Diffusion: Continual Customization of Text-to-Image
//! Diffusion with C-LoRA", TMLR 2024), on the four projections of every attention block (encoder
//! cross-attention, the self-attention blocks, the decoder), where SEP puts its LoRA.
//!
//! Each projection `W [out, in]` carries `A [r, in]`, `B [out, r]` and an anchor `S [out, in]`;
//! its weight in the forward is `W + S + B A`. At stage `t` only this stage's `B A` trains; `S` is
//! the sum of the earlier stages' updates, `S_{t-1} = sum_{t' < t} B_{t'} A_{t'}`, which enters the
//! forward and the self-regularisation `||S (.) B A||_F^2` (C-LoRA's Eq. 4: it penalises writing to
//! the entries that earlier stages already changed). Only the sum is stored, one dense `S` a
//! projection (a variable that never trains, so checkpoints carry it), not the stages' factors.
//!
//! [`start_stage`] moves the finished stage's update into the anchor (`S += B A`), draws a new `A`
//! (Gaussian, std `1/sqrt(in)`, seeded by the run's seed, the name and the stage) and zeroes `B`:
//! the model's function is unchanged, and repeating it (a run resumed before the stage's first
//! checkpoint) changes nothing, since `B A` is then zero and `A` is drawn from the same stream.
//! The third-party implementation (bayescl) writes `|S| (.) B A`; squared element-wise under the
//! Frobenius norm, the absolute value changes nothing.

use super::init::init_values;
use candle_core::{Result, Shape, Tensor};
use candle_nn::{Init, VarBuilder, VarMap};

/// The prefix of every C-LoRA variable: `clora.<block>.<proj>.{a,b,anchor}`.
pub const PREFIX: &str = "clora.";

/// One projection's adapter.
#[derive(Debug, Clone)]
pub struct CLora {
    a: Tensor,
    b: Tensor,
    anchor: Tensor,
}

fn init_a(inp: usize) -> Init {
    Init::Randn { mean: 0.0, stdev: 1.0 / (inp as f64).sqrt() }
}

impl CLora {
    /// Variables `a` (`[rank, in]`, Gaussian with std `1/sqrt(in)`), `b` (`[out, rank]`, zero) and
    /// `anchor` (`[out, in]`, zero) under `vb`: a new model is the plain one exactly.
    pub fn new(inp: usize, out: usize, rank: usize, vb: VarBuilder) -> Result<CLora> {
        Ok(CLora {
            a: vb.get_with_hints((rank, inp), "a", init_a(inp))?,
            b: vb.get_with_hints((out, rank), "b", Init::Const(0.0))?,
            anchor: vb.get_with_hints((out, inp), "anchor", Init::Const(0.0))?,
        })
    }

    /// The projection's weight in the forward: `w + S + B A` (`[out, in]`).
    pub fn weight(&self, w: &Tensor) -> Result<Tensor> {
        (w + &self.anchor)? + self.b.matmul(&self.a)?
    }
}

/// C-LoRA on the four projections of one attention block.
#[derive(Debug, Clone)]
pub struct AttnCLora {
    pub q: CLora,
    pub k: CLora,
    pub v: CLora,
    pub o: CLora,
}

/// The (a, b, anchor) variable names of every adapter in `map`, sorted.
fn adapters(map: &VarMap) -> Vec<[String; 3]> {
    let data = map.data().lock().expect("the variable map's lock");
    let mut stems: Vec<String> = data
        .keys()
        .filter(|k| k.starts_with(PREFIX))
        .filter_map(|k| k.strip_suffix(".anchor"))
        .map(str::to_string)
        .collect();
    stems.sort();
    stems.into_iter().map(|s| [format!("{s}.a"), format!("{s}.b"), format!("{s}.anchor")]).collect()
}

/// Begin stage `stage` (after the first): `S += B A`, `A` drawn anew from (seed, name, stage),
/// `B = 0`, for every adapter of `map`. Returns the number of adapters.
pub fn start_stage(map: &VarMap, seed: u64, stage: usize) -> Result<usize> {
    let names = adapters(map);
    let data = map.data().lock().expect("the variable map's lock");
    for [a, b, s] in &names {
        let get = |n: &String| data.get(n).ok_or_else(|| candle_core::Error::Msg(format!("C-LoRA: no variable {n}")));
        let (va, vb, vs) = (get(a)?, get(b)?, get(s)?);
        let update = vb.as_tensor().matmul(va.as_tensor())?;
        vs.set(&(vs.as_tensor() + update)?)?;
        let inp = va.as_tensor().dim(1)?;
        let shape: Shape = va.as_tensor().shape().clone();
        let values = init_values(init_a(inp), &shape, seed, &format!("{a}/stage{stage}"));
        let dev = va.as_tensor().device().clone();
        va.set(&Tensor::from_vec(values, shape, &dev)?.to_dtype(va.as_tensor().dtype())?)?;
        vb.set(&vb.as_tensor().zeros_like()?)?;
    }
    Ok(names.len())
}

/// C-LoRA's self-regularisation over every adapter of `map`: `sum ||S (.) B A||_F^2`, or `None`
/// where the model has no adapters.
pub fn penalty(map: &VarMap) -> Result<Option<Tensor>> {
    let names = adapters(map);
    let data = map.data().lock().expect("the variable map's lock");
    let mut total: Option<Tensor> = None;
    for [a, b, s] in &names {
        let get = |n: &String| {
            data.get(n)
                .map(|v| v.as_tensor().clone())
                .ok_or_else(|| candle_core::Error::Msg(format!("C-LoRA: no variable {n}")))
        };
        let term = (get(s)? * get(b)?.matmul(&get(a)?)?)?.sqr()?.sum_all()?;
        total = Some(match total {
            None => term,
            Some(t) => (t + term)?,
        });
    }
    Ok(total)
}

/// The adapters' variables that train in a stage after the first (`a` and `b`; never the anchor).
pub fn trains(name: &str) -> bool {
    name.starts_with(PREFIX) && (name.ends_with(".a") || name.ends_with(".b"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    fn adapter(map: &VarMap) -> CLora {
        let vb = crate::model::init::seeded_builder(map, 0, DType::F64, &Device::Cpu);
        CLora::new(3, 2, 2, vb.pp("clora.blk.to_q")).unwrap()
    }

    fn set(map: &VarMap, name: &str, v: &[f64], shape: (usize, usize)) {
        let data = map.data().lock().unwrap();
        data[name].set(&Tensor::from_vec(v.to_vec(), shape, &Device::Cpu).unwrap()).unwrap();
    }

    fn get(map: &VarMap, name: &str) -> Vec<Vec<f64>> {
        map.data().lock().unwrap()[name].as_tensor().to_vec2().unwrap()
    }

    /// The penalty against a hand computation, the weight is `W + S + B A`, and a stage boundary
    /// moves `B A` into the anchor without changing the weight, draws a new `A`, zeroes `B`, and
    /// repeated changes nothing.
    #[test]
    fn penalty_weight_and_stage_boundary_by_hand() {
        let map = VarMap::new();
        let ad = adapter(&map);
        set(&map, "clora.blk.to_q.a", &[1.0, 0.0, 1.0, 0.0, 1.0, -1.0], (2, 3));
        set(&map, "clora.blk.to_q.b", &[1.0, 2.0, 0.0, 1.0], (2, 2));
        // B A = [[1, 2, -1], [0, 1, -1]]
        set(&map, "clora.blk.to_q.anchor", &[0.5, 0.0, 2.0, 1.0, -1.0, 0.0], (2, 3));
        // S (.) B A = [[0.5, 0, -2], [0, -1, 0]]: squares 0.25 + 4 + 1
        let p: f64 = penalty(&map).unwrap().unwrap().to_scalar().unwrap();
        assert!((p - 5.25).abs() < 1e-12, "{p}");
        let w = Tensor::from_vec(vec![1.0f64; 6], (2, 3), &Device::Cpu).unwrap();
        let eff: Vec<Vec<f64>> = ad.weight(&w).unwrap().to_vec2().unwrap();
        assert_eq!(eff, vec![vec![2.5, 3.0, 2.0], vec![2.0, 1.0, 0.0]]);
        assert_eq!(start_stage(&map, 7, 1).unwrap(), 1);
        assert_eq!(get(&map, "clora.blk.to_q.anchor"), vec![vec![1.5, 2.0, 1.0], vec![1.0, 0.0, -1.0]]);
        assert_eq!(get(&map, "clora.blk.to_q.b"), vec![vec![0.0; 2]; 2]);
        let after: Vec<Vec<f64>> = ad.weight(&w).unwrap().to_vec2().unwrap();
        assert_eq!(after, eff, "a stage boundary changes the model");
        let a1 = get(&map, "clora.blk.to_q.a");
        assert_ne!(a1, vec![vec![1.0, 0.0, 1.0], vec![0.0, 1.0, -1.0]]);
        // the penalty of a zero update is zero; the boundary again changes nothing
        let p: f64 = penalty(&map).unwrap().unwrap().to_scalar().unwrap();
        assert_eq!(p, 0.0);
        start_stage(&map, 7, 1).unwrap();
        assert_eq!(get(&map, "clora.blk.to_q.a"), a1);
        assert_eq!(get(&map, "clora.blk.to_q.anchor"), vec![vec![1.5, 2.0, 1.0], vec![1.0, 0.0, -1.0]]);
        // another stage draws another A
        start_stage(&map, 7, 2).unwrap();
        assert_ne!(get(&map, "clora.blk.to_q.a"), a1);
        assert!(penalty(&VarMap::new()).unwrap().is_none());
        assert!(trains("clora.blk.to_q.a") && trains("clora.blk.to_q.b"));
        assert!(!trains("clora.blk.to_q.anchor") && !trains("self_attn0.attn.to_q.weight"));
    }

    /// d(penalty)/d(A, B) against f64 central differences.
    #[test]
    fn penalty_gradients_are_right() {
        let map = VarMap::new();
        let _ad = adapter(&map);
        let r = |label: &str, shape: (usize, usize)| {
            let t = crate::util::randn(label, 0.0, 1.0, shape, DType::F64, &Device::Cpu).unwrap();
            t.flatten_all().unwrap().to_vec1::<f64>().unwrap()
        };
        set(&map, "clora.blk.to_q.a", &r("a", (2, 3)), (2, 3));
        set(&map, "clora.blk.to_q.b", &r("b", (2, 2)), (2, 2));
        set(&map, "clora.blk.to_q.anchor", &r("s", (2, 3)), (2, 3));
        let p = penalty(&map).unwrap().unwrap();
        let grads = p.backward().unwrap();
        for name in ["clora.blk.to_q.a", "clora.blk.to_q.b"] {
            let var = map.data().lock().unwrap()[name].clone();
            let g: Vec<f64> = grads.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let x0: Vec<f64> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            let shape = var.as_tensor().shape().clone();
            for i in 0..x0.len() {
                let at = |d: f64| {
                    let mut x = x0.clone();
                    x[i] += d;
                    var.set(&Tensor::from_vec(x, shape.clone(), &Device::Cpu).unwrap()).unwrap();
                    penalty(&map).unwrap().unwrap().to_scalar::<f64>().unwrap()
                };
                let h = 1e-5;
                let num = (at(h) - at(-h)) / (2.0 * h);
                var.set(&Tensor::from_vec(x0.clone(), shape.clone(), &Device::Cpu).unwrap()).unwrap();
                assert!((num - g[i]).abs() < 1e-6 * (1.0 + num.abs()), "{name}[{i}]: {num} vs {}", g[i]);
            }
        }
    }
}
