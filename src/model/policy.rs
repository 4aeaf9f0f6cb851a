//! The policy as training and evaluation hold it: config, variables, the PerceiverIO and (with
//! SEP) the skill bank; its forward on a batch of observations and its greedy action
//! (`model::input`). Weights are saved and loaded by name; a file from another model size is
//! refused naming the first variable that differs.

use super::init::seeded_builder;
use super::input::{greedy, Acted, ModelInput, Observation};
use super::loss::QOutput;
use super::perceiver::{ModelKind, PerceiverIO};
use super::sep::{Codes, SkillBank};
use crate::config::ModelConfig;
use crate::voxel::{ActionBins, GridSpec};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use std::collections::BTreeMap;
use std::path::Path;

pub struct Policy {
    pub cfg: ModelConfig,
    pub map: VarMap,
    pub model: PerceiverIO,
    /// What it carries beside PerAct's model.
    pub kind: ModelKind,
    /// Present exactly when the model has SEP.
    pub bank: Option<SkillBank>,
    /// SSR's NeRF head (`nerf.*`), when the run renders.
    pub ssr: Option<super::ssr::Ssr>,
    /// Where its weights live (`--device`); inputs are stacked there.
    pub device: Device,
    /// With `teacher_voxels`: the teacher whose front-camera map a closed-loop step lifts into the
    /// grid (`Policy::with_lifter`); training reads the cached maps instead.
    pub lifter: Option<std::sync::Arc<crate::teacher::cache::Teacher>>,
}

/// SEP's cosine threshold (paper: delta = 0.8).
pub const DELTA: f32 = 0.8;

impl Policy {
    /// A policy of `cfg` seeded by `seed`, on the process's device (`crate::device::current`).
    pub fn new(cfg: &ModelConfig, kind: ModelKind, seed: u64) -> candle_core::Result<Policy> {
        Policy::new_on(cfg, kind, seed, &crate::device::current())
    }

    /// [`Policy::new`] with its weights on `dev` (the same values on every device: they are drawn
    /// on the host from the seed and the names, then moved).
    pub fn new_on(cfg: &ModelConfig, kind: ModelKind, seed: u64, dev: &Device) -> candle_core::Result<Policy> {
        let map = VarMap::new();
        let model = PerceiverIO::new(cfg, kind, seeded_builder(&map, seed, DType::F32, dev))?;
        let bank = (kind == ModelKind::Sep).then(|| SkillBank::new(cfg.bank_slots, cfg.lang_dim, DELTA));
        Ok(Policy { cfg: cfg.clone(), map, model, kind, bank, ssr: None, device: dev.clone(), lifter: None })
    }

    /// Set every SEP slot's latents to the array PerAct's shared latents start from with `seed`
    /// (`[sep] latent_init = "shared"`): the values `latents` has in a plain model of that seed.
    /// For a new policy; a checkpoint's weights replace them when a run resumes.
    pub fn share_latent_init(&self, seed: u64) -> candle_core::Result<()> {
        if self.kind != ModelKind::Sep {
            candle_core::bail!("shared skill latents need SEP's model");
        }
        let shape = candle_core::Shape::from((self.cfg.latents, self.cfg.latent_dim));
        let vals = super::init::init_values(super::perceiver::INIT, &shape, seed, "latents");
        let data = self.map.data().lock().map_err(|_| candle_core::Error::Msg("variable map poisoned".into()))?;
        for h in 0..self.cfg.bank_slots {
            let name = format!("sep.latents.{h}");
            let Some(var) = data.get(&name) else { candle_core::bail!("no variable {name}") };
            let t = Tensor::from_vec(vals.clone(), shape.clone(), var.device())?.to_dtype(var.dtype())?;
            var.set(&t)?;
        }
        Ok(())
    }

