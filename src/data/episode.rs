//! One demonstration on disk: a safetensors file holding the per-step gripper track, the
//! discovered keyframes and the front camera's RGB, depth and segmentation at every frame the
//! training pairs need (start frames every 0.5 s and every keyframe), with a JSON-able
//! header in the safetensors metadata (skill, variation, seed, instruction, format version).
//!
//! Writing is atomic (temporary file + rename); reading checks the format version, every
//! tensor's presence, dtype and shape, and names the file in every error.
//!
//! The 21 NeRF views are stored as RGB at `cameras.view_size` (64 px by default: at 128 px they
//! would triple an episode's size); their semantic targets are computed from these at training.

use super::keyframes::GripperState;
use crate::sim::{Rotation, Vector};
use safetensors::tensor::{Dtype, TensorView};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The layout of a file and the experts that recorded it: 2 since pick_up_cup, open_wine_bottle
/// and put_knife_on_chopping_board choose their grasps from what the camera sees (their modules
/// say how), so files of version 1 hold demonstrations this build's experts would not give.
pub const FORMAT_VERSION: &str = "nbagent-episode-2";
/// PerAct's `demo_augmentation_every_n = 10` counts RLBench observations, recorded at 20 Hz;
/// our physics runs at 120 Hz, so training pairs also start every 60 physics steps (0.5 s).
pub const START_EVERY: usize = 60;

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("cannot read episode file {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write episode file {path}: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("episode file {path} is corrupt or truncated: {reason}")]
    Corrupt { path: PathBuf, reason: String },
    #[error("episode file {path} has format `{found}`, this build reads `{expected}`: re-run `nbagent demos`")]
    Version { path: PathBuf, found: String, expected: String },
    #[error(
        "episode file {path} was recorded in version {found} of {skill}'s scene, this build's is {expected}: re-run \
         `nbagent demos --skills {skill}`"
    )]
    Scene { path: PathBuf, skill: String, found: u32, expected: u32 },
}

const HEADER_KEY: &str = "nbagent";

/// The episode's header, stored as JSON in the file's metadata.
#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Header {
    format: String,
    skill: String,
    suite: String,
    variation: usize,
    seed: u64,
    instruction: String,
    success: bool,
    segmentation: Vec<String>,
    /// The skill's scene version (`SkillSpec::scene`); absent (and not written) for version 1,
    /// so the files of skills whose scene never changed keep their bytes.
    #[serde(default = "scene_one", skip_serializing_if = "is_scene_one")]
    scene: u32,
}

fn scene_one() -> u32 {
    1
}

fn is_scene_one(v: &u32) -> bool {
    *v == 1
}

/// The scene version this build's skill `name` records (1 for a name it does not know, which
/// reading refuses elsewhere).
fn scene_of(name: &str) -> u32 {
    crate::sim::tasks::lookup(name).map_or(1, |s| s.scene)
}

/// Front-camera images at the recorded frames.
#[derive(Debug, Clone, PartialEq)]
pub struct Frames {
    pub width: usize,
    pub height: usize,
    /// Physics step of each frame.
    pub steps: Vec<usize>,
    /// `[F, H, W, 3]`.
    pub rgb: Vec<u8>,
    /// `[F, H, W]`, metres along the optical axis, 0 = no surface.
    pub depth: Vec<f32>,
    /// `[F, H, W]` segmentation ids.
    pub seg: Vec<u16>,
    /// Row-major K (3x3) and camera-to-world pose (4x4, column-major as glam's `Mat4`).
    pub intrinsics: [f32; 9],
    pub extrinsics: [f32; 16],
    /// The NeRF views (GNFactor's ring) at the same frames: `[F, V, S, S, 3]` RGB, one K for
    /// all views and a camera-to-world pose (4x4, column-major) per view.
    pub view_size: usize,
    pub view_rgb: Vec<u8>,
    pub view_intrinsics: [f32; 9],
    pub view_extrinsics: Vec<[f32; 16]>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub skill: String,
    pub suite: String,
    pub variation: usize,
    pub seed: u64,
    pub instruction: String,
    pub success: bool,
    /// Names of the segmentation ids (index 0 is the background).
    pub segmentation: Vec<String>,
    pub states: Vec<GripperState>,
    pub keyframes: Vec<usize>,
    pub frames: Frames,
}

