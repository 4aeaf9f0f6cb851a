//! The policy's input and output, one path for training and evaluation alike (as lerobot's
//! policies own their processor and `select_action`): an [`Observer`] turns what the robot sees
//! and feels at a step (a world-frame point cloud with colours, the gripper's opening, the step
//! index, the encoded instruction) into an [`Observation`]; [`ModelInput::stack`] makes the
//! model's tensors of a batch of them; [`greedy`] decodes the heads' argmax into discrete actions.

use super::loss::QOutput;
use crate::config::ModelConfig;
use crate::lang::Encoded;
use crate::sim::gripper::MAX_OPENING;
use crate::sim::KeyframeAction;
use crate::voxel::{DiscreteAction, GridSpec, VoxelGrid, CHANNELS};
use anyhow::{bail, Result};
use candle_core::{Device, Tensor, D};
use std::sync::Arc;

/// PerAct's `episode_length`: the time step in the proprio is normalised by it.
pub const EPISODE_LENGTH: usize = 25;

/// PerAct's time feature: `(1 - t / (L - 1)) * 2 - 1`.
pub fn t_norm(t: usize) -> f32 {
    (1.0 - t as f32 / (EPISODE_LENGTH - 1) as f32) * 2.0 - 1.0
}

/// PerAct's low-dimensional state before action `t`: `[gripper_open, finger 1, finger 2, t_norm]`,
/// from the gripper's opening as a fraction of its widest (`open_amount`, RLBench's
/// `gripper_open` is 1 above 0.95; the fingers' positions in metres, clipped to `[0, 0.04]`).
pub fn proprio(open_amount: f32, t: usize) -> [f32; 4] {
    let finger = (open_amount * MAX_OPENING).clamp(0.0, MAX_OPENING);
    [(open_amount > 0.95) as u8 as f32, finger, finger, t_norm(t)]
}

/// One step as the policy reads it.
#[derive(Debug, Clone)]
pub struct Observation {
    /// `[10, n, n, n]`, channel-first (`voxel::VoxelGrid`).
    pub voxels: Vec<f32>,
    pub proprio: [f32; 4],
    pub lang: Arc<Encoded>,
    /// With `teacher_voxels`: the teacher's features of the occupied voxels ([`lift`]).
    pub lifted: Option<Lifted>,
}

/// The teacher's features lifted into a grid ([`lift`]): the occupied voxels (flat C-order
/// indices, in the order first seen) and each one's `c` features. Every other voxel's are zero.
#[derive(Debug, Clone, PartialEq)]
pub struct Lifted {
    pub voxels: Vec<u32>,
    pub feats: Vec<f32>,
}

/// A batch's lifted features as the model takes them: `rows` (`[m]`, u32) index the batch's
/// voxels in patch order (`b * n^3` rows: sample, token, voxel in the token, as the patch
/// embedding's rows), `feats` (`[m, c]`) their features.
#[derive(Debug, Clone)]
pub struct LiftedBatch {
    pub rows: Tensor,
    pub feats: Tensor,
}

/// The row of voxel `v` (flat C-order index into an `n^3` grid) among a sample's patch-order
/// rows (`model::grid::patchify`'s order).
pub fn patch_row(v: usize, n: usize, p: usize) -> usize {
    let q = n / p;
    let (x, y, z) = (v / (n * n), (v / n) % n, v % n);
    (((((x / p) * q + y / p) * q + z / p) * p + x % p) * p + y % p) * p + z % p
}

/// The teacher's feature map of one front-camera image (`teacher_voxels`): `[c, h, w]` row-major,
/// divided by SSR's divisor, for an image of `width x height` pixels.
#[derive(Debug, Clone, Copy)]
pub struct FrontMap<'a> {
    pub data: &'a [half::f16],
    pub dims: (usize, usize, usize),
    pub width: usize,
    pub height: usize,
}

