//! Seeded initialisation. candle's CPU device draws from an unseeded thread RNG, so a model built
//! with `VarBuilder::from_varmap` differs on every run. [`SeededVars`] is a `VarBuilder` backend
//! that creates each variable from a ChaCha8 stream keyed by (seed, variable name), following the
//! same `Init` rules as candle (Kaiming, uniform, normal, constant): the weights depend on the seed
//! and the name only, not on build order or threads.

use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::{Init, VarBuilder, VarMap};
use rand::Rng;

pub struct SeededVars {
    pub map: VarMap,
    pub seed: u64,
}

fn normal(rng: &mut rand_chacha::ChaCha8Rng) -> f64 {
    // Box-Muller on (0, 1]
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

/// Values of `init` for `shape`, from the stream of (seed, name).
pub fn init_values(init: Init, shape: &Shape, seed: u64, name: &str) -> Vec<f64> {
    let n = shape.elem_count();
    let mut rng = crate::util::rng_for(seed, &format!("init/{name}"));
    match init {
        Init::Const(c) => vec![c; n],
        Init::Uniform { lo, up } => (0..n).map(|_| rng.random_range(lo..up)).collect(),
        Init::Randn { mean, stdev } => (0..n).map(|_| mean + stdev * normal(&mut rng)).collect(),
        Init::Kaiming { dist, fan, non_linearity } => {
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                candle_nn::init::NormalOrUniform::Uniform => {
                    let b = 3f64.sqrt() * std;
                    (0..n).map(|_| rng.random_range(-b..b)).collect()
                }
                candle_nn::init::NormalOrUniform::Normal => (0..n).map(|_| std * normal(&mut rng)).collect(),
            }
        }
    }
}

impl candle_nn::var_builder::SimpleBackend for SeededVars {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let mut data = self.map.data().lock().map_err(|_| candle_core::Error::Msg("variable map poisoned".into()))?;
        if let Some(v) = data.get(name) {
            if v.shape() != &s {
                candle_core::bail!("variable {name}: shape {:?} exists, {:?} asked", v.shape(), s);
            }
            return Ok(v.as_tensor().clone());
        }
        let vals = init_values(h, &s, self.seed, name);
        let t = Tensor::from_vec(vals, s, dev)?.to_dtype(dtype)?;
        let var = Var::from_tensor(&t)?;
        let out = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(out)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("variable {name}: a seeded map creates variables only with a shape")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.map.data().lock().map(|d| d.contains_key(name)).unwrap_or(false)
    }
}

/// A `VarBuilder` that fills `map` with seeded variables.
pub fn seeded_builder(map: &VarMap, seed: u64, dtype: DType, dev: &Device) -> VarBuilder<'static> {
    VarBuilder::from_backend(Box::new(SeededVars { map: map.clone(), seed }), dtype, dev.clone())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_bits_other_seed_other_bits() {
        let dev = Device::Cpu;
        let build = |seed| {
            let map = VarMap::new();
            let vb = seeded_builder(&map, seed, DType::F32, &dev);
            candle_nn::linear(8, 4, vb.pp("l")).unwrap();
            let w: Vec<f32> =
                map.data().lock().unwrap()["l.weight"].as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            w
        };
        assert_eq!(build(1), build(1));
        assert_ne!(build(1), build(2));
        // Kaiming normal with fan-in 8: std 1/sqrt(8) (candle's default gain for linear is 1)
        let w = build(3);
        let var = w.iter().map(|x| x * x).sum::<f32>() / w.len() as f32;
        assert!(var > 0.03 && var < 0.3, "{var}");
    }
}