/// The frames the training pairs need: every `START_EVERY` steps and every keyframe.
pub fn needed_frames(steps: usize, keyframes: &[usize]) -> Vec<usize> {
    let mut f: Vec<usize> = (0..steps).step_by(START_EVERY).chain(keyframes.iter().copied()).collect();
    f.sort_unstable();
    f.dedup();
    f
}

/// Little-endian bytes of plain numbers (safetensors' byte order).
trait LeBytes: Copy {
    fn extend_le(self, out: &mut Vec<u8>);
}
impl LeBytes for f32 {
    fn extend_le(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}
impl LeBytes for i64 {
    fn extend_le(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}
impl LeBytes for u16 {
    fn extend_le(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}
fn le<T: LeBytes>(v: &[T]) -> Vec<u8> {
    let mut out = Vec::with_capacity(std::mem::size_of_val(v));
    for x in v {
        x.extend_le(&mut out);
    }
    out
}

impl Episode {
    pub fn to_bytes(&self) -> Result<Vec<u8>, safetensors::SafeTensorError> {
        let n = self.states.len();
        let pose: Vec<f32> = self
            .states
            .iter()
            .flat_map(|s| {
                let q = s.rotation;
                [s.position.x, s.position.y, s.position.z, q.x, q.y, q.z, q.w]
            })
            .collect();
        let open: Vec<f32> = self.states.iter().map(|s| s.open_amount).collect();
        let ignore: Vec<u8> = self.states.iter().map(|s| s.ignore_collisions as u8).collect();
        let keys: Vec<i64> = self.keyframes.iter().map(|&k| k as i64).collect();
        let f = &self.frames;
        let steps: Vec<i64> = f.steps.iter().map(|&k| k as i64).collect();
        let nf = f.steps.len();
        let (h, w) = (f.height, f.width);
        let (pose, open, keys, steps) = (le(&pose), le(&open), le(&keys), le(&steps));
        let (depth, seg, intr, extr) = (le(&f.depth), le(&f.seg), le(&f.intrinsics), le(&f.extrinsics));
        let nv = f.view_extrinsics.len();
        let (vintr, vextr) = (le(&f.view_intrinsics), le(&f.view_extrinsics.concat()));
        let tensors: Vec<(&str, TensorView)> = vec![
            ("gripper_pose", TensorView::new(Dtype::F32, vec![n, 7], &pose)?),
            ("gripper_open_amount", TensorView::new(Dtype::F32, vec![n], &open)?),
            ("ignore_collisions", TensorView::new(Dtype::U8, vec![n], &ignore)?),
            ("keyframes", TensorView::new(Dtype::I64, vec![self.keyframes.len()], &keys)?),
            ("frame_steps", TensorView::new(Dtype::I64, vec![nf], &steps)?),
            ("front_rgb", TensorView::new(Dtype::U8, vec![nf, h, w, 3], &f.rgb)?),
            ("front_depth", TensorView::new(Dtype::F32, vec![nf, h, w], &depth)?),
            ("front_seg", TensorView::new(Dtype::U16, vec![nf, h, w], &seg)?),
            ("front_intrinsics", TensorView::new(Dtype::F32, vec![3, 3], &intr)?),
            ("front_extrinsics", TensorView::new(Dtype::F32, vec![4, 4], &extr)?),
            ("view_rgb", TensorView::new(Dtype::U8, vec![nf, nv, f.view_size, f.view_size, 3], &f.view_rgb)?),
            ("view_intrinsics", TensorView::new(Dtype::F32, vec![3, 3], &vintr)?),
            ("view_extrinsics", TensorView::new(Dtype::F32, vec![nv, 4, 4], &vextr)?),
        ];
        // one metadata key holding the header as JSON: safetensors keeps metadata in a HashMap,
        // whose order (and so the file's bytes) would change from run to run with several keys
        let header = Header {
            format: FORMAT_VERSION.to_string(),
            skill: self.skill.clone(),
            suite: self.suite.clone(),
            variation: self.variation,
            seed: self.seed,
            instruction: self.instruction.clone(),
            success: self.success,
            segmentation: self.segmentation.clone(),
            scene: scene_of(&self.skill),
        };
        let mut meta = HashMap::new();
        meta.insert(HEADER_KEY.to_string(), serde_json::to_string(&header).unwrap_or_default());
        safetensors::tensor::serialize(tensors, Some(meta))
    }

