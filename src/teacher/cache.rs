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
//! Only the maps training reads are computed (`Wanted`): the frames its pairs observe and the
//! `[ssr] views` ring views it keeps, not every recorded frame's every view.
//!
//! A cache file `<episode dir>/teacher/<NAME>-b<BLOCK>/<episode file name>` is safetensors: one
//! f16 tensor `features` `[frames, views, c, h, w]` and a header naming the cache format, the
//! teacher, its weights' sha256, the block and the episode file's sha256 (its identity), and the
//! frame steps and ring views it holds. A file whose identity differs from what the episode and the
//! teacher give now is stale and rebuilt; one that lacks wanted maps is completed (what it held is
//! kept, not computed again); one that does not parse is an error naming it.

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
const FORMAT: &str = "2";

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

/// An episode's maps: `[frames, views, c, h, w]` in f16, frame `i` at step `steps[i]`, view `j`
/// the ring's view `views[j]` (the front camera's maps have the one view 0).
#[derive(Debug, Clone)]
pub struct EpisodeMaps {
    pub steps: Vec<usize>,
    pub views: Vec<usize>,
    pub dims: (usize, usize, usize),
    pub data: Vec<f16>,
}

impl EpisodeMaps {
    /// The map of the `j`-th view held at frame index `i`: `c * h * w` values.
    pub fn map(&self, i: usize, j: usize) -> &[f16] {
        let (c, h, w) = self.dims;
        let n = c * h * w;
        let at = (i * self.views.len() + j) * n;
        &self.data[at..at + n]
    }

    /// The map of ring view `view` at step `step`, when these maps hold it.
    pub fn at(&self, step: usize, view: usize) -> Option<&[f16]> {
        let i = self.steps.binary_search(&step).ok()?;
        let j = self.views.binary_search(&view).ok()?;
        Some(self.map(i, j))
    }

    /// Whether every map of `steps` x `views` is held.
    fn covers(&self, steps: &[usize], views: &[usize]) -> bool {
        steps.iter().all(|s| self.steps.binary_search(s).is_ok())
            && views.iter().all(|v| self.views.binary_search(v).is_ok())
    }

    /// The maps of `steps` x `views` (both held, sorted).
    fn subset(&self, steps: &[usize], views: &[usize]) -> EpisodeMaps {
        let mut data = Vec::with_capacity(steps.len() * views.len() * self.dims.0 * self.dims.1 * self.dims.2);
        for &s in steps {
            for &v in views {
                data.extend_from_slice(self.at(s, v).expect("a subset of held maps"));
            }
        }
        EpisodeMaps { steps: steps.to_vec(), views: views.to_vec(), dims: self.dims, data }
    }
}

/// Which maps of an episode training reads: the frames at `steps` (the observations of its
/// training pairs) and the ring views `views` (`[ssr] views` of them, evenly spaced). Only these
/// go through the network; a cache holding others keeps them, and one lacking some is completed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Wanted {
    pub steps: Vec<usize>,
    pub views: Vec<usize>,
}

impl Wanted {
    /// `steps` x `views`, sorted, each once.
    pub fn new(mut steps: Vec<usize>, mut views: Vec<usize>) -> Wanted {
        steps.sort_unstable();
        steps.dedup();
        views.sort_unstable();
        views.dedup();
        Wanted { steps, views }
    }
}

/// Where the cache of `episode` lives.
pub fn cache_path(episode: &Path) -> PathBuf {
    let dir = episode.parent().unwrap_or(Path::new("."));
    dir.join("teacher").join(format!("{NAME}-b{BLOCK}")).join(episode.file_name().unwrap_or_default())
}

/// What a cache of this episode must say of itself to be current: the format, the teacher, its
/// weights, the block and the episode file's hash. The steps and views it holds (`steps`, `views`)
/// are the rest of its header.
fn identity(episode_sha: &str) -> HashMap<String, String> {
    HashMap::from([
        ("format".to_string(), FORMAT.to_string()),
        ("teacher".to_string(), NAME.to_string()),
        ("weights_sha256".to_string(), super::LITE0_SHA256.to_string()),
        ("block".to_string(), BLOCK.to_string()),
        ("episode_sha256".to_string(), episode_sha.to_string()),
    ])
}

