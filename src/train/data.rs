//! Training samples: the recorded episodes of a list of skills, their PerAct pairs, and batches
//! (SE(3) augmentation, voxelisation, language features, discrete targets).
//!
//! Sampling is balanced as PerAct's per-task replay buffers are: a sample draws a skill
//! uniformly, then an episode of it, then one of its pairs. Each iteration's draws come from an
//! RNG seeded by (seed, stage, iteration), so a resumed run draws exactly what an uninterrupted
//! one would without saving any RNG state.

use crate::config::ModelConfig;
use crate::data::episode::Episode;
use crate::data::pairs::{training_pairs_of, Pair};
use crate::lang::{Encoded, TextEncoder};
use crate::model::input::{ModelInput, Observation, Observer};
use crate::model::perceiver::QTargets;
use crate::sim::{Camera, Intrinsics, Pose};
use crate::teacher::cache::Wanted;
use crate::voxel::{ActionBins, GridSpec, CHANNELS};
use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// One front-camera observation kept for training: depth and colour (points are made per batch),
/// and with SSR the NeRF views' RGB at the same step (`[V, S, S, 3]`, empty without) and, with
/// SSR's teacher, their cached feature maps (`[V, c, h, w]`, `ViewRing::sem`; empty without).
#[derive(Debug, Clone)]
pub struct Obs {
    pub step: usize,
    pub depth: Vec<f32>,
    pub rgb: Vec<u8>,
    pub views: Vec<u8>,
    pub sem: Vec<half::f16>,
    /// With `teacher_voxels`: the teacher's map of the front image (`[c, h, w]`, over SSR's
    /// divisor; `TrainEpisode::front`), empty without.
    pub front: Vec<half::f16>,
}

/// The ring of NeRF views of an episode (kept with SSR): their side in pixels and cameras.
#[derive(Debug, Clone)]
pub struct ViewRing {
    pub size: usize,
    pub views: Vec<crate::model::render::View>,
    /// `(c, h, w)` of the teacher's maps when the observations hold them.
    pub sem: Option<(usize, usize, usize)>,
}

/// Pixels of one view drawn for SSR's rays, in the sample's (augmented) frame.
#[derive(Debug, Clone)]
pub struct RayPicks {
    pub view: crate::model::render::View,
    /// `(u, v, rgb)` per pixel.
    pub pixels: Vec<(u16, u16, [u8; 3])>,
    /// Seed of the rays' stratified sample places.
    pub jitter: u64,
    /// The teacher's feature at each pixel (`pixels.len() * c`, bilinear in the view's map;
    /// empty without a teacher).
    pub sem: Vec<f32>,
}

/// An episode reduced to what training reads.
#[derive(Debug, Clone)]
pub struct TrainEpisode {
    pub file: PathBuf,
    pub seed: u64,
    pub variation: usize,
    pub instruction: String,
    pub camera: Camera,
    pub obs: Vec<Obs>,
    pub pairs: Vec<Pair>,
    /// The NeRF views, when kept (SSR).
    pub ring: Option<ViewRing>,
    /// `(c, h, w)` of the front maps when the observations hold them (`teacher_voxels`).
    pub front: Option<(usize, usize, usize)>,
}

impl TrainEpisode {
    /// The episode as training reads it; with `views`, its NeRF views at the observed steps too.
    pub fn from_episode(ep: &Episode, file: &Path) -> Result<TrainEpisode> {
        Self::from_episode_with(ep, file, 0, None, None, crate::data::KeyframeRule::All)
    }

