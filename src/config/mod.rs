//! TOML configuration: typed structs that reject unknown keys, and validation errors that
//! name the file, the key, the bad value and what is allowed.
//!
//! Presets live under `configs/`; each preset is also compiled into the binary so that
//! `nbagent` works from any directory. A path given on the command line always wins.

pub mod model;
pub mod setting;
pub mod sim;

pub use model::ModelConfig;
pub use setting::Setting;
pub use sim::SimConfig;

use serde::de::DeserializeOwned;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("config file {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("config file {path}: key `{key}` = {value} is not allowed: {allowed}")]
    Invalid { path: PathBuf, key: String, value: String, allowed: String },
}

/// Where a config came from, for error messages.
#[derive(Debug, Clone)]
pub struct Source(pub PathBuf);

impl Source {
    pub fn invalid(&self, key: &str, value: impl std::fmt::Display, allowed: &str) -> ConfigError {
        ConfigError::Invalid {
            path: self.0.clone(),
            key: key.to_string(),
            value: value.to_string(),
            allowed: allowed.to_string(),
        }
    }
}

/// Parse TOML text into `T` (whose serde attributes deny unknown fields).
pub fn parse_toml<T: DeserializeOwned>(text: &str, origin: &Path) -> Result<T, ConfigError> {
    toml::from_str(text).map_err(|e| ConfigError::Parse {
        path: origin.to_path_buf(),
        // toml's message already quotes the line, the key and the expected keys
        message: e.to_string().trim_end().to_string(),
    })
}

/// Read and parse a TOML file.
pub fn load_toml<T: DeserializeOwned>(path: &Path) -> Result<T, ConfigError> {
    let text =
        std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.to_path_buf(), source })?;
    parse_toml(&text, path)
}

/// Check that a number lies in `[lo, hi]`.
pub(crate) fn check_range<T: PartialOrd + std::fmt::Display + Copy>(
    src: &Source,
    key: &str,
    v: T,
    lo: T,
    hi: T,
) -> Result<(), ConfigError> {
    if v >= lo && v <= hi {
        Ok(())
    } else {
        Err(src.invalid(key, v, &format!("a value between {lo} and {hi}")))
    }
}