fn joined(xs: &[usize]) -> String {
    xs.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(",")
}

/// Whether a cache was read or had to be built (some of its maps computed).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Origin {
    Read,
    Built,
}

/// The `want`ed maps of the episode in `file` (whose bytes are `bytes`, parsed as `ep`): read from
/// its cache when that was made from these bytes by this teacher and holds them, computed (and the
/// cache rewritten with them beside what it held) otherwise. `teacher` is only loaded when a map
/// must be computed.
pub fn episode_maps(
    teacher: &LazyTeacher,
    file: &Path,
    bytes: &[u8],
    ep: &crate::data::episode::Episode,
    want: &Wanted,
) -> Result<(EpisodeMaps, Origin)> {
    let f = &ep.frames;
    let (nv, s) = (f.view_extrinsics.len(), f.view_size);
    if nv == 0 || f.view_rgb.len() != f.steps.len() * nv * s * s * 3 {
        bail!("{}: SSR's teacher needs the NeRF views, which this episode does not hold", file.display());
    }
    let images = Images { steps: &f.steps, views: nv, side: s, rgb: &f.view_rgb };
    cached(teacher, &cache_path(file), identity(&crate::lang::sha256_hex(bytes)), &images, want)
}

/// Where the cache of the front camera's maps of `episode` lives (`teacher_voxels`).
pub fn front_cache_path(episode: &Path) -> PathBuf {
    let dir = episode.parent().unwrap_or(Path::new("."));
    dir.join("teacher").join(format!("{NAME}-b{BLOCK}-front")).join(episode.file_name().unwrap_or_default())
}

/// The teacher's maps of the front camera's image at the frames `steps` of the episode
/// (`[frames, 1, c, h, w]`; 16 x 16 for the 128-pixel camera), cached as [`episode_maps`]' are,
/// in a folder of their own: what `teacher_voxels` lifts into the grid.
pub fn front_maps(
    teacher: &LazyTeacher,
    file: &Path,
    bytes: &[u8],
    ep: &crate::data::episode::Episode,
    steps: &[usize],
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
    let mut id = identity(&crate::lang::sha256_hex(bytes));
    id.insert("images".to_string(), "front".to_string());
    let images = Images { steps: &f.steps, views: 1, side: f.width, rgb: &f.rgb };
    cached(teacher, &front_cache_path(file), id, &images, &Wanted::new(steps.to_vec(), vec![0]))
}

/// An episode's recorded images: `views` `side x side` RGB images a frame, frame after frame, the
/// frames at `steps`.
struct Images<'a> {
    steps: &'a [usize],
    views: usize,
    side: usize,
    rgb: &'a [u8],
}

impl Images<'_> {
    fn image(&self, frame: usize, view: usize) -> &[u8] {
        let one = self.side * self.side * 3;
        let at = (frame * self.views + view) * one;
        &self.rgb[at..at + one]
    }
}