    /// [`TrainEpisode::from_episode`], keeping `views` of the NeRF views (evenly spaced over the
    /// ring; 0: none) and, given the episode's teacher maps, those views' maps, and given its
    /// front maps (`teacher_voxels`) each observation's; its pairs target the keyframes `rule`
    /// keeps.
    pub fn from_episode_with(
        ep: &Episode,
        file: &Path,
        views: usize,
        maps: Option<&crate::teacher::cache::EpisodeMaps>,
        front: Option<&crate::teacher::cache::EpisodeMaps>,
        rule: crate::data::KeyframeRule,
    ) -> Result<TrainEpisode> {
        let f = &ep.frames;
        let k = f.intrinsics;
        let camera = Camera {
            name: "front".into(),
            intrinsics: Intrinsics { width: f.width, height: f.height, fx: k[0], fy: k[4], cx: k[2], cy: k[5] },
            pose: Pose::from_mat4(rapier3d::glamx::Mat4::from_cols_array(&f.extrinsics)),
        };
        let pairs = training_pairs_of(ep, &crate::data::keyframes::kept(rule, &ep.states, &ep.keyframes));
        let need = observed_steps(&pairs);
        let px = f.width * f.height;
        let nv = f.view_extrinsics.len();
        let one = f.view_size * f.view_size * 3;
        let vpx = nv * one;
        if views > 0 && (nv == 0 || f.view_rgb.len() != f.steps.len() * vpx) {
            bail!(
                "{}: SSR needs the NeRF views, which this episode does not hold (`nbagent demos` records them with every \
                 training demonstration)",
                file.display()
            );
        }
        let kept = ring_views(nv, views);
        let mut obs = Vec::with_capacity(need.len());
        for step in need {
            let Some(i) = f.steps.iter().position(|&s| s == step) else {
                bail!("{}: no recorded frame at step {step}, which a training pair observes", file.display());
            };
            let sem = match maps.filter(|_| views > 0) {
                Some(m) => {
                    // the network's values over SSR's divisor
                    let inv = 1.0 / crate::teacher::cache::SCALE;
                    let mut sem = Vec::with_capacity(kept.len() * m.dims.0 * m.dims.1 * m.dims.2);
                    for &j in &kept {
                        let Some(map) = m.at(step, j) else {
                            bail!("{}: the teacher's maps lack view {j} of step {step}", file.display());
                        };
                        sem.extend(map.iter().map(|x| half::f16::from_f32(x.to_f32() * inv)));
                    }
                    sem
                }
                None => Vec::new(),
            };
            let front = match front {
                Some(m) => {
                    let Some(map) = m.at(step, 0) else {
                        bail!("{}: the teacher's front maps lack step {step}", file.display());
                    };
                    let inv = 1.0 / crate::teacher::cache::SCALE;
                    map.iter().map(|x| half::f16::from_f32(x.to_f32() * inv)).collect()
                }
                None => Vec::new(),
            };
            obs.push(Obs {
                step,
                depth: f.depth[i * px..(i + 1) * px].to_vec(),
                rgb: f.rgb[i * px * 3..(i + 1) * px * 3].to_vec(),
                views: kept
                    .iter()
                    .flat_map(|&j| &f.view_rgb[i * vpx + j * one..i * vpx + (j + 1) * one])
                    .copied()
                    .collect(),
                sem,
                front,
            });
        }
        let ring = (views > 0).then(|| ViewRing {
            size: f.view_size,
            views: kept
                .iter()
                .map(|&j| crate::model::render::View { k: f.view_intrinsics, c2w: f.view_extrinsics[j] })
                .collect(),
            sem: maps.map(|m| m.dims),
        });
        Ok(TrainEpisode {
            file: file.to_path_buf(),
            seed: ep.seed,
            variation: ep.variation,
            instruction: ep.instruction.clone(),
            camera,
            obs,
            pairs,
            ring,
            front: front.map(|m| m.dims),
        })
    }

    fn obs_at(&self, step: usize) -> &Obs {
        let i = self.obs.binary_search_by_key(&step, |o| o.step).expect("observations cover every pair");
        &self.obs[i]
    }

    /// The front map of an observation, when the episode keeps them (`teacher_voxels`).
    pub fn front_map<'a>(&self, o: &'a Obs) -> Option<crate::model::input::FrontMap<'a>> {
        self.front.map(|dims| crate::model::input::FrontMap {
            data: &o.front,
            dims,
            width: self.camera.intrinsics.width,
            height: self.camera.intrinsics.height,
        })
    }

    /// World points of an observation (NaN where nothing was seen).
    pub fn points(&self, o: &Obs) -> Vec<[f32; 3]> {
        let frame = crate::sim::Frame {
            width: self.camera.intrinsics.width,
            height: self.camera.intrinsics.height,
            rgb: Vec::new(),
            depth: o.depth.clone(),
            seg: Vec::new(),
        };
        self.camera.world_points(&frame)
    }
}

/// The episodes of one skill.
#[derive(Debug, Clone)]
pub struct SkillData {
    pub skill: String,
    pub episodes: Vec<TrainEpisode>,
}

/// `data/<suite>/<skill>/train/ep_NNNN.safetensors` for the first `n` episodes.
pub fn episode_files(data: &Path, skill: &str, n: usize) -> Result<Vec<PathBuf>> {
    let spec = crate::sim::tasks::lookup(skill)?;
    let dir = data.join(spec.suite.name()).join(skill).join("train");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .with_context(|| format!("no training demos for {skill} in {} (run `nbagent demos` first)", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "safetensors"))
        .collect();
    files.sort();
    if files.len() < n {
        bail!(
            "{skill}: {} needs {n} training episodes, found {} (run `nbagent demos --skills {skill} --episodes {n}`)",
            dir.display(),
            files.len()
        );
    }
    files.truncate(n);
    Ok(files)
}