/// The map lifted into the grid: each pixel's point (`points`, row-major over the image, NaN
/// where nothing was seen) takes the map's bilinear value at the pixel's centre (cells' values at
/// their centres, clamped at the border, as `teacher::feature_at`), and each voxel the mean over
/// its points, the scatter-mean of the colours; the voxels without a point have none.
pub fn lift(spec: &GridSpec, points: &[[f32; 3]], map: FrontMap) -> Result<Lifted> {
    let (c, h, w) = map.dims;
    if map.data.len() != c * h * w || points.len() != map.width * map.height || h == 0 || w == 0 {
        bail!(
            "a front map of {} values for [{c}, {h}, {w}] over {} points of a {} x {} image",
            map.data.len(),
            points.len(),
            map.width,
            map.height
        );
    }
    // the map pixel-major in f32, so a tap reads one row of c values
    let mut rows = vec![0f32; h * w * c];
    for ch in 0..c {
        for (j, x) in map.data[ch * h * w..(ch + 1) * h * w].iter().enumerate() {
            rows[j * c + ch] = x.to_f32();
        }
    }
    let nn = spec.len();
    let mut slot = vec![u32::MAX; nn];
    let mut voxels: Vec<usize> = Vec::new();
    let mut sums: Vec<f32> = Vec::new();
    let mut counts: Vec<f32> = Vec::new();
    for (i, p) in points.iter().enumerate() {
        let Some(v) = spec.voxel_of(*p) else { continue };
        if slot[v] == u32::MAX {
            slot[v] = voxels.len() as u32;
            voxels.push(v);
            sums.resize(sums.len() + c, 0.0);
            counts.push(0.0);
        }
        let k = slot[v] as usize;
        counts[k] += 1.0;
        let (y0, y1, fy) = crate::teacher::cell_span(i / map.width, h, map.height);
        let (x0, x1, fx) = crate::teacher::cell_span(i % map.width, w, map.width);
        let taps = [
            (y0 * w + x0, (1.0 - fx) * (1.0 - fy)),
            (y0 * w + x1, fx * (1.0 - fy)),
            (y1 * w + x0, (1.0 - fx) * fy),
            (y1 * w + x1, fx * fy),
        ];
        let acc = &mut sums[k * c..(k + 1) * c];
        for &(j, wt) in &taps {
            for (s, &m) in acc.iter_mut().zip(&rows[j * c..(j + 1) * c]) {
                *s += m * wt;
            }
        }
    }
    for (k, n) in counts.iter().enumerate() {
        for s in &mut sums[k * c..(k + 1) * c] {
            *s /= n;
        }
    }
    Ok(Lifted { voxels: voxels.into_iter().map(|v| v as u32).collect(), feats: sums })
}

/// Makes observations on the model's grid (it holds the voxeliser's buffers).
pub struct Observer {
    grid: VoxelGrid,
    /// Whether observations carry the teacher's lifted features (`teacher_voxels`).
    lifted: bool,
}

impl Observer {
    /// The workspace grid of `cfg` (RLBench's bounds, `grid^3` voxels).
    pub fn for_model(cfg: &ModelConfig) -> Result<Observer> {
        Ok(Observer { grid: VoxelGrid::new(GridSpec::rlbench(cfg.grid)?), lifted: cfg.teacher_voxels > 0 })
    }

    /// Whether this model's observations need the front camera's teacher map.
    pub fn needs_map(&self) -> bool {
        self.lifted
    }

    pub fn spec(&self) -> GridSpec {
        self.grid.spec
    }

    /// The observation of world points (`NaN` where nothing was seen) with their colours, the
    /// gripper's `open_amount` before action `t`, and the instruction.
    pub fn observe(
        &mut self,
        points: &[[f32; 3]],
        rgb: &[u8],
        open_amount: f32,
        t: usize,
        lang: Arc<Encoded>,
    ) -> Result<Observation> {
        self.observe_with(points, rgb, None, open_amount, t, lang)
    }

    /// [`Observer::observe`] with the front camera's teacher map, which a model with
    /// `teacher_voxels` needs (its features lifted into the occupied voxels, [`lift`]) and others ignore.
    pub fn observe_with(
        &mut self,
        points: &[[f32; 3]],
        rgb: &[u8],
        map: Option<FrontMap>,
        open_amount: f32,
        t: usize,
        lang: Arc<Encoded>,
    ) -> Result<Observation> {
        let voxels = self.grid.voxelize(points, rgb)?.to_vec();
        let lifted = match (self.lifted, map) {
            (false, _) => None,
            (true, Some(map)) => Some(lift(&self.grid.spec, points, map)?),
            (true, None) => bail!(
                "this model lifts the teacher's features into its voxels (teacher_voxels): an observation needs the front camera's map"
            ),
        };
        Ok(Observation { voxels, proprio: proprio(open_amount, t), lang, lifted })
    }
}

