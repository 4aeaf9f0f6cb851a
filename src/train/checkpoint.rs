//! Checkpoints: a directory `checkpoints/stage{m}-iter{i:07}/` holding `model.safetensors`
//! (every weight), `optimizer.safetensors` (LAMB's moments, `m/<name>` and `v/<name>`) and
//! `state.json` (format, model config, stage, iteration, optimiser steps, skill bank, anything the
//! loop needs to continue). It is written under a temporary name and renamed, then
//! `checkpoints/LATEST` is replaced atomically: a run killed at any moment leaves the previous
//! checkpoint whole.

use crate::config::ModelConfig;
use crate::model::perceiver::ModelKind;
use crate::model::policy::Policy;
use crate::model::sep::SkillBank;
use crate::train::lamb::{Lamb, LambConfig};
use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub const FORMAT: &str = "nbagent-checkpoint-1";

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct State {
    pub format: String,
    pub setting: String,
    pub method: String,
    pub model: ModelConfig,
    pub sep: bool,
    /// The model carries C-LoRA's adapters (absent in checkpoints written before C-LoRA).
    #[serde(default)]
    pub clora: bool,
    /// SSR's NeRF head, when the run renders (absent before SSR).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ssr: Option<crate::model::nerf::NerfConfig>,
    /// Stage index (0-based) and iterations done in it.
    pub stage: usize,
    pub iteration: u64,
    /// The stage is finished (trained, and what follows training, e.g. the memory update, done).
    pub stage_done: bool,
    pub optimizer_steps: u64,
    pub lamb: LambConfig,
    pub bank: Option<SkillBank>,
    /// Seconds of training so far (all stages).
    pub train_seconds: f64,
    /// Free-form state of the loop (memory, strategy, stage timings), kept as JSON.
    #[serde(default)]
    pub extra: serde_json::Value,
}

impl State {
    /// What the checkpoint's model carries beside PerAct's.
    pub fn kind(&self) -> ModelKind {
        match (self.sep, self.clora) {
            (true, _) => ModelKind::Sep,
            (false, true) => ModelKind::CLora,
            (false, false) => ModelKind::Plain,
        }
    }
}

pub fn dir_name(stage: usize, iteration: u64) -> String {
    format!("stage{stage}-iter{iteration:07}")
}

/// Which checkpoints a run keeps (`--keep-checkpoints`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Keep {
    /// Every checkpoint written (every `checkpoint_every` iterations and each stage's end).
    #[default]
    All,
    /// Each finished stage's final checkpoint and the newest one of the stage in progress: what
    /// `--resume`, `eval --run` and a shared first stage read. An older checkpoint of the stage in
    /// progress is removed once a newer one is whole and LATEST names it.
    StageEnds,
}

/// (stage, iteration) of a checkpoint directory's name, `None` for any other name.
pub fn parse_dir_name(name: &str) -> Option<(usize, u64)> {
    let (s, i) = name.strip_prefix("stage")?.split_once("-iter")?;
    let ok = |x: &str| !x.is_empty() && x.bytes().all(|b| b.is_ascii_digit());
    if !(ok(s) && ok(i)) {
        return None;
    }
    Some((s.parse().ok()?, i.parse().ok()?))
}

/// Remove every checkpoint of `stage` but the one at `keep` (moved aside first, so a kill leaves
/// only a `.trash-` entry that [`clean_stale`] removes). Other stages' checkpoints are not touched.
/// Returns how many were removed.
pub fn prune_stage(root: &Path, stage: usize, keep: u64) -> Result<usize> {
    let ck = root.join("checkpoints");
    let mut n = 0;
    let Ok(entries) = std::fs::read_dir(&ck) else { return Ok(0) };
    let mut doomed: Vec<String> = entries
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|name| matches!(parse_dir_name(name), Some((s, i)) if s == stage && i != keep))
        .collect();
    doomed.sort();
    for name in doomed {
        let aside = ck.join(format!(".{name}.trash-{}", std::process::id()));
        std::fs::rename(ck.join(&name), &aside).with_context(|| format!("cannot move {name} aside"))?;
        std::fs::remove_dir_all(&aside).with_context(|| format!("cannot remove {}", aside.display()))?;
        n += 1;
    }
    Ok(n)
}

/// The checkpoint directory of (stage, iteration) in run directory `root`.
pub fn stage_dir(root: &Path, stage: usize, iteration: u64) -> PathBuf {
    root.join("checkpoints").join(dir_name(stage, iteration))
}

