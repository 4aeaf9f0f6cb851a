//! GNFactor's joint upper bound (Ze et al., CoRL 2023; the paper's second reference row): joint
//! training over every skill in one stage, PerAct's loss plus SSR's rendering loss from the
//! policy's encoder features (`[ssr]`, always on for this method whatever `enabled` says).
//! GNFactor's semantic target is Stable Diffusion's features; here it is the shipped teacher's
//! (`[ssr] teacher`, EfficientNet-Lite0, docs/ssr.md), and `teacher = "none"` is GNFactor's
//! NeRF-only form.

use super::ssr::SsrOptions;
use super::{Method, Strategy};

pub const METHOD: Method = Method {
    name: "gnfactor",
    about: "GNFactor: joint training with SSR's rendering loss ([ssr]; the multi-task upper bound with a NeRF)",
    options: &[("ssr", super::normalise::<SsrOptions>)],
    legacy: &[],
    variant: super::no_variant,
    check: |s| super::joint::one_stage(s, "gnfactor"),
    build: |s| Box::new(GnFactor(SsrOptions { enabled: true, ..super::options_of(s, "ssr") })),
};

pub struct GnFactor(pub SsrOptions);

impl Strategy for GnFactor {
    fn name(&self) -> &'static str {
        "gnfactor"
    }
    fn ssr(&self) -> Option<SsrOptions> {
        Some(self.0.clone())
    }
}