/// A batch of observations as the model takes it.
pub struct ModelInput {
    /// `[b, 10, n, n, n]`.
    pub voxels: Tensor,
    /// With `teacher_voxels`: the teacher's lifted features of the batch's occupied voxels.
    pub lifted: Option<LiftedBatch>,
    /// `[b, 4]`.
    pub proprio: Tensor,
    /// `[b, lang_len, 384]`.
    pub lang: Tensor,
}

impl ModelInput {
    pub fn stack<'a>(
        obs: impl ExactSizeIterator<Item = &'a Observation>,
        cfg: &ModelConfig,
        dev: &Device,
    ) -> Result<Self> {
        let b = obs.len();
        let n = cfg.grid;
        let ch = CHANNELS;
        let mut voxels = Vec::with_capacity(b * ch * n * n * n);
        let (mut rows, mut feats) = (Vec::new(), Vec::new());
        let mut prop = Vec::with_capacity(b * 4);
        let mut lang = Vec::with_capacity(b * cfg.lang_len * crate::lang::DIM);
        for o in obs {
            if o.voxels.len() != ch * n * n * n {
                bail!("an observation of {} voxel values for a {n}^3 grid of {ch} channels", o.voxels.len());
            }
            if o.lang.mask.len() != cfg.lang_len {
                bail!("language features of length {} for a model of lang_len {}", o.lang.mask.len(), cfg.lang_len);
            }
            voxels.extend_from_slice(&o.voxels);
            match (&o.lifted, cfg.teacher_voxels > 0) {
                (Some(l), true) => {
                    let base = (voxels.len() / ch) - n * n * n;
                    rows.extend(l.voxels.iter().map(|&v| (base + patch_row(v as usize, n, cfg.patch)) as u32));
                    feats.extend_from_slice(&l.feats);
                }
                (None, true) => {
                    bail!("this model lifts the teacher's features (teacher_voxels): an observation without them")
                }
                _ => {}
            }
            prop.extend_from_slice(&o.proprio);
            lang.extend_from_slice(&o.lang.tokens);
        }
        let lifted = if cfg.teacher_voxels > 0 {
            let c = crate::teacher::cache::CHANNELS;
            if feats.len() != rows.len() * c {
                bail!("lifted features: {} values for {} voxels of {c} channels", feats.len(), rows.len());
            }
            let m = rows.len();
            Some(LiftedBatch { rows: Tensor::from_vec(rows, m, dev)?, feats: Tensor::from_vec(feats, (m, c), dev)? })
        } else {
            None
        };
        Ok(ModelInput {
            lifted,
            voxels: Tensor::from_vec(voxels, (b, ch, n, n, n), dev)?,
            proprio: Tensor::from_vec(prop, (b, 4), dev)?,
            lang: Tensor::from_vec(lang, (b, cfg.lang_len, crate::lang::DIM), dev)?,
        })
    }
}

/// What the policy does with one observation.
#[derive(Debug, Clone, Copy)]
pub struct Acted {
    /// The heads' argmax: a cell of the action grid, rotation bins, gripper and collision flags.
    pub discrete: DiscreteAction,
    /// The keyframe action to execute: the cell's centre, the bins' rotation, the flags.
    pub action: KeyframeAction,
}