/// The `want`ed maps of `images` from the cache at `path` when its header is `id` and it holds them;
/// else the maps it lacks are computed and the cache is rewritten with the union.
fn cached(
    teacher: &LazyTeacher,
    path: &Path,
    id: HashMap<String, String>,
    images: &Images,
    want: &Wanted,
) -> Result<(EpisodeMaps, Origin)> {
    for &s in &want.steps {
        if !images.steps.contains(&s) {
            bail!("{}: no recorded frame at step {s}, whose teacher maps are wanted", path.display());
        }
    }
    if let Some(&v) = want.views.iter().find(|&&v| v >= images.views) {
        bail!("{}: view {v} wanted of an episode of {} view(s)", path.display(), images.views);
    }
    let stored = if path.exists() {
        let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
        read(&bytes, path, &id)?
    } else {
        None
    };
    if let Some(m) = stored.as_ref().filter(|m| m.covers(&want.steps, &want.views)) {
        return Ok((m.subset(&want.steps, &want.views), Origin::Read));
    }
    let (steps, views) = match &stored {
        Some(m) => {
            let u = Wanted::new([&m.steps[..], &want.steps].concat(), [&m.views[..], &want.views].concat());
            (u.steps, u.views)
        }
        None => (want.steps.clone(), want.views.clone()),
    };
    let t = teacher.get()?;
    let side = Teacher::side(images.side);
    let per = t.channels() * side * side;
    let mut data = Vec::with_capacity(steps.len() * views.len() * per);
    for &step in &steps {
        let frame = images.steps.iter().position(|&s| s == step).expect("checked above");
        let missing: Vec<usize> =
            views.iter().copied().filter(|&v| stored.as_ref().and_then(|m| m.at(step, v)).is_none()).collect();
        let rgb: Vec<u8> = missing.iter().flat_map(|&v| images.image(frame, v)).copied().collect();
        let computed = t.maps(&rgb, missing.len(), images.side)?;
        for &v in &views {
            match missing.iter().position(|&m| m == v) {
                Some(k) => data.extend(computed[k * per..(k + 1) * per].iter().map(|&x| f16::from_f32(x))),
                None => data.extend_from_slice(stored.as_ref().and_then(|m| m.at(step, v)).expect("held")),
            }
        }
    }
    let maps = EpisodeMaps { steps, views, dims: (t.channels(), side, side), data };
    let mut header = id;
    header.insert("steps".to_string(), joined(&maps.steps));
    header.insert("views".to_string(), joined(&maps.views));
    write(&maps, path, header)?;
    Ok((maps.subset(&want.steps, &want.views), Origin::Built))
}

fn write(maps: &EpisodeMaps, path: &Path, header: HashMap<String, String>) -> Result<()> {
    let (c, h, w) = maps.dims;
    let bytes: Vec<u8> = maps.data.iter().flat_map(|x| x.to_le_bytes()).collect();
    let view = TensorView::new(safetensors::Dtype::F16, vec![maps.steps.len(), maps.views.len(), c, h, w], &bytes)?;
    let out = safetensors::tensor::serialize([("features", view)], Some(header))?;
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    crate::util::write_atomic(path, &out).with_context(|| format!("cannot write {}", path.display()))
}