fn safetensors_bytes(map: &BTreeMap<String, Tensor>) -> Result<Vec<u8>> {
    let data: Vec<(String, Tensor)> = map.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    let mut views = Vec::with_capacity(data.len());
    let mut owned: Vec<(String, Vec<u8>, Vec<usize>)> = Vec::with_capacity(data.len());
    for (k, t) in &data {
        let v: Vec<f32> = t.flatten_all()?.to_vec1()?;
        let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        owned.push((k.clone(), bytes, t.dims().to_vec()));
    }
    for (k, bytes, shape) in &owned {
        views.push((k.clone(), safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), bytes)?));
    }
    Ok(safetensors::serialize(views, None)?)
}

fn read_safetensors(path: &Path) -> Result<BTreeMap<String, Tensor>> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| {
        anyhow::anyhow!("{}: not a valid safetensors file ({e}); the checkpoint is corrupt", path.display())
    })?;
    let mut out = BTreeMap::new();
    for (name, view) in st.tensors() {
        if view.dtype() != safetensors::Dtype::F32 {
            bail!("{}: tensor {name} is {:?}, expected F32", path.display(), view.dtype());
        }
        let vals: Vec<f32> =
            view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        out.insert(name, Tensor::from_vec(vals, view.shape(), &Device::Cpu)?);
    }
    Ok(out)
}

