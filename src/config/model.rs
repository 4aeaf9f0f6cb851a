//! Policy sizes (`configs/model/*.toml`): PerAct's PerceiverIO, scaled by config.

use super::{check_range, parse_toml, ConfigError, Source};
use serde::Deserialize;
use std::path::Path;

pub const TINY_TOML: &str = include_str!("../../configs/model/tiny.toml");

/// Widths of the voxel skip the fused kernel is compiled for (`voxel_skip` takes one of them).
pub const SKIP_WIDTHS: [usize; 5] = [4, 8, 16, 32, 64];

#[derive(Debug, Clone, Deserialize, PartialEq, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Voxels a side, and the patch side (tokens = (grid / patch)^3).
    pub grid: usize,
    pub patch: usize,
    /// Width of an input token; half from the voxel patch, half from the proprio (PerAct: 128).
    pub token_dim: usize,
    pub latents: usize,
    pub latent_dim: usize,
    pub cross_heads: usize,
    pub self_heads: usize,
    pub dim_head: usize,
    /// Self-attention blocks.
    pub depth: usize,
    pub ff_mult: usize,
    /// Language token width (all-MiniLM-L6-v2: 384) and the padded instruction length.
    pub lang_dim: usize,
    pub lang_len: usize,
    /// SEP: slots of the skill bank (N_b) and the LoRA rank (N_r). The paper gives neither
    /// number. With MiniLM at delta = 0.8 paraphrases open slots of their own (pick_up_cup's 20
    /// colour variations opened 17 slots in a kitchen-5-1 run), so the presets have 128.
    #[serde(default = "default_bank_slots")]
    pub bank_slots: usize,
    #[serde(default = "default_lora_rank")]
    pub lora_rank: usize,
    /// Add fixed 3-D Fourier features to the voxel tokens' learned positions
    /// (`model::perceiver::fourier_positions`; PerAct: learned only). Absent means off, which is
    /// what checkpoints written before the option existed were trained with.
    #[serde(default)]
    pub fourier_positions: bool,
    /// Channels of the translation head's per-voxel skip (0 = none): PerAct concatenates the
    /// full-resolution voxel features `d0` with the upsampled decoder output before its final
    /// convolutions, so a voxel's own contents reach its logit. Here each voxel's 10 channels go
    /// through a linear map to this many features and a token-wise gate (a linear map of the
    /// token's decoded features) weighs them into the voxel's logit (`model::perceiver`). Absent
    /// means 0, what checkpoints written before the option existed were trained with.
    #[serde(default)]
    pub voxel_skip: usize,
    /// Features of a sparse 3-D convolution over the voxel grid that join each voxel's own 10
    /// channels at the input of the voxel skip (0 = none; needs `voxel_skip`): from the colour
    /// and occupancy of the `voxel_conv_size^3` voxels around it, with a leaky ReLU
    /// (`model::vconv`). PerAct's final convolutions at full resolution give each voxel's logit
    /// this neighbourhood, translated with the scene. Absent means 0, what checkpoints written
    /// before the option existed were trained with.
    #[serde(default)]
    pub voxel_conv: usize,
    /// Side of that convolution's kernel in voxels (3 or 5; absent means 3).
    #[serde(default = "default_voxel_conv_size")]
    pub voxel_conv_size: usize,
    /// With `local_head` and `voxel_conv`: the rotation, gripper and collision heads also read
    /// the convolution's features of the `local_window^3` voxels centred on the translation
    /// target (0 = none; odd), concatenated in a fixed order, zero outside the grid. A window that
    /// moves with the target is the local, orientation-bearing evidence a grasp's yaw depends on
    /// (the edge of a handle, a knife's long axis), which pooled or token-level features blur.
    /// Absent means 0, what checkpoints written before the option existed were trained with.
    #[serde(default)]
    pub local_window: usize,
    /// The rotation, gripper and collision heads also read the decoded features of the token that
    /// holds the translation target: the demonstrated voxel in training, the translation argmax at
    /// inference (RVT and Act3D predict rotation at the chosen location this way; PerAct reads
    /// global pooled features only, which left the yaw of object-aligned grasps off on test
    /// scenes: docs/results.md, "Joint training"). Absent means off, what checkpoints written
    /// before the option existed were trained with.
    #[serde(default)]
    pub local_head: bool,
    /// Features of the SSR teacher lifted into the voxels (0 = none): the front camera's
    /// EfficientNet-Lite0 block-10 map (112 channels, `teacher::cache`) read bilinearly at each
    /// pixel, scatter-meaned into the voxels as the colours are, and mapped per voxel through a
    /// learnt linear layer and a leaky ReLU to this many features. They join each voxel's own
    /// channels in the patch embedding and at the voxel skip's input (Act3D and 3D Diffuser Actor
    /// lift 2-D foundation features into 3-D this way). The teacher then runs at inference, once
    /// a step. Issue 28's lever; absent means 0, what every checkpoint before it was trained with.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub teacher_voxels: usize,
    /// Keys of options that were removed (`token_conv`, `trans_up`, `trans_sigma`, `c2f_extent`:
    /// off in every preset and no help, see docs/results.md): a checkpoint written before holds
    /// them at the value they always had (0, 1, 0, 0), which reads; any other value is refused by
    /// name.
    #[serde(default, skip_serializing)]
    pub token_conv: Retired,
    #[serde(default, skip_serializing)]
    pub trans_up: Retired,
    #[serde(default, skip_serializing)]
    pub trans_sigma: Retired,
    #[serde(default, skip_serializing)]
    pub c2f_extent: Retired,
}