/// Read the first `n` episodes (in parallel) and reduce them for training. An episode whose
/// expert failed (recorded with `success = false`, e.g. 1 of 100 open_wine_bottle seeds) is left
/// out with a note on stderr, as RLBench's `get_demos` drops a failed attempt: the skill trains
/// on the successful ones among its first `n`.
pub fn load_skill(data: &Path, skill: &str, n: usize, threads: usize) -> Result<SkillData> {
    load_skill_with(data, skill, n, threads, &Keep::default())
}

/// The steps the pairs observe, sorted, each once: the frames training reads of an episode.
pub fn observed_steps(pairs: &[Pair]) -> Vec<usize> {
    let mut need: Vec<usize> = pairs.iter().map(|p| p.obs_step).collect();
    need.sort_unstable();
    need.dedup();
    need
}

/// The `views` of a ring of `nv` NeRF views that SSR keeps: evenly spaced over the ring, from view
/// 0 (all of them when `views >= nv`; none for 0).
pub fn ring_views(nv: usize, views: usize) -> Vec<usize> {
    let k = views.min(nv);
    (0..k).map(|j| j * nv / k).collect()
}

/// The maps the teacher computes for `ep` when training keeps `views` ring views and targets the
/// keyframes `rule` keeps: the frames its pairs observe, those views.
pub fn wanted_maps(ep: &Episode, views: usize, rule: crate::data::KeyframeRule) -> Wanted {
    let pairs = training_pairs_of(ep, &crate::data::keyframes::kept(rule, &ep.states, &ep.keyframes));
    Wanted::new(observed_steps(&pairs), ring_views(ep.frames.view_extrinsics.len(), views))
}

/// What [`load_skill_with`] keeps of each episode beyond the front camera's depth and colour.
#[derive(Default)]
pub struct Keep<'a> {
    /// NeRF views of each frame (SSR; 0: none).
    pub views: usize,
    /// With `views`: their teacher maps from this teacher's cache (SSR's semantic targets).
    pub ring_teacher: Option<&'a crate::teacher::cache::LazyTeacher>,
    /// The front camera's teacher maps from this teacher's cache (`teacher_voxels`).
    pub front_teacher: Option<&'a crate::teacher::cache::LazyTeacher>,
    /// Which keyframes the pairs target.
    pub rule: crate::data::KeyframeRule,
}