    /// Write atomically: a reader never sees a half-written file.
    pub fn write(&self, path: &Path) -> Result<u64, DataError> {
        let bytes = self
            .to_bytes()
            .map_err(|e| DataError::Write { path: path.to_path_buf(), source: std::io::Error::other(e.to_string()) })?;
        crate::util::write_atomic(path, &bytes)
            .map_err(|source| DataError::Write { path: path.to_path_buf(), source })?;
        Ok(bytes.len() as u64)
    }

    pub fn read(path: &Path) -> Result<Episode, DataError> {
        let bytes = std::fs::read(path).map_err(|source| DataError::Read { path: path.to_path_buf(), source })?;
        Episode::from_bytes(&bytes, path)
    }

    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Episode, DataError> {
        let r = Reader::new(bytes, path)?;
        let header = r.header(bytes)?;
        let expected = scene_of(&header.skill);
        if header.scene != expected {
            return Err(DataError::Scene {
                path: path.to_path_buf(),
                skill: header.skill,
                found: header.scene,
                expected,
            });
        }
        let states = r.states()?;
        let n = states.len();
        let keyframes = r.steps("keyframes", "keyframe", n)?;
        let frames = r.frames(r.steps("frame_steps", "frame", n)?)?;
        Ok(Episode {
            skill: header.skill,
            suite: header.suite,
            variation: header.variation,
            seed: header.seed,
            instruction: header.instruction,
            success: header.success,
            segmentation: header.segmentation,
            states,
            keyframes,
            frames,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;
    use crate::sim::tasks;

    fn recorded() -> Episode {
        let cfg = SimConfig::default_preset();
        let spec = tasks::lookup("pick_up_cup").unwrap();
        super::super::record::record_expert(spec, &cfg, 2, 5, true).unwrap().0
    }

    #[test]
    fn episode_round_trips_through_its_file() {
        let ep = recorded();
        assert!(ep.success);
        assert!(ep.instruction.contains(tasks::common::COLORS[5].0), "{}", ep.instruction);
        assert_eq!(ep.frames.steps, needed_frames(ep.states.len(), &ep.keyframes));
        assert!(ep.frames.steps.contains(&0) && ep.keyframes.iter().all(|k| ep.frames.steps.contains(k)));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ep_0000.safetensors");
        let bytes = ep.write(&path).unwrap();
        assert_eq!(bytes, std::fs::metadata(&path).unwrap().len());
        let back = Episode::read(&path).unwrap();
        assert_eq!(back, ep);
    }

    #[test]
    fn truncated_file_is_refused_by_name() {
        let ep = recorded();
        let bytes = ep.to_bytes().unwrap();
        for cut in [10usize, bytes.len() / 2, bytes.len() - 1] {
            let err = Episode::from_bytes(&bytes[..cut], Path::new("data/x/ep_0007.safetensors")).unwrap_err();
            let msg = err.to_string();
            assert!(matches!(err, DataError::Corrupt { .. }), "{msg}");
            assert!(msg.contains("ep_0007.safetensors") && msg.contains("corrupt"), "{msg}");
        }
    }

    /// A recorded episode cut to its first frame (a small file).
    fn one_frame() -> Episode {
        let mut ep = recorded();
        ep.frames.steps.truncate(1);
        let n = ep.frames.width * ep.frames.height;
        ep.frames.rgb.truncate(3 * n);
        ep.frames.depth.truncate(n);
        ep.frames.seg.truncate(n);
        let v = ep.frames.view_extrinsics.len() * ep.frames.view_size * ep.frames.view_size * 3;
        ep.frames.view_rgb.truncate(v);
        ep
    }

    #[test]
    fn other_format_version_is_refused() {
        let ep = one_frame();
        let bytes = ep.to_bytes().unwrap();
        // rewrite the version string in the header (same length keeps the header valid)
        let text = String::from_utf8_lossy(&bytes[..2000.min(bytes.len())]).into_owned();
        assert!(text.contains(FORMAT_VERSION));
        let mut bad = bytes.clone();
        let at = bytes.windows(FORMAT_VERSION.len()).position(|w| w == FORMAT_VERSION.as_bytes()).unwrap();
        bad[at + FORMAT_VERSION.len() - 1] = b'9';
        let err = Episode::from_bytes(&bad, Path::new("old.safetensors")).unwrap_err();
        assert!(matches!(err, DataError::Version { .. }), "{err}");
        assert!(err.to_string().contains("nbagent-episode-9"), "{err}");
    }

    /// A skill whose scene changed (version 2) writes its version in the header and refuses an
    /// episode without it (recorded in the old scene); a skill of version 1 writes none, so its
    /// files keep the bytes they had before versions existed.
    #[test]
    fn an_episode_of_an_older_scene_is_refused() {
        let mut ep = one_frame();
        assert_eq!(crate::sim::tasks::lookup(&ep.skill).unwrap().scene, 1, "{}", ep.skill);
        let bytes = ep.to_bytes().unwrap();
        // the header is a JSON string inside the file's JSON metadata: its quotes are escaped
        let key: &[u8] = b"\\\"scene\\\":";
        assert!(!bytes.windows(key.len()).any(|w| w == key));
        // the same episode as water_plants (version 2): written with its version, read back
        ep.skill = "water_plants".into();
        let bytes = ep.to_bytes().unwrap();
        let at = bytes.windows(key.len()).position(|w| w == key).expect("the scene field in the header");
        assert_eq!(bytes[at + key.len()], b'2');
        assert_eq!(Episode::from_bytes(&bytes, Path::new("new.safetensors")).unwrap().skill, "water_plants");
        // as recorded in the old scene (version 1): refused, naming what to do
        let mut old = bytes.clone();
        old[at + key.len()] = b'1';
        let err = Episode::from_bytes(&old, Path::new("old.safetensors")).unwrap_err();
        assert!(matches!(err, DataError::Scene { found: 1, expected: 2, .. }), "{err}");
        assert!(err.to_string().contains("nbagent demos --skills water_plants"), "{err}");
    }

    #[test]
    fn missing_file_is_named() {
        let err = Episode::read(Path::new("no/such/ep.safetensors")).unwrap_err();
        assert!(err.to_string().contains("no/such/ep.safetensors"), "{err}");
    }
}

/// An episode file being read: its tensors by name and type, every failure naming the file.
struct Reader<'a> {
    st: safetensors::SafeTensors<'a>,
    path: &'a Path,
}

fn f32s(t: &TensorView) -> Vec<f32> {
    t.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

fn i64s(t: &TensorView) -> Vec<i64> {
    t.data().chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8]))).collect()
}

impl<'a> Reader<'a> {
    fn new(bytes: &'a [u8], path: &'a Path) -> Result<Reader<'a>, DataError> {
        let corrupt = |reason: String| DataError::Corrupt { path: path.to_path_buf(), reason };
        let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| corrupt(e.to_string()))?;
        Ok(Reader { st, path })
    }

