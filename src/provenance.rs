//! Where a result came from: the commit, the CPU and the SIMD level its kernels took, and the
//! thread count. An AVX-512 and an AVX2 machine run other kernels and give other bits for the
//! same seed, so every run records these and `nbagent report` shows them when runs differ.

use serde::{Deserialize, Serialize};

/// The commit the binary was built from (`build.rs`), `-dirty` when tracked files had changes.
pub const COMMIT: &str = env!("NBAGENT_COMMIT");

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Provenance {
    pub commit: String,
    pub version: String,
    pub cpu: String,
    /// The widest kernels this process takes: "avx512", "avx2" or "scalar".
    pub simd: String,
    pub threads: usize,
    /// The device the policy ran on (`--device`, with the precision when not f32), when not the
    /// CPU; CPU runs write no field, so their files are those of before the GPU path.
    #[serde(default = "cpu_device", skip_serializing_if = "is_cpu_device")]
    pub device: String,
}

fn cpu_device() -> String {
    "cpu".into()
}

fn is_cpu_device(d: &String) -> bool {
    d == "cpu"
}

impl Provenance {
    /// This process, computing on `threads` workers.
    pub fn current(threads: usize) -> Provenance {
        Provenance {
            commit: COMMIT.to_string(),
            version: env!("CARGO_PKG_VERSION").to_string(),
            cpu: cpu_model(),
            simd: simd_level().to_string(),
            threads,
            device: crate::device::describe(),
        }
    }

    /// What must be equal for a continued run to give the bits of an uninterrupted one.
    pub fn same_bits(&self, other: &Provenance) -> bool {
        self.simd == other.simd && self.threads == other.threads && self.device == other.device
    }

    pub fn describe(&self) -> String {
        format!("{} on {} ({}, {} thread(s))", self.commit, self.cpu, self.simd, self.threads)
    }
}

/// The kernels `model::fused` and `train::lamb` pick at run time on this CPU.
pub fn simd_level() -> &'static str {
    if crate::kernels::has_avx512() {
        "avx512"
    } else if crate::kernels::has_avx2() {
        "avx2"
    } else {
        "scalar"
    }
}

/// The CPU's model name (`/proc/cpuinfo` on Linux), or the architecture where it is not known.
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn provenance_names_this_build_and_machine() {
        let p = Provenance::current(2);
        assert!(!p.commit.is_empty() && !p.cpu.is_empty());
        assert!(["avx512", "avx2", "scalar"].contains(&p.simd.as_str()));
        let mut q = p.clone();
        assert!(p.same_bits(&q));
        q.threads = 1;
        assert!(!p.same_bits(&q), "another thread count gives other bits");
    }
}