/// [`load_skill`], keeping what `keep` names: the NeRF views and their maps, the front maps, from
/// each episode's teacher caches (built where missing or stale, with a note on stderr:
/// `teacher::cache`); the pairs target the keyframes `keep.rule` keeps.
pub fn load_skill_with(data: &Path, skill: &str, n: usize, threads: usize, keep: &Keep) -> Result<SkillData> {
    let views = keep.views;
    let files = episode_files(data, skill, n)?;
    let built = std::sync::atomic::AtomicUsize::new(0);
    let started = std::time::Instant::now();
    let episodes = crate::util::parallel_map(files.len(), threads.max(1), &|i| -> Result<Option<TrainEpisode>> {
        let f = &files[i];
        let bytes = std::fs::read(f).with_context(|| format!("cannot read {}", f.display()))?;
        let ep = Episode::from_bytes(&bytes, f)?;
        if ep.skill != skill {
            bail!("{}: an episode of {} in the folder of {skill}", f.display(), ep.skill);
        }
        if !ep.success {
            eprintln!("note: {} is a failed demonstration (the expert missed); not trained on", f.display());
            return Ok(None);
        }
        let count = |origin| {
            if origin == crate::teacher::cache::Origin::Built {
                built.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
        };
        let want = wanted_maps(&ep, views, keep.rule);
        let maps = match keep.ring_teacher.filter(|_| views > 0) {
            Some(t) => {
                let (m, origin) = crate::teacher::cache::episode_maps(t, f, &bytes, &ep, &want)?;
                count(origin);
                Some(m)
            }
            None => None,
        };
        let front = match keep.front_teacher {
            Some(t) => {
                let (m, origin) = crate::teacher::cache::front_maps(t, f, &bytes, &ep, &want.steps)?;
                count(origin);
                Some(m)
            }
            None => None,
        };
        TrainEpisode::from_episode_with(&ep, f, views, maps.as_ref(), front.as_ref(), keep.rule).map(Some)
    })
    .into_iter()
    .collect::<Result<Vec<_>>>()?;
    let built = built.into_inner();
    if built > 0 {
        eprintln!(
            "teacher: computed the feature maps of {built} episode(s) of {skill} in {:.1} s (cached under {})",
            started.elapsed().as_secs_f64(),
            crate::teacher::cache::cache_path(&files[0])
                .parent()
                .and_then(|p| p.parent())
                .map(|p| p.display().to_string())
                .unwrap_or_default()
        );
    }
    let episodes: Vec<TrainEpisode> = episodes.into_iter().flatten().collect();
    if episodes.is_empty() {
        bail!("{skill}: none of its first {n} training demonstrations succeeded");
    }
    Ok(SkillData { skill: skill.to_string(), episodes })
}

/// One drawn sample before batching.
#[derive(Debug, Clone)]
pub struct Sample {
    /// Index into the skill list given to [`Batcher::draw`].
    pub skill: usize,
    pub obs: Observation,
    pub target: crate::voxel::DiscreteAction,
    /// Drawn from the replay memory (an old skill).
    pub memory: bool,
    /// SSR's pixels (with `Batcher::ssr_rays`).
    pub rays: Option<RayPicks>,
}

/// A batch as the model takes it, with its targets.
pub struct Batch {
    pub input: ModelInput,
    pub targets: QTargets,
    pub samples: Vec<Sample>,
}

/// Draws samples and builds batches on one grid.
pub struct Batcher {
    pub spec: GridSpec,
    /// The grid the translation targets are named on (`ModelConfig::action_grid`).
    pub action: GridSpec,
    observer: Observer,
    /// Pixels drawn per sample for SSR (0: none).
    pub ssr_rays: usize,
}

impl Batcher {
    /// Observes on the model's grid and names targets on its action grid (the same workspace).
    pub fn new(cfg: &ModelConfig) -> Result<Batcher> {
        let observer = Observer::for_model(cfg)?;
        Ok(Batcher { spec: observer.spec(), action: GridSpec::rlbench(cfg.action_grid())?, observer, ssr_rays: 0 })
    }

    /// One sample of `data[skill]`, augmented when asked (a target outside the grid after all
    /// tries keeps the original, which is inside by construction of the demos).
    pub fn sample(
        &mut self,
        rng: &mut ChaCha8Rng,
        data: &SkillData,
        skill: usize,
        augment: Option<crate::data::augment::Range>,
        enc: &TextEncoder,
    ) -> Result<Sample> {
        let ep = &data.episodes[rng.random_range(0..data.episodes.len())];
        let pair = ep.pairs[rng.random_range(0..ep.pairs.len())];
        let o = ep.obs_at(pair.obs_step);
        let mut points = ep.points(o);
        let (action, frame) = match augment {
            Some(range) => {
                let (a, pose) = crate::data::augment::augment_in(rng, &self.spec, &mut points, &pair.action, range);
                (a, Some(pose))
            }
            None => (pair.action, None),
        };
        let bins = ActionBins::new(self.action);
        let Some(target) = bins.discretize(&action) else {
            bail!("{}: a keyframe target at {:?} lies outside the workspace grid", ep.file.display(), action.position);
        };
        let lang = enc.encode(&ep.instruction)?;
        let obs = self.observer.observe_with(&points, &o.rgb, ep.front_map(o), pair.open_amount, pair.t, lang)?;
        let rays = match (&ep.ring, self.ssr_rays) {
            (Some(ring), n) if n > 0 => Some(pick_rays(rng, ring, o, n, frame.as_ref())),
            _ => None,
        };
        Ok(Sample { skill, obs, target, memory: false, rays })
    }

    /// `b` samples: with a non-empty `memory`, the first `b - b/2` over the current `skills` and
    /// the other `b/2` over the memory's skills (marked `memory`), each a uniform skill, then
    /// episode, then pair. `skill` indexes `skills` then `memory` (current first).
    pub fn draw(
        &mut self,
        rng: &mut ChaCha8Rng,
        skills: &[&SkillData],
        memory: &[&SkillData],
        b: usize,
        augment: Option<crate::data::augment::Range>,
        enc: &TextEncoder,
    ) -> Result<Vec<Sample>> {
        let from_memory = if memory.is_empty() { 0 } else { b / 2 };
        let mut out = Vec::with_capacity(b);
        for _ in 0..b - from_memory {
            let s = rng.random_range(0..skills.len());
            out.push(self.sample(rng, skills[s], s, augment, enc)?);
        }
        for _ in 0..from_memory {
            let s = rng.random_range(0..memory.len());
            let mut x = self.sample(rng, memory[s], skills.len() + s, augment, enc)?;
            x.memory = true;
            out.push(x);
        }
        Ok(out)
    }
}

/// SSR's pixels of one observation: one of its views at random (GNFactor draws one a step),
/// `n` pixels of it at random, the view's pose moved by the sample's augmentation `frame` (the
/// points were, so the scene the volume holds is seen as the camera saw the unmoved one).
fn pick_rays(rng: &mut ChaCha8Rng, ring: &ViewRing, o: &Obs, n: usize, frame: Option<&Pose>) -> RayPicks {
    let v = rng.random_range(0..ring.views.len());
    let s = ring.size;
    let mut view = ring.views[v];
    if let Some(a) = frame {
        let c2w = rapier3d::glamx::Mat4::from_cols_array(&view.c2w);
        view.c2w = (a.to_mat4() * c2w).to_cols_array();
    }
    let img = &o.views[v * s * s * 3..(v + 1) * s * s * 3];
    let pixels: Vec<(u16, u16, [u8; 3])> = (0..n)
        .map(|_| {
            let (u, y) = (rng.random_range(0..s), rng.random_range(0..s));
            let i = (y * s + u) * 3;
            (u as u16, y as u16, [img[i], img[i + 1], img[i + 2]])
        })
        .collect();
    let sem = match ring.sem {
        Some(d @ (c, h, w)) if !o.sem.is_empty() => {
            let map = &o.sem[v * c * h * w..(v + 1) * c * h * w];
            pixels.iter().flat_map(|&(u, y, _)| crate::teacher::feature_at(map, d, u as usize, y as usize, s)).collect()
        }
        _ => Vec::new(),
    };
    RayPicks { view, pixels, jitter: rng.random(), sem }
}

/// `b` synthetic training samples for speed measurements (`cargo bench --bench policy`,
/// `diagnostics/step_speed.rs`): voxels and language tokens uniform in [-1, 1) from the seeded
/// stream `"bench-policy"`, fixed proprio and targets, alternating two skills.
pub fn synthetic_samples(grid: usize, lang_len: usize, b: usize) -> Vec<Sample> {
    let mut rng = crate::util::rng_for(0, "bench-policy");
    (0..b)
        .map(|i| Sample {
            skill: i % 2,
            obs: Observation {
                voxels: (0..CHANNELS * grid * grid * grid).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
                proprio: [1.0, 0.04, 0.04, 0.5],
                lang: Arc::new(Encoded {
                    tokens: (0..lang_len * 384).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
                    mask: vec![1.0; lang_len],
                    sentence: vec![0.05; 384],
                    n_tokens: lang_len,
                }),
                lifted: None,
            },
            target: crate::voxel::DiscreteAction {
                voxel: [i * 3 % grid, 5, 7],
                rotation: [0, 36, 71],
                gripper_open: i % 2 == 0,
                ignore_collisions: false,
            },
            memory: false,
            rays: None,
        })
        .collect()
}

/// Stack samples into the model's input and the loss's targets (translation as flat indices into
/// the `action_grid^3` grid).
pub fn to_batch(samples: Vec<Sample>, cfg: &ModelConfig, dev: &Device) -> Result<Batch> {
    let n = cfg.action_grid();
    let flat = |t: &crate::voxel::DiscreteAction| ((t.voxel[0] * n + t.voxel[1]) * n + t.voxel[2]) as u32;
    let targets: Vec<_> = samples.iter().map(|s| s.target).collect();
    Ok(Batch {
        input: ModelInput::stack(samples.iter().map(|s| &s.obs), cfg, dev)?,
        targets: targets_of(&targets, &flat, dev)?,
        samples,
    })
}
/// The four discrete targets of a batch as the loss takes them (`flat` names the translation cell).
fn targets_of(
    ts: &[crate::voxel::DiscreteAction],
    flat: &dyn Fn(&crate::voxel::DiscreteAction) -> u32,
    dev: &Device,
) -> Result<QTargets> {
    let b = ts.len();
    Ok(QTargets {
        voxel: Tensor::from_vec(ts.iter().map(flat).collect::<Vec<_>>(), b, dev)?,
        rotation: Tensor::from_vec(
            ts.iter().flat_map(|t| t.rotation.map(|r| r as u32)).collect::<Vec<_>>(),
            (b, 3),
            dev,
        )?,
        gripper: Tensor::from_vec(ts.iter().map(|t| t.gripper_open as u32).collect::<Vec<_>>(), b, dev)?,
        collision: Tensor::from_vec(ts.iter().map(|t| t.ignore_collisions as u32).collect::<Vec<_>>(), b, dev)?,
    })
}
