//! Policy sizes (`configs/model/*.toml`): PerAct's PerceiverIO, scaled by config.

use super::{check_range, parse_toml, ConfigError, Source};
use serde::Deserialize;
use std::path::Path;

pub const TINY_TOML: &str = include_str!("../../configs/model/tiny.toml");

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
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