/// The greedy action of each sample: the argmax of every head, the translation a cell of the
/// `action_grid^3` grid.
pub fn greedy(out: &QOutput, action_grid: usize) -> Result<Vec<DiscreteAction>> {
    let n = action_grid;
    let flat: Vec<u32> = out.translation.argmax(D::Minus1)?.to_vec1()?;
    let rot: Vec<Vec<u32>> = out.rotation.argmax(D::Minus1)?.to_vec2()?;
    let grip: Vec<u32> = out.gripper.argmax(D::Minus1)?.to_vec1()?;
    let coll: Vec<u32> = out.collision.argmax(D::Minus1)?.to_vec1()?;
    Ok((0..flat.len())
        .map(|i| {
            let f = flat[i] as usize;
            DiscreteAction {
                voxel: [f / (n * n), f / n % n, f % n],
                rotation: [rot[i][0] as usize, rot[i][1] as usize, rot[i][2] as usize],
                gripper_open: grip[i] == 1,
                ignore_collisions: coll[i] == 1,
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The proprio of a closed and an open gripper at the first and last step of PerAct's episode.
    #[test]
    fn proprio_is_peract_low_dim_state() {
        assert_eq!(proprio(1.0, 0), [1.0, MAX_OPENING, MAX_OPENING, 1.0]);
        assert_eq!(proprio(0.0, EPISODE_LENGTH - 1), [0.0, 0.0, 0.0, -1.0]);
        let half = proprio(0.5, 12);
        assert_eq!(half[0], 0.0);
        assert!((half[1] - 0.5 * MAX_OPENING).abs() < 1e-7 && half[1] == half[2]);
        assert!((half[3] - t_norm(12)).abs() < 1e-7 && half[3].abs() < 0.05);
        // just below RLBench's threshold the gripper reads closed, above it open
        assert_eq!(proprio(0.95, 0)[0], 0.0);
        assert_eq!(proprio(0.951, 0)[0], 1.0);
    }

    /// Stacking checks each observation against the model's sizes; greedy decodes a known argmax.
    #[test]
    fn stack_checks_sizes_and_greedy_decodes_the_argmax() {
        let cfg = ModelConfig::tiny();
        let n = cfg.grid;
        let lang = Arc::new(Encoded {
            tokens: vec![0.5; cfg.lang_len * crate::lang::DIM],
            mask: vec![1.0; cfg.lang_len],
            sentence: vec![0.0; crate::lang::DIM],
            n_tokens: cfg.lang_len,
        });
        let o = Observation {
            voxels: vec![0.25; CHANNELS * n * n * n],
            proprio: [1.0, 0.04, 0.04, 1.0],
            lang,
            lifted: None,
        };
        let dev = Device::Cpu;
        let x = ModelInput::stack([&o, &o].into_iter(), &cfg, &dev).unwrap();
        assert_eq!(x.voxels.dims(), &[2, CHANNELS, n, n, n]);
        assert_eq!(x.proprio.to_vec2::<f32>().unwrap()[1], vec![1.0, 0.04, 0.04, 1.0]);
        assert_eq!(x.lang.dims(), &[2, cfg.lang_len, crate::lang::DIM]);
        let short = Observation { voxels: vec![0.0; 10], ..o.clone() };
        let err = ModelInput::stack([&short].into_iter(), &cfg, &dev).err().unwrap().to_string();
        assert!(err.contains("voxel"), "{err}");

        let mut trans = vec![0f32; n * n * n];
        trans[(3 * n + 1) * n + 2] = 5.0;
        let mut rot = vec![0f32; 3 * crate::voxel::ROTATION_BINS];
        rot[10] = 1.0;
        rot[crate::voxel::ROTATION_BINS + 71] = 1.0;
        rot[2 * crate::voxel::ROTATION_BINS] = 1.0;
        let out = QOutput {
            translation: Tensor::from_vec(trans, (1, n * n * n), &dev).unwrap(),
            rotation: Tensor::from_vec(rot, (1, 3, crate::voxel::ROTATION_BINS), &dev).unwrap(),
            gripper: Tensor::new(&[[0.0f32, 1.0]], &dev).unwrap(),
            collision: Tensor::new(&[[1.0f32, 0.0]], &dev).unwrap(),
            features: None,
        };
        let d = greedy(&out, n).unwrap();
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].voxel, [3, 1, 2]);
        assert_eq!(d[0].rotation, [10, 71, 0]);
        assert!(d[0].gripper_open && !d[0].ignore_collisions);
    }

    /// `lift`: a 4 x 4 image over a 2 x 2 map of two channels (cell centres at pixels 0.5 and
    /// 2.5 of the map's grid, so pixel 1 is half-way and pixels 0 and 3 clamp to the border);
    /// two pixels in one voxel give their mean, NaN and out-of-bounds pixels nothing; the
    /// observer of a lifting model appends the channels and refuses an observation without a map.
    #[test]
    fn lift_scatter_means_the_bilinear_features() {
        let spec = GridSpec::new([0.0, 0.0, 0.0, 1.0, 1.0, 1.0], 4).unwrap();
        // channel 0 is the cell's index, channel 1 ten times it
        let map: Vec<half::f16> = [0.0f32, 1.0, 2.0, 3.0, 0.0, 10.0, 20.0, 30.0].map(half::f16::from_f32).to_vec();
        let fm = FrontMap { data: &map, dims: (2, 2, 2), width: 4, height: 4 };
        let mut points = vec![[f32::NAN; 3]; 16];
        let voxel =
            |x: usize, y: usize, z: usize| [x as f32 * 0.25 + 0.1, y as f32 * 0.25 + 0.1, z as f32 * 0.25 + 0.1];
        points[0] = voxel(0, 0, 0); // pixel (0, 0): cell 0
        points[1] = voxel(1, 0, 0); // pixel (1, 0): x = 0.25 of the way -> 0.25
        points[15] = voxel(1, 0, 0); // pixel (3, 3): cell 3 -> the voxel's mean is (0.25 + 3) / 2
        points[5] = [2.0, 0.5, 0.5]; // outside the bounds
        let out = lift(&spec, &points, fm).unwrap();
        let v1 = spec.voxel_of(voxel(1, 0, 0)).unwrap();
        assert_eq!(v1, 16);
        assert_eq!(out.voxels, vec![0, 16], "the occupied voxels, in the order first seen");
        assert_eq!(&out.feats[..2], &[0.0, 0.0]);
        assert!((out.feats[2] - 1.625).abs() < 1e-6 && (out.feats[3] - 16.25).abs() < 1e-5, "{:?}", out.feats);
        // patch order: voxel (1, 0, 0) of a 4^3 grid in patches of 2 is token 0's fifth voxel
        assert_eq!(patch_row(16, 4, 2), 4);
        assert_eq!(patch_row(1, 4, 2), 1);
        assert_eq!(patch_row(2, 4, 2), 8, "z = 2 is token (0, 0, 1)");
        // the sizes must agree
        assert!(lift(&spec, &points[..15], fm).is_err());

        let cfg = ModelConfig { teacher_voxels: 2, ..ModelConfig::tiny() };
        let lang = Arc::new(Encoded {
            tokens: vec![0.0; cfg.lang_len * crate::lang::DIM],
            mask: vec![1.0; cfg.lang_len],
            sentence: vec![0.0; crate::lang::DIM],
            n_tokens: cfg.lang_len,
        });
        let mut obs = Observer::for_model(&cfg).unwrap();
        assert!(obs.needs_map());
        let n3 = cfg.grid.pow(3);
        let rgb = vec![128u8; 48];
        let err = obs.observe(&points, &rgb, 1.0, 0, lang.clone()).unwrap_err().to_string();
        assert!(err.contains("teacher_voxels"), "{err}");
        let c = crate::teacher::cache::CHANNELS;
        let big: Vec<half::f16> = (0..c * 4).map(|i| half::f16::from_f32(i as f32)).collect();
        let fm = FrontMap { data: &big, dims: (c, 2, 2), width: 4, height: 4 };
        let o = obs.observe_with(&points, &rgb, Some(fm), 1.0, 0, lang).unwrap();
        assert_eq!(o.voxels.len(), CHANNELS * n3);
        let l = o.lifted.as_ref().unwrap();
        assert_eq!(l.feats.len(), l.voxels.len() * c);
        let x = ModelInput::stack([&o, &o].into_iter(), &cfg, &Device::Cpu).unwrap();
        let lb = x.lifted.as_ref().unwrap();
        assert_eq!(lb.feats.dims(), &[2 * l.voxels.len(), c]);
        let rows: Vec<u32> = lb.rows.to_vec1().unwrap();
        // the second sample's rows follow the first's n^3
        assert!(rows[..l.voxels.len()].iter().all(|&r| (r as usize) < n3));
        assert!(rows[l.voxels.len()..].iter().all(|&r| (r as usize) >= n3));
        let without = Observation { lifted: None, ..o.clone() };
        assert!(ModelInput::stack(std::iter::once(&without), &cfg, &Device::Cpu).is_err());
    }
}
