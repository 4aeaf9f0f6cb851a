//! `nbagent render --nerf CHECKPOINT`: SSR's rendering figure for a person to look at. The
//! checkpoint's policy observes the scene through the front camera (as in training), and its NeRF
//! head renders three of the ring's views from the policy's features; each picture is the
//! rasterised view beside the rendered one and, for a head trained with a teacher, the teacher's
//! features of the rasterised view beside the rendered features, both drawn with the same
//! 3-channel projection (the teacher map's first three principal components, each stretched over
//! the teacher's range).

use crate::config::SimConfig;
use crate::lang::TextEncoder;
use crate::model::input::{ModelInput, Observer};
use crate::model::policy::Policy;
use crate::model::render::{Rays, View};
use crate::model::sep::Codes;
use crate::sim::{CameraRig, Frame, Renderer, World};
use crate::voxel::GridSpec;
use anyhow::{bail, Context, Result};
use candle_core::Device;
use std::path::{Path, PathBuf};

/// Rays rendered at once (memory: rays x samples points through the head).
const CHUNK: usize = 512;

/// What the figure needs: the checkpoint's policy, the text encoder, and the teacher when the head
/// renders its features.
pub type Opened = (Policy, TextEncoder, Option<crate::teacher::cache::Teacher>);

/// The policy of checkpoint `ck` with its NeRF head, the text encoder and the teacher, or the
/// error naming what is wrong (before anything is written).
pub fn open(ck: &Path, cache: &Path) -> Result<Opened> {
    let (policy, _) = crate::train::checkpoint::open_policy(ck).with_context(|| format!("--nerf {}", ck.display()))?;
    let policy = policy.with_lifter(cache)?;
    if policy.ssr.is_none() {
        bail!(
            "--nerf {}: the checkpoint has no NeRF head (train with `[ssr] enabled = true` or --method gnfactor)",
            ck.display()
        )
    }
    let enc = TextEncoder::load(cache, policy.cfg.lang_len)?;
    let semantic = policy.ssr.as_ref().map_or(0, |s| s.head.config().semantic);
    let teacher = if semantic == crate::teacher::cache::CHANNELS {
        Some(crate::teacher::cache::Teacher::load(cache)?)
    } else {
        None
    };
    Ok((policy, enc, teacher))
}

/// The top `k` principal directions of `n` rows of `d` features (power iteration with deflation
/// on the covariance), and the rows' mean.
fn principal(rows: &[f32], d: usize, k: usize) -> (Vec<f32>, Vec<Vec<f32>>) {
    let n = (rows.len() / d).max(1);
    let mean: Vec<f32> = (0..d).map(|j| rows.chunks_exact(d).map(|r| r[j]).sum::<f32>() / n as f32).collect();
    let mut cov = vec![0f64; d * d];
    for r in rows.chunks_exact(d) {
        for a in 0..d {
            let x = (r[a] - mean[a]) as f64;
            for b in 0..d {
                cov[a * d + b] += x * (r[b] - mean[b]) as f64;
            }
        }
    }
    let mut dirs = Vec::new();
    for c in 0..k {
        let mut v: Vec<f64> = (0..d).map(|j| 1.0 + ((j * 7 + c * 3) % 5) as f64).collect();
        let mut lambda = 0.0;
        for _ in 0..200 {
            let mut w: Vec<f64> = (0..d).map(|a| (0..d).map(|b| cov[a * d + b] * v[b]).sum()).collect();
            let norm = w.iter().map(|x| x * x).sum::<f64>().sqrt();
            if norm < 1e-12 {
                break;
            }
            w.iter_mut().for_each(|x| *x /= norm);
            lambda = norm;
            v = w;
        }
        for a in 0..d {
            for b in 0..d {
                cov[a * d + b] -= lambda * v[a] * v[b];
            }
        }
        dirs.push(v.iter().map(|&x| x as f32).collect());
    }
    (mean, dirs)
}

/// `rows` (`n x d`) projected on `dirs` around `mean`, each component mapped to 0..255 over
/// `[lo, hi]` (clamped).
fn project(rows: &[f32], d: usize, mean: &[f32], dirs: &[Vec<f32>], range: &[(f32, f32)]) -> Vec<u8> {
    rows.chunks_exact(d)
        .flat_map(|r| {
            dirs.iter().zip(range).map(move |(v, &(lo, hi))| {
                let p: f32 = r.iter().zip(mean).zip(v).map(|((x, m), w)| (x - m) * w).sum();
                (((p - lo) / (hi - lo).max(1e-6)).clamp(0.0, 1.0) * 255.0).round() as u8
            })
        })
        .collect()
}