fn default_voxel_conv_size() -> usize {
    3
}

fn is_zero(v: &usize) -> bool {
    *v == 0
}

/// A removed option's key: absent, or the one value the option was ever used at. Two configs
/// are equal whatever their retired keys say (they change nothing).
#[derive(Debug, Clone, Copy, Default, Deserialize)]
#[serde(from = "Option<Number>")]
pub struct Retired(Option<f64>);

/// An integer or a float, as a TOML or JSON number.
#[derive(Deserialize)]
#[serde(untagged)]
enum Number {
    Int(i64),
    Float(f64),
}

impl From<Option<Number>> for Retired {
    fn from(n: Option<Number>) -> Retired {
        Retired(n.map(|n| match n {
            Number::Int(i) => i as f64,
            Number::Float(f) => f,
        }))
    }
}

impl PartialEq for Retired {
    fn eq(&self, _: &Retired) -> bool {
        true
    }
}

impl Retired {
    fn check(&self, src: &Source, key: &str, only: f64) -> Result<(), ConfigError> {
        match self.0 {
            Some(v) if v != only => Err(src.invalid(
                key,
                v,
                &format!("{only} or absent: the option was removed (docs/results.md has what it measured)"),
            )),
            _ => Ok(()),
        }
    }
}

fn default_bank_slots() -> usize {
    32
}

fn default_lora_rank() -> usize {
    4
}

impl ModelConfig {
    pub fn tiny() -> ModelConfig {
        Self::from_toml(TINY_TOML, Path::new("configs/model/tiny.toml"))
            .unwrap_or_else(|e| panic!("built-in configs/model/tiny.toml is invalid: {e}"))
    }

    pub fn from_toml(text: &str, origin: &Path) -> Result<ModelConfig, ConfigError> {
        let cfg: ModelConfig = parse_toml(text, origin)?;
        cfg.validate(&Source(origin.to_path_buf()))?;
        Ok(cfg)
    }

    /// This config as the PyTorch speed peer has it (`tools/peer_perceiver.py`, README
    /// "Benchmarks"): PerAct's network without the per-voxel skip, its convolution and the local
    /// heads.
    pub fn peer(&self) -> ModelConfig {
        ModelConfig {
            voxel_skip: 0,
            voxel_conv: 0,
            local_head: false,
            local_window: 0,
            teacher_voxels: 0,
            ..self.clone()
        }
    }

    /// Cells a side of the translation output: the grid actions are named on (the voxel grid).
    pub fn action_grid(&self) -> usize {
        self.grid
    }

    pub fn tokens(&self) -> usize {
        (self.grid / self.patch).pow(3)
    }

