//! `[ssr]`: SSR's options (paper Eq. 1-8; NBAgent's table). SSR renders the recorded NeRF views
//! from the policy's encoder features and adds `L_SSR = L_C + lambda_1 L_S` to the loss (Eq. 14),
//! `L_C` the squared colour error of each ray (summed over the channels, averaged over the batch's
//! rays: the paper sums over rays, which only rescales) plus `alpha` times the squared distance to
//! the previous stage's frozen NeRF on the rays of old skills' samples (Eq. 4's indicator).
//! `L_S` is the squared distance of the rendered semantic feature to a 2-D vision foundation
//! model's at the ray's pixel (`teacher`: EfficientNet-Lite0's cached maps, `teacher::cache`);
//! `teacher = "none"` is the paper's NeRF-only ablation ("Base"). docs/ssr.md.

use crate::model::nerf::NerfConfig;

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SsrOptions {
    pub enabled: bool,
    /// Pixels (rays) of one recorded view drawn per training sample.
    pub rays: usize,
    /// Views of the recorded ring (21) kept in memory for supervision, evenly spaced: a frame's
    /// 21 views are 258 kB, 0.5 GB over kitchen's 200 demonstrations.
    pub views: usize,
    /// Samples along each ray inside the workspace.
    pub samples: usize,
    /// Eq. 4's weight of the previous stage's NeRF on old skills' rays.
    pub alpha: f64,
    /// Eq. 7's weight of the semantic term.
    pub lambda1: f64,
    /// The semantic teacher: `"efficientnet-lite0"` or `"none"` (the NeRF-only ablation).
    pub teacher: String,
    /// The head's width and ResNet-FC blocks (GNFactor: 512 and 5), blocks the feature enters.
    pub width: usize,
    pub blocks: usize,
    pub combine: usize,
}

impl Default for SsrOptions {
    fn default() -> Self {
        SsrOptions {
            enabled: true,
            rays: 64,
            views: 7,
            samples: 24,
            alpha: 0.1,
            lambda1: 0.1,
            teacher: crate::teacher::cache::NAME.into(),
            width: 64,
            blocks: 3,
            combine: 2,
        }
    }
}

impl SsrOptions {
    /// Whether `L_S` is on (a teacher other than `"none"`).
    pub fn has_teacher(&self) -> bool {
        self.teacher != "none"
    }

    /// The head's sizes (pixelNeRF's encoding: 6 octaves from 1.5; the semantic output is the
    /// teacher's channels, one unused channel without a teacher).
    pub fn nerf(&self) -> NerfConfig {
        NerfConfig {
            width: self.width,
            blocks: self.blocks,
            combine: self.combine,
            freqs: 6,
            freq_factor: 1.5,
            semantic: if self.has_teacher() { crate::teacher::cache::CHANNELS } else { 1 },
            samples: self.samples,
        }
    }
}

impl super::Options for SsrOptions {
    fn check(&self) -> std::result::Result<(), (String, String, String)> {
        let range = |k: &str, v: usize, lo: usize, hi: usize| {
            if v < lo || v > hi {
                Err((k.to_string(), v.to_string(), format!("an integer in [{lo}, {hi}]")))
            } else {
                Ok(())
            }
        };
        range("rays", self.rays, 1, 4096)?;
        range("views", self.views, 1, 256)?;
        range("samples", self.samples, 2, 512)?;
        range("width", self.width, 4, 1024)?;
        range("blocks", self.blocks, 1, 16)?;
        range("combine", self.combine, 0, self.blocks)?;
        for (k, v) in [("alpha", self.alpha), ("lambda1", self.lambda1)] {
            if !(v.is_finite() && (0.0..=100.0).contains(&v)) {
                return Err((k.into(), v.to_string(), "a weight in [0, 100]".into()));
            }
        }
        if self.teacher != "none" && self.teacher != crate::teacher::cache::NAME {
            return Err((
                "teacher".into(),
                format!("{:?}", self.teacher),
                format!("\"{}\" or \"none\" (the NeRF-only ablation)", crate::teacher::cache::NAME),
            ));
        }
        Ok(())
    }
}