    /// With `teacher_voxels`, the teacher from `cache` (fetched there when missing, hash-checked)
    /// for closed-loop steps; unchanged without.
    pub fn with_lifter(mut self, cache: &Path) -> anyhow::Result<Policy> {
        if self.cfg.teacher_voxels > 0 && self.lifter.is_none() {
            self.lifter = Some(std::sync::Arc::new(crate::teacher::cache::Teacher::load(cache)?));
        }
        Ok(self)
    }

    /// The observation of a rendered front-camera `frame` (its world `points`), with the
    /// teacher's map of it lifted in when the model takes one (`teacher_voxels`).
    pub fn observe_frame(
        &self,
        observer: &mut super::input::Observer,
        frame: &crate::sim::Frame,
        points: &[[f32; 3]],
        open_amount: f32,
        t: usize,
        lang: std::sync::Arc<crate::lang::Encoded>,
    ) -> anyhow::Result<Observation> {
        let map = self.front_map(&frame.rgb, frame.width, frame.height)?;
        let side = crate::teacher::cache::Teacher::side(frame.width);
        let lifted = map.as_deref().map(|data| super::input::FrontMap {
            data,
            dims: (crate::teacher::cache::CHANNELS, side, side),
            width: frame.width,
            height: frame.height,
        });
        observer.observe_with(points, &frame.rgb, lifted, open_amount, t, lang)
    }

    /// The teacher's map of a front image (`rgb`, `width x height`) as the observations take it
    /// (over SSR's divisor), when the model lifts one (`teacher_voxels`); `None` otherwise.
    pub fn front_map(&self, rgb: &[u8], width: usize, height: usize) -> anyhow::Result<Option<Vec<half::f16>>> {
        if self.cfg.teacher_voxels == 0 {
            return Ok(None);
        }
        let Some(t) = &self.lifter else {
            anyhow::bail!("this policy lifts the teacher's features (teacher_voxels) but was built without its teacher")
        };
        if width != height {
            anyhow::bail!("the lifted features need a square front image, got {width} x {height}");
        }
        let inv = 1.0 / crate::teacher::cache::SCALE;
        Ok(Some(t.maps(rgb, 1, width)?.into_iter().map(|x| half::f16::from_f32(x * inv)).collect()))
    }

    /// Add SSR's NeRF head of `nerf`'s sizes (its weights seeded by `seed` and their names, as
    /// every other weight), over the RLBench workspace the voxel grid covers.
    pub fn with_ssr(mut self, nerf: super::nerf::NerfConfig, seed: u64) -> anyhow::Result<Policy> {
        let bounds = GridSpec::rlbench(self.cfg.grid)?.bounds;
        let vb = seeded_builder(&self.map, seed, DType::F32, &self.device);
        self.ssr = Some(super::ssr::Ssr::new(nerf, &self.cfg, bounds, vb.pp("nerf"))?);
        Ok(self)
    }

    /// The heads' logits for a batch; `codes` route it with SEP; `at` (`[b]`, flat voxel index) is
    /// the voxel whose token the `local_head` heads read (training passes the target; `None`
    /// takes the translation argmax).
    pub fn forward(&self, x: &ModelInput, codes: Option<&Codes>, at: Option<&Tensor>) -> candle_core::Result<QOutput> {
        self.model.forward_with(&x.voxels, x.lifted.as_ref(), &x.proprio, &x.lang, codes, at)
    }

    /// The greedy action for one observation, routed to SEP's `slot` (ignored without SEP).
    pub fn act(&self, obs: &Observation, slot: Option<usize>) -> anyhow::Result<Acted> {
        let dev = self.device.clone();
        let x = ModelInput::stack(std::iter::once(obs), &self.cfg, &dev)?;
        let codes = slot.map(|h| Codes::new(&[h], &dev)).transpose()?;
        let out = self.forward(&x, codes.as_ref(), None)?;
        let discrete = greedy(&out, self.cfg.action_grid())?.remove(0);
        let bins = ActionBins::new(GridSpec::rlbench(self.cfg.action_grid())?);
        Ok(Acted { discrete, action: bins.continuous(&discrete) })
    }