/// Write a checkpoint of `policy`, `opt` and `state` under `root/checkpoints/` and point LATEST at it.
pub fn save(root: &Path, policy: &Policy, opt: &Lamb, state: &State) -> Result<PathBuf> {
    let ck = root.join("checkpoints");
    std::fs::create_dir_all(&ck).with_context(|| format!("cannot create {}", ck.display()))?;
    let name = dir_name(state.stage, state.iteration);
    let fin = ck.join(&name);
    let tmp = ck.join(format!(".{name}.tmp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp)?;
    std::fs::write(tmp.join("model.safetensors"), safetensors_bytes(&policy.tensors())?)?;
    let mut moments = BTreeMap::new();
    for (n, _, m, v) in &opt.params {
        moments.insert(format!("m/{n}"), m.clone());
        moments.insert(format!("v/{n}"), v.clone());
    }
    std::fs::write(tmp.join("optimizer.safetensors"), safetensors_bytes(&moments)?)?;
    std::fs::write(tmp.join("state.json"), serde_json::to_vec_pretty(state)?)?;
    // an existing checkpoint of this name is moved aside, not deleted, until the new one is in
    // place: a kill in between leaves one of the two whole (and the stale one is cleaned later)
    let old = ck.join(format!(".{name}.trash-{}", std::process::id()));
    let had = fin.exists();
    if had {
        std::fs::rename(&fin, &old)?;
    }
    std::fs::rename(&tmp, &fin)?;
    if had {
        std::fs::remove_dir_all(&old)?;
    }
    crate::util::write_atomic(&ck.join("LATEST"), name.as_bytes())?;
    Ok(fin)
}

/// Remove what a killed process left in a run directory: half-written checkpoints
/// (`checkpoints/.<name>.tmp-<pid>`), checkpoints moved aside (`.<name>.trash-<pid>`) and
/// temporary files of atomic writes (`.<file>.<pid>.tmp`). One process trains a run at a time,
/// so at its start every such entry is stale. Returns how many were removed.
pub fn clean_stale(root: &Path) -> Result<usize> {
    let mut n = 0;
    for dir in [root.to_path_buf(), root.join("checkpoints")] {
        let Ok(entries) = std::fs::read_dir(&dir) else { continue };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            let stale =
                name.starts_with('.') && (name.contains(".tmp-") || name.contains(".trash-") || name.ends_with(".tmp"));
            if !stale {
                continue;
            }
            let p = e.path();
            if p.is_dir() { std::fs::remove_dir_all(&p) } else { std::fs::remove_file(&p) }
                .with_context(|| format!("cannot remove the stale {}", p.display()))?;
            n += 1;
        }
    }
    Ok(n)
}

/// The checkpoint LATEST names, if any.
pub fn latest(root: &Path) -> Result<Option<PathBuf>> {
    let p = root.join("checkpoints").join("LATEST");
    if !p.exists() {
        return Ok(None);
    }
    let name = std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
    let dir = root.join("checkpoints").join(name.trim());
    if !dir.join("state.json").is_file() {
        bail!("{} names {}, which is not a checkpoint", p.display(), dir.display());
    }
    Ok(Some(dir))
}

pub fn read_state(dir: &Path) -> Result<State> {
    let p = dir.join("state.json");
    let bytes = std::fs::read(&p).with_context(|| format!("cannot read {}", p.display()))?;
    let st: State =
        serde_json::from_slice(&bytes).with_context(|| format!("{}: not a checkpoint state", p.display()))?;
    if st.format != FORMAT {
        bail!("{}: format {:?}, this build reads {FORMAT:?}", p.display(), st.format);
    }
    Ok(st)
}

/// The policy of checkpoint `dir`, built at the model size and SEP its state records, with its
/// weights and bank loaded; and that state.
pub fn open_policy(dir: &Path) -> Result<(Policy, State)> {
    let st = read_state(dir)?;
    let mut p = Policy::new(&st.model, st.kind(), 0)?;
    if let Some(nerf) = st.ssr {
        p = p.with_ssr(nerf, 0)?;
    }
    load_policy(dir, &mut p)?;
    Ok((p, st))
}

/// Load weights (and the bank) of checkpoint `dir` into `policy`; refuse another model size.
pub fn load_policy(dir: &Path, policy: &mut Policy) -> Result<State> {
    let st = read_state(dir)?;
    let ssr = policy.ssr.as_ref().map(|s| *s.head.config());
    if st.model != policy.cfg || st.kind() != policy.kind || st.ssr != ssr {
        bail!(
            "{}: the checkpoint is of another model (grid {}, latents {}x{}, depth {}, {:?}, NeRF {:?}) than \
             this run's (grid {}, latents {}x{}, depth {}, {:?}, NeRF {:?})",
            dir.display(),
            st.model.grid,
            st.model.latents,
            st.model.latent_dim,
            st.model.depth,
            st.kind(),
            st.ssr,
            policy.cfg.grid,
            policy.cfg.latents,
            policy.cfg.latent_dim,
            policy.cfg.depth,
            policy.kind,
            ssr
        );
    }
    let path = dir.join("model.safetensors");
    policy.load_tensors(&read_safetensors(&path)?, &path)?;
    policy.bank = st.bank.clone();
    Ok(st)
}

/// Restore LAMB's moments (for the variables the optimiser holds) and step count.
pub fn load_optimizer(dir: &Path, opt: &mut Lamb, st: &State) -> Result<()> {
    let path = dir.join("optimizer.safetensors");
    let t = read_safetensors(&path)?;
    for (n, var, m, v) in opt.params.iter_mut() {
        let (Some(mm), Some(vv)) = (t.get(&format!("m/{n}")), t.get(&format!("v/{n}"))) else {
            bail!("{}: no moments for {n}", path.display());
        };
        if mm.shape() != var.as_tensor().shape() {
            bail!("{}: moments of {n} have another shape", path.display());
        }
        *m = mm.to_device(var.device())?;
        *v = vv.to_device(var.device())?;
    }
    opt.steps = st.optimizer_steps;
    Ok(())
}

/// Rewrite the state of an existing checkpoint (its weights unchanged), atomically.
pub fn update_state(dir: &Path, state: &State) -> Result<()> {
    if !dir.join("model.safetensors").is_file() {
        bail!("{}: no checkpoint to update", dir.display());
    }
    crate::util::write_atomic(&dir.join("state.json"), &serde_json::to_vec_pretty(state)?)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checkpoint_names_parse_and_pruning_keeps_other_stages() {
        assert_eq!(parse_dir_name(&dir_name(2, 1500)), Some((2, 1500)));
        for bad in ["LATEST", "stage-iter0000001", "stage1-iter", "stage1-iter00x1", ".stage0-iter0000002.trash-7"] {
            assert_eq!(parse_dir_name(bad), None, "{bad}");
        }
        let tmp = tempfile::tempdir().unwrap();
        let ck = tmp.path().join("checkpoints");
        for (s, i) in [(0, 3), (1, 2), (1, 4), (1, 6)] {
            std::fs::create_dir_all(ck.join(dir_name(s, i))).unwrap();
            std::fs::write(ck.join(dir_name(s, i)).join("state.json"), "{}").unwrap();
        }
        std::fs::write(ck.join("LATEST"), dir_name(1, 6)).unwrap();
        assert_eq!(prune_stage(tmp.path(), 1, 6).unwrap(), 2);
        let mut left: Vec<String> =
            std::fs::read_dir(&ck).unwrap().flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect();
        left.sort();
        assert_eq!(left, ["LATEST", "stage0-iter0000003", "stage1-iter0000006"]);
        assert_eq!(prune_stage(tmp.path(), 1, 6).unwrap(), 0);
        assert_eq!(prune_stage(&tmp.path().join("nothing"), 0, 1).unwrap(), 0);
    }
}