    fn corrupt(&self, reason: String) -> DataError {
        DataError::Corrupt { path: self.path.to_path_buf(), reason }
    }

    /// The JSON header, its format version checked first, so that a file of another version
    /// says so rather than "corrupt".
    fn header(&self, bytes: &[u8]) -> Result<Header, DataError> {
        let (_, header) = safetensors::SafeTensors::read_metadata(bytes).map_err(|e| self.corrupt(e.to_string()))?;
        let meta = header.metadata().clone().ok_or_else(|| self.corrupt("no metadata header".into()))?;
        let text = meta.get(HEADER_KEY).ok_or_else(|| self.corrupt(format!("metadata `{HEADER_KEY}` missing")))?;
        let format = serde_json::from_str::<serde_json::Value>(text)
            .ok()
            .and_then(|v| v.get("format").and_then(|f| f.as_str()).map(str::to_string))
            .ok_or_else(|| self.corrupt("header has no format version".into()))?;
        if format != FORMAT_VERSION {
            return Err(DataError::Version {
                path: self.path.to_path_buf(),
                found: format,
                expected: FORMAT_VERSION.into(),
            });
        }
        serde_json::from_str(text).map_err(|e| self.corrupt(format!("header: {e}")))
    }

    fn tensor(&self, name: &str, dtype: Dtype) -> Result<TensorView<'a>, DataError> {
        let t = self.st.tensor(name).map_err(|_| self.corrupt(format!("tensor `{name}` missing")))?;
        if t.dtype() != dtype {
            return Err(self.corrupt(format!("tensor `{name}` is {:?}, expected {dtype:?}", t.dtype())));
        }
        Ok(t)
    }

    /// The gripper's state at every physics step.
    fn states(&self) -> Result<Vec<GripperState>, DataError> {
        let pose_t = self.tensor("gripper_pose", Dtype::F32)?;
        let n = pose_t.shape().first().copied().unwrap_or(0);
        if pose_t.shape() != [n, 7] {
            return Err(self.corrupt(format!("gripper_pose has shape {:?}", pose_t.shape())));
        }
        let pose = f32s(&pose_t);
        let open = f32s(&self.tensor("gripper_open_amount", Dtype::F32)?);
        let ignore = self.tensor("ignore_collisions", Dtype::U8)?.data().to_vec();
        if open.len() != n || ignore.len() != n {
            return Err(self.corrupt("per-step tensors disagree on the step count".into()));
        }
        Ok((0..n)
            .map(|i| {
                let p = &pose[7 * i..7 * i + 7];
                GripperState {
                    position: Vector::new(p[0], p[1], p[2]),
                    rotation: Rotation::from_xyzw(p[3], p[4], p[5], p[6]),
                    open_amount: open[i],
                    ignore_collisions: ignore[i] != 0,
                }
            })
            .collect())
    }

    /// Step indices (of `n` steps) stored in tensor `name`.
    fn steps(&self, name: &str, what: &str, n: usize) -> Result<Vec<usize>, DataError> {
        i64s(&self.tensor(name, Dtype::I64)?)
            .into_iter()
            .map(|k| {
                usize::try_from(k)
                    .ok()
                    .filter(|&k| k < n.max(1))
                    .ok_or_else(|| self.corrupt(format!("{what} index {k} out of range")))
            })
            .collect()
    }

    /// The camera frames at `steps`: the front RGB-D camera and its segmentation, and the views.
    fn frames(&self, steps: Vec<usize>) -> Result<Frames, DataError> {
        let rgb_t = self.tensor("front_rgb", Dtype::U8)?;
        let shape = rgb_t.shape().to_vec();
        if shape.len() != 4 || shape[0] != steps.len() || shape[3] != 3 {
            return Err(self.corrupt(format!("front_rgb has shape {shape:?}")));
        }
        let (h, w) = (shape[1], shape[2]);
        let depth_t = self.tensor("front_depth", Dtype::F32)?;
        let seg_t = self.tensor("front_seg", Dtype::U16)?;
        if depth_t.shape() != [steps.len(), h, w] || seg_t.shape() != [steps.len(), h, w] {
            return Err(self.corrupt("front_depth / front_seg shapes disagree with front_rgb".into()));
        }
        let intr = f32s(&self.tensor("front_intrinsics", Dtype::F32)?);
        let extr = f32s(&self.tensor("front_extrinsics", Dtype::F32)?);
        if intr.len() != 9 || extr.len() != 16 {
            return Err(self.corrupt("camera tensors have the wrong size".into()));
        }
        let vrgb_t = self.tensor("view_rgb", Dtype::U8)?;
        let vshape = vrgb_t.shape().to_vec();
        if vshape.len() != 5 || vshape[0] != steps.len() || vshape[2] != vshape[3] || vshape[4] != 3 {
            return Err(self.corrupt(format!("view_rgb has shape {vshape:?}")));
        }
        let (nv, vs) = (vshape[1], vshape[2]);
        let vintr = f32s(&self.tensor("view_intrinsics", Dtype::F32)?);
        let vextr = f32s(&self.tensor("view_extrinsics", Dtype::F32)?);
        if vintr.len() != 9 || vextr.len() != 16 * nv {
            return Err(self.corrupt("view camera tensors have the wrong size".into()));
        }
        let mut view_intrinsics = [0.0; 9];
        view_intrinsics.copy_from_slice(&vintr);
        let view_extrinsics = vextr.chunks_exact(16).map(|c| c.try_into().unwrap_or([0.0; 16])).collect();
        let mut intrinsics = [0.0; 9];
        intrinsics.copy_from_slice(&intr);
        let mut extrinsics = [0.0; 16];
        extrinsics.copy_from_slice(&extr);
        Ok(Frames {
            width: w,
            height: h,
            steps,
            rgb: rgb_t.data().to_vec(),
            depth: f32s(&depth_t),
            seg: seg_t.data().chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect(),
            intrinsics,
            extrinsics,
            view_size: vs,
            view_rgb: vrgb_t.data().to_vec(),
            view_intrinsics,
            view_extrinsics,
        })
    }
}
