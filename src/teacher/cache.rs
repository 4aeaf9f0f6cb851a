//! SSR's semantic targets: the teacher's feature map of every recorded NeRF view of an episode,
//! computed once and cached next to the episode, so that training reads them instead of running
//! the network.
//!
//! The map is EfficientNet-Lite0's block `BLOCK` output for the view upsampled 2x (`view_features`):
//! 112 channels at stride 16 of the upsampled view, so 8 x 8 for the recorded 64-pixel views, each
//! cell covering 8 x 8 of the view's pixels. The cache holds the network's values; training divides
//! them by `SCALE` (their rms over Kitchen's training views, docs/ssr.md), so that the semantic loss
//! of a renderer that predicts zero is about 1 whatever the block.
//!
//! A cache file `<episode dir>/teacher/<NAME>-b<BLOCK>/<episode file name>` is safetensors: one
//! f16 tensor `features` `[frames, views, c, h, w]` (every recorded frame, every ring view) and a
//! header naming the cache format, the teacher, its weights' sha256, the block, the scale, the
//! episode file's sha256 and its frame steps. A file whose header differs from what the episode and
//! the teacher give now is stale and rebuilt; one that does not parse is an error naming it.

use super::efficientnet::Lite0;
use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use half::f16;
use safetensors::tensor::TensorView;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The teacher's name in `[ssr] teacher` and in the cache's folder.
pub const NAME: &str = "efficientnet-lite0";
/// The block whose output is the target (0-based, of 16): the last of the 112-channel stage.
pub const BLOCK: usize = 10;
/// Channels of block `BLOCK`'s map (checked when the weights load).
pub const CHANNELS: usize = 112;
/// The target's divisor (applied when training reads a cache): the rms of block `BLOCK`'s
/// features over Kitchen's training views (`nbagent teacher --suite kitchen`).
/// 5.07 over 20 of them (2 a skill, 6,951 views), rounded.
pub const SCALE: f32 = 5.0;
/// Views run through the network at once.
const CHUNK: usize = 7;
const FORMAT: &str = "1";

/// The semantic teacher as SSR uses it.
pub struct Teacher {
    net: Lite0,
    channels: usize,
}

impl Teacher {
    /// EfficientNet-Lite0 from the cache (`teacher::lite0_weights`: fetched when missing, its hash
    /// checked before it is read).
    pub fn load(cache: &Path) -> Result<Teacher> {
        let net = Lite0::new(&super::lite0_weights(cache)?)?;
        let probe = Tensor::zeros((1, 3, 32, 32), candle_core::DType::F32, &Device::Cpu)?;
        let channels = net.block(&probe, BLOCK)?.dim(1)?;
        if channels != CHANNELS {
            bail!("EfficientNet-Lite0's block {BLOCK} has {channels} channels, expected {CHANNELS}");
        }
        Ok(Teacher { net, channels })
    }

    /// Channels of a target.
    pub fn channels(&self) -> usize {
        self.channels
    }

    /// Side of the map of an `s`-pixel view (the view upsampled 2x, stride 16).
    pub fn side(s: usize) -> usize {
        (2 * s).div_ceil(16)
    }