/// The maps of a cache file, `None` when its header's identity is not `id` (stale).
fn read(bytes: &[u8], path: &Path, id: &HashMap<String, String>) -> Result<Option<EpisodeMaps>> {
    let corrupt =
        |why: String| anyhow::anyhow!("{}: not a teacher cache ({why}); delete it to rebuild", path.display());
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).map_err(|e| corrupt(e.to_string()))?;
    let Some(header) = meta.metadata().as_ref() else {
        return Ok(None);
    };
    if header.len() != id.len() + 2 || id.iter().any(|(k, v)| header.get(k) != Some(v)) {
        return Ok(None);
    }
    let list = |key: &str| -> Result<Vec<usize>> {
        let text = header.get(key).ok_or_else(|| corrupt(format!("no `{key}` in its header")))?;
        let xs = text
            .split(',')
            .filter(|x| !x.is_empty())
            .map(|x| x.parse::<usize>().map_err(|_| corrupt(format!("`{key}` = {text:?}"))))
            .collect::<Result<Vec<_>>>()?;
        if xs.windows(2).any(|w| w[0] >= w[1]) {
            return Err(corrupt(format!("`{key}` = {text:?} is not increasing")));
        }
        Ok(xs)
    };
    let (steps, views) = (list("steps")?, list("views")?);
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| corrupt(e.to_string()))?;
    let t = st.tensor("features").map_err(|e| corrupt(e.to_string()))?;
    let shape = t.shape();
    if t.dtype() != safetensors::Dtype::F16 || shape.len() != 5 || shape[0] != steps.len() || shape[1] != views.len() {
        return Err(corrupt(format!(
            "features {:?} {shape:?}, expected f16 [{}, {}, c, h, w]",
            t.dtype(),
            steps.len(),
            views.len()
        )));
    }
    let data = t.data().chunks_exact(2).map(|b| f16::from_le_bytes([b[0], b[1]])).collect();
    Ok(Some(EpisodeMaps { steps, views, dims: (shape[2], shape[3], shape[4]), data }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header_of(id: &HashMap<String, String>, m: &EpisodeMaps) -> HashMap<String, String> {
        let mut h = id.clone();
        h.insert("steps".into(), joined(&m.steps));
        h.insert("views".into(), joined(&m.views));
        h
    }

    /// A cache round-trips with the steps and views it holds, serves any subset of them by step and
    /// view, and a header that differs in any field of its identity reads as stale.
    #[test]
    fn a_cache_reads_back_and_a_changed_header_is_stale() {
        let dir = std::env::temp_dir().join(format!("nbagent-teacher-cache-{}", std::process::id()));
        let path = dir.join("ep_0000.safetensors");
        let data: Vec<f16> = (0..2 * 3 * 4 * 2 * 2).map(|i| f16::from_f32(i as f32 * 0.25 - 3.0)).collect();
        let maps = EpisodeMaps { steps: vec![0, 5], views: vec![0, 3, 6], dims: (4, 2, 2), data };
        let id = identity("abc");
        write(&maps, &path, header_of(&id, &maps)).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let back = read(&bytes, &path, &id).unwrap().unwrap();
        assert_eq!((back.steps.clone(), back.views.clone(), back.dims), (vec![0, 5], vec![0, 3, 6], (4, 2, 2)));
        assert_eq!(back.data, maps.data);
        assert_eq!(back.map(1, 2), &maps.data[5 * 16..6 * 16]);
        assert_eq!(back.at(5, 6), Some(&maps.data[5 * 16..6 * 16]));
        assert_eq!(back.at(5, 3), Some(&maps.data[4 * 16..5 * 16]));
        assert_eq!((back.at(4, 3), back.at(5, 2)), (None, None));
        assert!(back.covers(&[5], &[0, 6]) && !back.covers(&[5, 7], &[0]) && !back.covers(&[0], &[1]));
        let sub = back.subset(&[5], &[0, 6]);
        assert_eq!(sub.data, [&maps.data[3 * 16..4 * 16], &maps.data[5 * 16..6 * 16]].concat());
        assert_eq!(sub.at(5, 6), back.at(5, 6));
        for (k, v) in [("episode_sha256", "abd"), ("block", "9"), ("format", "1")] {
            let mut other = id.clone();
            other.insert(k.into(), v.into());
            assert!(read(&bytes, &path, &other).unwrap().is_none(), "{k}");
        }
        // the front camera's maps live in a folder of their own, and a header without their
        // `images` entry (the ring's) is stale for them
        let front = front_cache_path(&path);
        assert_ne!(front, cache_path(&path));
        assert!(front.to_string_lossy().contains("-front"));
        let mut front_id = id.clone();
        front_id.insert("images".into(), "front".into());
        assert!(read(&bytes, &path, &front_id).unwrap().is_none());
        let err = read(b"not a cache", &path, &id).unwrap_err().to_string();
        assert!(err.contains("not a teacher cache"), "{err}");
        // a header whose lists do not parse, or disagree with the tensor, is an error naming it
        for (k, v) in [("steps", "0,x"), ("steps", "5,0"), ("views", "0,3")] {
            let mut h = header_of(&id, &maps);
            h.insert(k.into(), v.into());
            write(&maps, &path, h).unwrap();
            let err = read(&std::fs::read(&path).unwrap(), &path, &id).unwrap_err().to_string();
            assert!(err.contains("not a teacher cache") && err.contains("ep_0000"), "{k} = {v}: {err}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// `Wanted` sorts and dedups what it is given.
    #[test]
    fn wanted_is_sorted_and_unique() {
        let w = Wanted::new(vec![9, 0, 9, 4], vec![6, 0, 3, 0]);
        assert_eq!((w.steps, w.views), (vec![0, 4, 9], vec![0, 3, 6]));
    }
}
