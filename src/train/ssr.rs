//! SSR's training loss on a batch part (`[ssr]`, `strategy::ssr`): the rays of each sample's
//! drawn view pixels, rendered from the policy's encoder features; the squared colour error per
//! ray summed over the channels, averaged over the part's rays; and on the rays of old skills'
//! samples `alpha` times the squared distance to the colour the previous stage's frozen NeRF
//! renders from its own features of the same input (paper Eq. 4); and with a teacher `L_S`, the
//! squared distance of the rendered semantic feature to the teacher's at the ray's pixel, averaged
//! over the channels and the rays (Eq. 8 sums both: the mean is GNFactor's `F.mse_loss`, and keeps
//! the term's size apart from the teacher's width), weighted by `lambda1` (Eq. 7).

use super::data::Sample;
use crate::model::loss::QOutput;
use crate::model::policy::Policy;
use crate::model::render::Rays;
use crate::voxel::GridSpec;
use anyhow::{Context, Result};
use candle_core::Tensor;

/// The colour the rasteriser gives a pixel that sees nothing, as the renderer's background.
fn background() -> [f32; 3] {
    crate::sim::raster::BACKGROUND.map(|x| x as f32 / 255.0)
}

/// SSR's loss on a part: `L_C + lambda1 L_S` as a tensor, with its two terms' values (`L_C`,
/// `lambda1 L_S`); `None` where the policy does not render or no drawn ray meets the workspace.
/// `teacher`: the previous stage's policy and its output on the same inputs.
pub struct SsrLoss {
    pub loss: Tensor,
    pub color: f64,
    pub semantic: f64,
}

pub fn ssr_loss(
    policy: &Policy,
    samples: &[Sample],
    out: &QOutput,
    teacher: Option<(&Policy, &QOutput)>,
    alpha: f64,
    lambda1: f64,
) -> Result<Option<SsrLoss>> {
    let Some(ssr) = &policy.ssr else { return Ok(None) };
    let bounds = GridSpec::rlbench(policy.cfg.grid)?.bounds;
    let channels = ssr.head.config().semantic;
    let mut rays = Rays::new(ssr.head.config().samples);
    let (mut target, mut old, mut sem, mut with_sem) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (i, s) in samples.iter().enumerate() {
        let Some(p) = &s.rays else { continue };
        let mut rng = crate::util::rng_for(p.jitter, "ssr/jitter");
        let has_sem = !p.sem.is_empty();
        if has_sem && p.sem.len() != p.pixels.len() * channels {
            anyhow::bail!(
                "SSR: {} semantic targets for {} pixels of a {channels}-channel head",
                p.sem.len(),
                p.pixels.len()
            );
        }
        for (k, &(u, v, rgb)) in p.pixels.iter().enumerate() {
            if rays.push(&p.view, (u as usize, v as usize), i, &bounds, Some(&mut rng)) {
                target.extend(rgb.map(|x| x as f32 / 255.0));
                old.push(if s.memory { 1f32 } else { 0.0 });
                if has_sem {
                    with_sem.push(rays.len() as u32 - 1);
                    sem.extend_from_slice(&p.sem[k * channels..(k + 1) * channels]);
                }
            }
        }
    }
    if rays.is_empty() {
        return Ok(None);
    }
    let r = rays.len();
    let dev = policy.device.clone();
    let feats = out.features.as_ref().context("SSR needs the policy's features")?;
    let rendered = ssr.render(feats, &rays, background())?;
    let y = Tensor::from_vec(target, (r, 3), &dev)?;
    let mut color = (&rendered.rgb - y)?.sqr()?.sum(1)?.mean_all()?;
    let any_old = old.iter().any(|&m| m > 0.0);
    if let (Some((tp, tout)), true, true) = (teacher, any_old, alpha > 0.0) {
        if let (Some(tssr), Some(tf)) = (&tp.ssr, &tout.features) {
            let prev = tssr.render(tf, &rays, background())?.rgb.detach();
            let mask = Tensor::from_vec(old, r, &dev)?;
            let d = ((&rendered.rgb - prev)?.sqr()?.sum(1)? * mask)?.sum_all()?;
            color = (color + (d * (alpha / r as f64))?)?;
        }
    }
    let color_value = color.to_scalar::<f32>()? as f64;
    let mut loss = color;
    let mut semantic = 0.0;
    if !with_sem.is_empty() && lambda1 > 0.0 {
        let n = with_sem.len();
        let idx = Tensor::from_vec(with_sem, n, &dev)?;
        let rendered_sem = rendered.semantic.index_select(&idx, 0)?;
        let f = Tensor::from_vec(sem, (n, channels), &dev)?.to_dtype(rendered_sem.dtype())?;
        let ls = ((rendered_sem - f)?.sqr()?.mean_all()? * lambda1)?;
        semantic = ls.to_scalar::<f32>()? as f64;
        loss = (loss + ls)?;
    }
    Ok(Some(SsrLoss { loss, color: color_value, semantic }))
}