    /// The maps of `n` consecutive `s x s` RGB views (`rgb`: `n * s * s * 3` bytes), as the
    /// network gives them: `[n, c, h, w]` row-major.
    pub fn maps(&self, rgb: &[u8], n: usize, s: usize) -> Result<Vec<f32>> {
        let one = s * s * 3;
        if rgb.len() != n * one {
            bail!("{n} views of {s} x {s} need {} bytes, got {}", n * one, rgb.len());
        }
        let mut out = Vec::with_capacity(n * self.channels * Self::side(s).pow(2));
        for start in (0..n).step_by(CHUNK) {
            let k = CHUNK.min(n - start);
            let planar: Vec<f32> = (0..k)
                .flat_map(|v| (0..3).map(move |c| (v, c)))
                .flat_map(|(v, c)| (0..s * s).map(move |i| (v, c, i)))
                .map(|(v, c, i)| rgb[(start + v) * one + i * 3 + c] as f32 / 255.0)
                .collect();
            let img = Tensor::from_vec(planar, (k, 3, s, s), &Device::Cpu)?.upsample_nearest2d(2 * s, 2 * s)?;
            let m = self.net.block(&img, BLOCK)?;
            out.extend(m.flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(out)
    }
}

/// The teacher loaded on first use and shared by the threads that load episodes, so that a run
/// whose caches are all current never reads the weights.
pub struct LazyTeacher {
    cache: PathBuf,
    cell: std::sync::OnceLock<std::result::Result<std::sync::Arc<Teacher>, String>>,
}

impl LazyTeacher {
    /// The teacher whose weights live in (or are fetched into) `cache`.
    pub fn new(cache: &Path) -> LazyTeacher {
        LazyTeacher { cache: cache.to_path_buf(), cell: std::sync::OnceLock::new() }
    }

    /// A teacher already loaded (the policy's, with `teacher_voxels`), so that the caches are built
    /// by the same network without reading its weights again.
    pub fn loaded(cache: &Path, teacher: std::sync::Arc<Teacher>) -> LazyTeacher {
        let cell = std::sync::OnceLock::new();
        let _ = cell.set(Ok(teacher));
        LazyTeacher { cache: cache.to_path_buf(), cell }
    }

    pub fn get(&self) -> Result<std::sync::Arc<Teacher>> {
        self.cell
            .get_or_init(|| Teacher::load(&self.cache).map(std::sync::Arc::new).map_err(|e| format!("{e:#}")))
            .clone()
            .map_err(|e| anyhow::anyhow!(e))
    }
}

/// An episode's cached maps: `[frames, views, c, h, w]` in f16, frame `i` at step `steps[i]`.
#[derive(Debug, Clone)]
pub struct EpisodeMaps {
    pub steps: Vec<usize>,
    pub views: usize,
    pub dims: (usize, usize, usize),
    pub data: Vec<f16>,
}

impl EpisodeMaps {
    /// The map of view `v` at frame index `i`: `c * h * w` values.
    pub fn map(&self, i: usize, v: usize) -> &[f16] {
        let (c, h, w) = self.dims;
        let n = c * h * w;
        let at = (i * self.views + v) * n;
        &self.data[at..at + n]
    }
}

/// Where the cache of `episode` lives.
pub fn cache_path(episode: &Path) -> PathBuf {
    let dir = episode.parent().unwrap_or(Path::new("."));
    dir.join("teacher").join(format!("{NAME}-b{BLOCK}")).join(episode.file_name().unwrap_or_default())
}

/// The header a cache of this episode must have.
fn header(episode_sha: &str, steps: &[usize]) -> HashMap<String, String> {
    let steps: Vec<String> = steps.iter().map(|s| s.to_string()).collect();
    HashMap::from([
        ("format".to_string(), FORMAT.to_string()),
        ("teacher".to_string(), NAME.to_string()),
        ("weights_sha256".to_string(), super::LITE0_SHA256.to_string()),
        ("block".to_string(), BLOCK.to_string()),
        ("episode_sha256".to_string(), episode_sha.to_string()),
        ("steps".to_string(), steps.join(",")),
    ])
}

/// Whether a cache was read or had to be built.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Origin {
    Read,
    Built,
}

/// The maps of the episode in `file` (whose bytes are `bytes`, parsed as `ep`): read from its cache
/// when that was made from these bytes by this teacher, computed (and the cache rewritten) when it
/// is missing or stale. `teacher` is only loaded when a map must be computed.
pub fn episode_maps(
    teacher: &LazyTeacher,
    file: &Path,
    bytes: &[u8],
    ep: &crate::data::episode::Episode,
) -> Result<(EpisodeMaps, Origin)> {
    let f = &ep.frames;
    let (nv, s) = (f.view_extrinsics.len(), f.view_size);
    if nv == 0 || f.view_rgb.len() != f.steps.len() * nv * s * s * 3 {
        bail!("{}: SSR's teacher needs the NeRF views, which this episode does not hold", file.display());
    }
    let want = header(&crate::lang::sha256_hex(bytes), &f.steps);
    cached(teacher, &cache_path(file), want, &f.steps, nv, s, &f.view_rgb)
}

/// Where the cache of the front camera's maps of `episode` lives (`teacher_voxels`).
pub fn front_cache_path(episode: &Path) -> PathBuf {
    let dir = episode.parent().unwrap_or(Path::new("."));
    dir.join("teacher").join(format!("{NAME}-b{BLOCK}-front")).join(episode.file_name().unwrap_or_default())
}

/// The teacher's maps of the front camera's image at every recorded frame of the episode
/// (`[frames, 1, c, h, w]`; 16 x 16 for the 128-pixel camera), cached as [`episode_maps`]' are,
/// in a folder of their own: what `teacher_voxels` lifts into the grid.
pub fn front_maps(
    teacher: &LazyTeacher,
    file: &Path,
    bytes: &[u8],
    ep: &crate::data::episode::Episode,
) -> Result<(EpisodeMaps, Origin)> {
    let f = &ep.frames;
    if f.width != f.height || f.rgb.len() != f.steps.len() * f.width * f.height * 3 {
        bail!(
            "{}: the front camera's frames are {} x {} with {} bytes for {} frames; the teacher's lifted features need square images",
            file.display(),
            f.width,
            f.height,
            f.rgb.len(),
            f.steps.len()
        );
    }
    let mut want = header(&crate::lang::sha256_hex(bytes), &f.steps);
    want.insert("images".to_string(), "front".to_string());
    cached(teacher, &front_cache_path(file), want, &f.steps, 1, f.width, &f.rgb)
}

/// The maps of `views` `s x s` images a frame (`rgb`, frame after frame) from the cache at `path`
/// when its header is `want`, else computed and written there.
fn cached(
    teacher: &LazyTeacher,
    path: &Path,
    want: HashMap<String, String>,
    steps: &[usize],
    views: usize,
    s: usize,
    rgb: &[u8],
) -> Result<(EpisodeMaps, Origin)> {
    if path.exists() {
        let stored = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
        if let Some(maps) = read(&stored, path, &want, steps.to_vec(), views)? {
            return Ok((maps, Origin::Read));
        }
    }
    let t = teacher.get()?;
    let side = Teacher::side(s);
    let mut data = Vec::with_capacity(steps.len() * views * t.channels() * side * side);
    let per_frame = views * s * s * 3;
    for i in 0..steps.len() {
        data.extend(t.maps(&rgb[i * per_frame..(i + 1) * per_frame], views, s)?.into_iter().map(f16::from_f32));
    }
    let maps = EpisodeMaps { steps: steps.to_vec(), views, dims: (t.channels(), side, side), data };
    write(&maps, path, want)?;
    Ok((maps, Origin::Built))
}

fn write(maps: &EpisodeMaps, path: &Path, header: HashMap<String, String>) -> Result<()> {
    let (c, h, w) = maps.dims;
    let bytes: Vec<u8> = maps.data.iter().flat_map(|x| x.to_le_bytes()).collect();
    let view = TensorView::new(safetensors::Dtype::F16, vec![maps.steps.len(), maps.views, c, h, w], &bytes)?;
    let out = safetensors::tensor::serialize([("features", view)], Some(header))?;
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    crate::util::write_atomic(path, &out).with_context(|| format!("cannot write {}", path.display()))
}

/// The maps of a cache file, `None` when its header is not `want` (stale).
fn read(
    bytes: &[u8],
    path: &Path,
    want: &HashMap<String, String>,
    steps: Vec<usize>,
    views: usize,
) -> Result<Option<EpisodeMaps>> {
    let corrupt =
        |why: String| anyhow::anyhow!("{}: not a teacher cache ({why}); delete it to rebuild", path.display());
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).map_err(|e| corrupt(e.to_string()))?;
    if meta.metadata().as_ref() != Some(want) {
        return Ok(None);
    }
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| corrupt(e.to_string()))?;
    let t = st.tensor("features").map_err(|e| corrupt(e.to_string()))?;
    let shape = t.shape();
    if t.dtype() != safetensors::Dtype::F16 || shape.len() != 5 || shape[0] != steps.len() || shape[1] != views {
        return Err(corrupt(format!(
            "features {:?} {shape:?}, expected f16 [{}, {views}, c, h, w]",
            t.dtype(),
            steps.len()
        )));
    }
    let data = t.data().chunks_exact(2).map(|b| f16::from_le_bytes([b[0], b[1]])).collect();
    Ok(Some(EpisodeMaps { steps, views, dims: (shape[2], shape[3], shape[4]), data }))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A cache round-trips, and a header that differs in any field reads as stale.
    #[test]
    fn a_cache_reads_back_and_a_changed_header_is_stale() {
        let dir = std::env::temp_dir().join(format!("nbagent-teacher-cache-{}", std::process::id()));
        let path = dir.join("ep_0000.safetensors");
        let data: Vec<f16> = (0..2 * 3 * 4 * 2 * 2).map(|i| f16::from_f32(i as f32 * 0.25 - 3.0)).collect();
        let maps = EpisodeMaps { steps: vec![0, 5], views: 3, dims: (4, 2, 2), data };
        let want = header("abc", &maps.steps);
        write(&maps, &path, want.clone()).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let back = read(&bytes, &path, &want, vec![0, 5], 3).unwrap().unwrap();
        assert_eq!(back.dims, (4, 2, 2));
        assert_eq!(back.data, maps.data);
        assert_eq!(back.map(1, 2), &maps.data[5 * 16..6 * 16]);
        for (k, v) in [("episode_sha256", "abd"), ("steps", "0,6"), ("block", "9")] {
            let mut other = want.clone();
            other.insert(k.into(), v.into());
            assert!(read(&bytes, &path, &other, vec![0, 5], 3).unwrap().is_none(), "{k}");
        }
        // the front camera's maps live in a folder of their own, and a header without their
        // `images` entry (the ring's) is stale for them
        let front = front_cache_path(&path);
        assert_ne!(front, cache_path(&path));
        assert!(front.to_string_lossy().contains("-front"));
        let mut front_want = want.clone();
        front_want.insert("images".into(), "front".into());
        assert!(read(&bytes, &path, &front_want, vec![0, 5], 3).unwrap().is_none());
        let err = read(b"not a cache", &path, &want, vec![0, 5], 3).unwrap_err().to_string();
        assert!(err.contains("not a teacher cache"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