    /// Variables sorted by name.
    pub fn vars(&self) -> Vec<(String, candle_core::Var)> {
        let mut v: Vec<_> = self.map.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    pub fn total_params(&self) -> usize {
        self.vars().iter().map(|(_, v)| v.as_tensor().elem_count()).sum()
    }

    /// Every weight as a safetensors map (names sorted by the writer).
    pub fn tensors(&self) -> BTreeMap<String, Tensor> {
        self.vars().into_iter().map(|(k, v)| (k, v.as_tensor().clone())).collect()
    }

    /// Fill the weights from `tensors`: every variable must be there with its shape, and nothing
    /// else may be. Nothing is written unless all of them match.
    pub fn load_tensors(&self, tensors: &BTreeMap<String, Tensor>, origin: &Path) -> anyhow::Result<()> {
        let vars = self.vars();
        for (name, var) in &vars {
            match tensors.get(name) {
                None => anyhow::bail!(
                    "{}: no weight {name}: the checkpoint is of another model (size or SEP) than this run's",
                    origin.display()
                ),
                Some(t) if t.shape() != var.as_tensor().shape() => anyhow::bail!(
                    "{}: weight {name} has shape {:?}, this run's model has {:?}: the checkpoint is of another model size",
                    origin.display(),
                    t.dims(),
                    var.as_tensor().dims()
                ),
                _ => {}
            }
        }
        if let Some(extra) = tensors.keys().find(|k| !vars.iter().any(|(n, _)| n == *k)) {
            anyhow::bail!(
                "{}: weight {extra} is not in this run's model: the checkpoint is of another model",
                origin.display()
            );
        }
        for (name, var) in &vars {
            var.set(&tensors[name].to_dtype(DType::F32)?.to_device(&self.device)?)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `[sep] latent_init = "shared"`: every slot's latents start as the plain model's shared
    /// latents of the same seed, and nothing else moves; the default keeps one draw per slot.
    #[test]
    fn shared_latent_init_gives_every_slot_peracts_latents() {
        let cfg = ModelConfig::tiny();
        let get = |p: &Policy, name: &str| -> Vec<f32> {
            let vars = p.vars();
            let v = &vars.iter().find(|(n, _)| n == name).unwrap().1;
            v.as_tensor().flatten_all().unwrap().to_vec1().unwrap()
        };
        let plain = Policy::new(&cfg, ModelKind::Plain, 5).unwrap();
        let own = Policy::new(&cfg, ModelKind::Sep, 5).unwrap();
        let shared = Policy::new(&cfg, ModelKind::Sep, 5).unwrap();
        shared.share_latent_init(5).unwrap();
        let peract = get(&plain, "latents");
        assert!(peract.iter().any(|&x| x != 0.0));
        assert_ne!(get(&own, "sep.latents.0"), get(&own, "sep.latents.1"));
        assert_ne!(get(&own, "sep.latents.0"), peract);
        for h in 0..cfg.bank_slots {
            assert_eq!(get(&shared, &format!("sep.latents.{h}")), peract, "slot {h}");
        }
        for (name, _) in own.vars() {
            if !name.starts_with("sep.latents.") {
                assert_eq!(get(&own, &name), get(&shared, &name), "{name}");
            }
        }
        // another seed, another array
        let other = Policy::new(&cfg, ModelKind::Sep, 6).unwrap();
        other.share_latent_init(6).unwrap();
        assert_ne!(get(&other, "sep.latents.0"), peract);
        assert!(plain.share_latent_init(5).is_err());
    }

    #[test]
    fn seeded_policies_are_identical() {
        let cfg = ModelConfig::tiny();
        let a = Policy::new(&cfg, ModelKind::Sep, 7).unwrap();
        let b = Policy::new(&cfg, ModelKind::Sep, 7).unwrap();
        for ((n1, v1), (n2, v2)) in a.vars().iter().zip(b.vars()) {
            assert_eq!(n1, &n2);
            let x: Vec<f32> = v1.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            let y: Vec<f32> = v2.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            assert_eq!(x, y, "{n1}");
        }
    }

    /// SSR's rendering loss reaches the policy's encoder (the patch embedding and the per-voxel
    /// convolution, both of whose features the head samples) and the head, and nothing of the
    /// trunk or the Q heads.
    #[test]
    fn ssr_gradients_reach_the_encoder() {
        use crate::model::render::{Rays, View};
        let cfg = ModelConfig { voxel_conv: 4, ..ModelConfig::tiny() };
        let nerf = crate::model::nerf::NerfConfig {
            width: 8,
            blocks: 2,
            combine: 1,
            freqs: 2,
            freq_factor: 1.5,
            semantic: 2,
            samples: 6,
        };
        let p = Policy::new(&cfg, ModelKind::Plain, 3).unwrap().with_ssr(nerf, 3).unwrap();
        let samples = crate::train::data::synthetic_samples(cfg.grid, cfg.lang_len, 2);
        let dev = Device::Cpu;
        let x = ModelInput::stack(samples.iter().map(|s| &s.obs), &cfg, &dev).unwrap();
        let out = p.forward(&x, None, None).unwrap();
        let feats = out.features.as_ref().unwrap();
        // a camera at (2, 0, 1.1) looking down -x into the workspace
        let view = View {
            k: [20.0, 0.0, 8.0, 0.0, 20.0, 8.0, 0.0, 0.0, 1.0],
            c2w: [0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 2.0, 0.0, 1.1, 1.0],
        };
        let mut rays = Rays::new(6);
        for (i, uv) in [(3usize, 4usize), (8, 8), (12, 2)].iter().enumerate() {
            assert!(rays.push(&view, *uv, i % 2, &GridSpec::rlbench(cfg.grid).unwrap().bounds, None));
        }
        let r = p.ssr.as_ref().unwrap().render(feats, &rays, [0.1, 0.2, 0.3]).unwrap();
        assert_eq!(r.rgb.dims(), &[3, 3]);
        assert_eq!(r.semantic.dims(), &[3, 2]);
        let grads = (r.rgb.sum_all().unwrap() + r.semantic.sum_all().unwrap()).unwrap().backward().unwrap();
        let has = |n: &str| {
            let v = p.vars().into_iter().find(|(k, _)| k == n).unwrap_or_else(|| panic!("no variable {n}")).1;
            grads
                .get(v.as_tensor())
                .is_some_and(|g| g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0)
        };
        assert!(
            has("patch.weight") && has("skip.conv.weight") && has("nerf.lin_in.weight") && has("nerf.lin_z0.weight")
        );
        assert!(!has("self_attn0.attn.to_q.weight") && !has("pooled.out.weight"));
    }

    #[test]
    fn weights_of_another_size_are_refused_before_anything_is_written() {
        let tiny = ModelConfig::tiny();
        let a = Policy::new(&tiny, ModelKind::Plain, 1).unwrap();
        let mut other = tiny.clone();
        other.latent_dim = 24;
        let b = Policy::new(&other, ModelKind::Plain, 2).unwrap();
        let before = a.tensors();
        let err = a.load_tensors(&b.tensors(), Path::new("ck/model.safetensors")).unwrap_err().to_string();
        assert!(err.contains("ck/model.safetensors") && err.contains("another model size"), "{err}");
        let now = a.tensors();
        for (k, t) in &before {
            let x: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            let y: Vec<f32> = now[k].flatten_all().unwrap().to_vec1().unwrap();
            assert_eq!(x, y);
        }
        let sep = Policy::new(&tiny, ModelKind::Sep, 1).unwrap();
        let err = a.load_tensors(&sep.tensors(), Path::new("x")).unwrap_err().to_string();
        assert!(err.contains("another model"), "{err}");
    }
}