/// Write `nerf_<view>.png` (rasterised | rendered, then with a teacher: its features | the
/// rendered features) for the first, middle and last ring views.
pub fn run(
    (policy, enc, teacher): &Opened,
    cfg: &SimConfig,
    world: &World,
    instruction: &str,
    out: &Path,
) -> Result<Vec<PathBuf>> {
    let ssr = policy.ssr.as_ref().context("a policy without its NeRF head")?;
    let rig = CameraRig::from_config(&cfg.cameras);
    let mut renderer = Renderer::new();
    let mut front = Frame::new(cfg.cameras.width, cfg.cameras.height);
    renderer.render(world, &rig.front, &mut front);
    let lang = enc.encode(instruction)?;
    let dev = Device::Cpu;
    let codes = match &policy.bank {
        Some(b) => Some(Codes::new(&[b.route(&lang.sentence).map_or(0, |r| r.code)], &dev)?),
        None => None,
    };
    let points = rig.front.world_points(&front);
    let obs = policy.observe_frame(&mut Observer::for_model(&policy.cfg)?, &front, &points, 1.0, 0, lang)?;
    let x = ModelInput::stack(std::iter::once(&obs), &policy.cfg, &dev)?;
    let q = policy.forward(&x, codes.as_ref(), None)?;
    let feats = q.features.as_ref().context("the policy gave no features")?;
    let bounds = GridSpec::rlbench(policy.cfg.grid)?.bounds;
    let bg = crate::sim::raster::BACKGROUND.map(|c| c as f32 / 255.0);
    let n = rig.views.len();
    let mut written = Vec::new();
    for cam in [0, n / 2, n.saturating_sub(1)].into_iter().filter_map(|i| rig.views.get(i)) {
        let s = cam.intrinsics.width;
        let mut frame = Frame::new(s, s);
        renderer.render(world, cam, &mut frame);
        let view = View {
            k: cam.intrinsics.matrix().concat().try_into().expect("3x3"),
            c2w: cam.pose.to_mat4().to_cols_array(),
        };
        let mut rendered = frame.rgb.iter().map(|_| 0u8).collect::<Vec<_>>();
        for px in rendered.chunks_exact_mut(3) {
            px.copy_from_slice(&crate::sim::raster::BACKGROUND);
        }
        let c = ssr.head.config().semantic;
        let mut rendered_sem = vec![0f32; s * s * c];
        let pixels: Vec<(usize, usize)> = (0..s * s).map(|i| (i % s, i / s)).collect();
        for chunk in pixels.chunks(CHUNK) {
            let mut rays = Rays::new(ssr.head.config().samples);
            let mut kept = Vec::new();
            for &(u, v) in chunk {
                if rays.push(&view, (u, v), 0, &bounds, None) {
                    kept.push(v * s + u);
                }
            }
            if rays.is_empty() {
                continue;
            }
            let r = ssr.render(feats, &rays, bg)?;
            let rgb: Vec<Vec<f32>> = r.rgb.to_vec2()?;
            let sem: Vec<Vec<f32>> = r.semantic.to_vec2()?;
            for ((i, col), f) in kept.iter().zip(rgb).zip(sem) {
                for k in 0..3 {
                    rendered[i * 3 + k] = (col[k].clamp(0.0, 1.0) * 255.0).round() as u8;
                }
                rendered_sem[i * c..(i + 1) * c].copy_from_slice(&f);
            }
        }
        let mut panels: Vec<Vec<u8>> = vec![frame.rgb.clone(), rendered];
        if let Some(t) = teacher {
            // the teacher's map of the rasterised view, read at every pixel as training reads it
            let side = crate::teacher::cache::Teacher::side(s);
            let map: Vec<f32> = t.maps(&frame.rgb, 1, s)?.iter().map(|x| x / crate::teacher::cache::SCALE).collect();
            let dims = (t.channels(), side, side);
            let target: Vec<f32> =
                pixels.iter().flat_map(|&(u, v)| crate::teacher::feature_at(&map, dims, u, v, s)).collect();
            let (mean, dirs) = principal(&target, c, 3);
            let range: Vec<(f32, f32)> = dirs
                .iter()
                .map(|v| {
                    let p = target
                        .chunks_exact(c)
                        .map(|r| r.iter().zip(&mean).zip(v).map(|((x, m), w)| (x - m) * w).sum::<f32>());
                    p.fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), x| (lo.min(x), hi.max(x)))
                })
                .collect();
            panels.push(project(&target, c, &mean, &dirs, &range));
            panels.push(project(&rendered_sem, c, &mean, &dirs, &range));
        }
        // side by side, left to right
        let mut all = Vec::with_capacity(panels.len() * s * s * 3);
        for row in 0..s {
            for p in &panels {
                all.extend_from_slice(&p[row * s * 3..(row + 1) * s * 3]);
            }
        }
        let path = out.join(format!("nerf_{}.png", cam.name));
        crate::viz::write_png(&path, panels.len() * s, s, &all)?;
        written.push(path);
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points spread along (1, 1, 0) / sqrt 2 with a little noise along z: the first direction is
    /// that axis (up to sign), the second is z, and the projection stretches the first component
    /// over 0..255.
    #[test]
    fn principal_directions_of_a_known_spread() {
        let mut rows = Vec::new();
        for i in 0..50 {
            let t = i as f32 - 25.0;
            let z = if i % 2 == 0 { 0.5 } else { -0.5 };
            rows.extend([t + 3.0, t - 1.0, z]);
        }
        let (mean, dirs) = principal(&rows, 3, 2);
        assert!((mean[0] - 2.5).abs() < 1e-4 && (mean[1] + 1.5).abs() < 1e-4 && mean[2].abs() < 1e-6, "{mean:?}");
        let h = std::f32::consts::FRAC_1_SQRT_2;
        let dot = (dirs[0][0] * h + dirs[0][1] * h).abs();
        assert!(dot > 0.9999, "{:?}", dirs[0]);
        assert!(dirs[1][2].abs() > 0.9999, "{:?}", dirs[1]);
        let range = [(-40.0f32, 40.0f32), (-1.0, 1.0)];
        let px = project(&rows[..3], 3, &mean, &dirs, &range);
        assert_eq!(px.len(), 2);
        // the first row lies 24.5 * sqrt 2 = 34.6 along the axis from the mean (either sign):
        // (40 -+ 34.6) / 80 of the range
        assert!(px[0].abs_diff(17) <= 1 || px[0].abs_diff(238) <= 1, "{px:?}");
    }
}