    fn validate(&self, src: &Source) -> Result<(), ConfigError> {
        check_range(src, "grid", self.grid, 4, 128)?;
        check_range(src, "patch", self.patch, 1, 16)?;
        if self.grid % self.patch != 0 {
            return Err(src.invalid("patch", self.patch, &format!("a divisor of grid = {}", self.grid)));
        }
        if self.token_dim % 2 != 0 {
            return Err(src.invalid("token_dim", self.token_dim, "an even number (half voxels, half proprio)"));
        }
        for (k, v) in [
            ("token_dim", self.token_dim),
            ("latents", self.latents),
            ("latent_dim", self.latent_dim),
            ("cross_heads", self.cross_heads),
            ("self_heads", self.self_heads),
            ("dim_head", self.dim_head),
            ("ff_mult", self.ff_mult),
            ("lang_dim", self.lang_dim),
            ("lang_len", self.lang_len),
            ("bank_slots", self.bank_slots),
            ("lora_rank", self.lora_rank),
        ] {
            check_range(src, k, v, 1, 4096)?;
        }
        check_range(src, "depth", self.depth, 0, 32)?;
        self.token_conv.check(src, "token_conv", 0.0)?;
        self.trans_up.check(src, "trans_up", 1.0)?;
        self.trans_sigma.check(src, "trans_sigma", 0.0)?;
        self.c2f_extent.check(src, "c2f_extent", 0.0)?;
        let widths = SKIP_WIDTHS;
        if self.voxel_skip != 0 && !widths.contains(&self.voxel_skip) {
            return Err(src.invalid("voxel_skip", self.voxel_skip, &format!("0 (none) or one of {widths:?}")));
        }
        check_range(src, "voxel_conv", self.voxel_conv, 0, 64)?;
        if self.voxel_conv > 0 && self.voxel_skip == 0 {
            return Err(src.invalid(
                "voxel_conv",
                self.voxel_conv,
                "0 without voxel_skip (its features feed the skip)",
            ));
        }
        check_range(src, "local_window", self.local_window, 0, 9)?;
        if self.local_window > 0 && (self.local_window % 2 == 0 || !self.local_head || self.voxel_conv == 0) {
            return Err(src.invalid("local_window", self.local_window, "0, or odd with local_head and voxel_conv"));
        }
        check_range(src, "teacher_voxels", self.teacher_voxels, 0, 64)?;
        if self.voxel_conv_size != 3 && self.voxel_conv_size != 5 {
            return Err(src.invalid("voxel_conv_size", self.voxel_conv_size, "3 or 5"));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `teacher_voxels`: absent is 0 and is not written (so configs and checkpoints from before
    /// it read and compare as they were); 1-64 reads; anything else names the key and its range.
    #[test]
    fn teacher_voxels_is_checked_and_absent_means_none() {
        let cpu = include_str!("../../configs/model/cpu.toml");
        let shipped = ModelConfig::from_toml(cpu, Path::new("cpu.toml")).unwrap();
        assert_eq!(shipped.teacher_voxels, 0);
        assert!(!serde_json::to_string(&shipped).unwrap().contains("teacher_voxels"));
        let on = ModelConfig::from_toml(&format!("{cpu}\nteacher_voxels = 16"), Path::new("m.toml")).unwrap();
        assert_eq!(on.teacher_voxels, 16);
        assert!(serde_json::to_string(&on).unwrap().contains("\"teacher_voxels\":16"));
        let err = ModelConfig::from_toml(&format!("{cpu}\nteacher_voxels = 65"), Path::new("m.toml")).unwrap_err();
        let err = err.to_string();
        assert!(err.contains("teacher_voxels") && err.contains("65") && err.contains("64"), "{err}");
    }

    /// `voxel_skip` is 0 or a width with a kernel; anything else names the key; absent is 0.
    #[test]
    fn voxel_skip_widths_are_checked() {
        let cpu = include_str!("../../configs/model/cpu.toml");
        let with = |v: &str| {
            let text: String = cpu
                .lines()
                .map(|l| if l.starts_with("voxel_skip") { format!("voxel_skip = {v}") } else { l.to_string() })
                .collect::<Vec<_>>()
                .join("\n");
            ModelConfig::from_toml(&text, Path::new("m.toml"))
        };
        assert_eq!(with("16").unwrap().voxel_skip, 16);
        let err = with("12").unwrap_err().to_string();
        assert!(err.contains("voxel_skip") && err.contains("12"), "{err}");
        // a config from before the skip and the keys that build on it
        let old: String = cpu
            .lines()
            .filter(|l| !["voxel_skip", "voxel_conv", "local_"].iter().any(|k| l.starts_with(k)))
            .collect::<Vec<_>>()
            .join("\n");
        let o = ModelConfig::from_toml(&old, Path::new("old.toml")).unwrap();
        assert_eq!((o.voxel_skip, o.voxel_conv, o.voxel_conv_size, o.local_head, o.local_window), (0, 0, 3, false, 0));
        // the convolution feeds the skip, the window reads the convolution: each names its key
        let shipped = ModelConfig::from_toml(cpu, Path::new("cpu.toml")).unwrap();
        assert_eq!((shipped.voxel_conv, shipped.local_window), (16, 5));
        let keyed = |k: &str, v: &str| {
            let text: String = cpu
                .lines()
                .map(|l| if l.starts_with(&format!("{k} ")) { format!("{k} = {v}") } else { l.to_string() })
                .collect::<Vec<_>>()
                .join("\n");
            ModelConfig::from_toml(&text, Path::new("m.toml")).map_err(|e| e.to_string())
        };
        for (k, v) in [("voxel_skip", "0"), ("local_window", "4"), ("local_head", "false"), ("voxel_conv_size", "4")] {
            let err = keyed(k, v).unwrap_err();
            let named = if k == "voxel_skip" || k == "local_head" {
                err.contains("voxel_conv") || err.contains("local_window")
            } else {
                err.contains(k)
            };
            assert!(named, "{k} = {v}: {err}");
        }
        assert_eq!(keyed("voxel_conv_size", "5").unwrap().voxel_conv_size, 5);
        // removed options: the value they always had reads (a config or a checkpoint written
        // before), and the config is the same as without them; another value names the key
        let shipped = ModelConfig::from_toml(cpu, Path::new("cpu.toml")).unwrap();
        let old = format!("{cpu}\ntoken_conv = 0\ntrans_up = 1\ntrans_sigma = 0.0\n");
        assert_eq!(ModelConfig::from_toml(&old, Path::new("old.toml")).unwrap(), shipped);
        let json = serde_json::to_value(&shipped).unwrap();
        assert!(json.get("trans_up").is_none(), "retired keys are not written");
        let mut old_state = json.clone();
        old_state["trans_up"] = serde_json::json!(1);
        old_state["trans_sigma"] = serde_json::json!(0.0);
        old_state["c2f_extent"] = serde_json::json!(0.0);
        assert_eq!(serde_json::from_value::<ModelConfig>(old_state).unwrap(), shipped);
        for (k, v) in [("trans_up", "2"), ("token_conv", "32"), ("trans_sigma", "1.0"), ("c2f_extent", "0.32")] {
            let err =
                ModelConfig::from_toml(&format!("{cpu}\n{k} = {v}\n"), Path::new("m.toml")).unwrap_err().to_string();
            assert!(err.contains(k) && err.contains("removed"), "{err}");
        }
    }

    /// A model config (or a checkpoint's recorded one) written before `fourier_positions` existed
    /// reads as off, the architecture it was trained with; the presets turn it on.
    #[test]
    fn fourier_positions_default_off_and_presets_on() {
        let old: String = include_str!("../../configs/model/cpu.toml")
            .lines()
            .filter(|l| !l.starts_with("fourier_positions"))
            .collect::<Vec<_>>()
            .join("\n");
        let cfg = ModelConfig::from_toml(&old, Path::new("old.toml")).unwrap();
        assert!(!cfg.fourier_positions);
        assert!(ModelConfig::tiny().fourier_positions);
        let json = serde_json::to_value(&cfg).unwrap();
        let mut map = json.as_object().unwrap().clone();
        map.remove("fourier_positions");
        let back: ModelConfig = serde_json::from_value(serde_json::Value::Object(map)).unwrap();
        assert_eq!(back, cfg);
    }
}
