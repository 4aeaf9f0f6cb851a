//! Where tensors live: `--device cpu|cuda[:N]` and the bf16 autocast switch (docs/gpu.md).
//!
//! The default build has only the CPU. With `--features cuda` candle's CUDA backend is compiled
//! in and `cuda:N` opens GPU `N`; a CPU-only build refuses `cuda` by name before anything on
//! disk changes. On a GPU every fused CPU kernel (src/kernels/, and the fused attention and sparse
//! voxel convolution of src/model/) takes its composition of candle ops instead
//! (src/kernels/composed.rs), which candle runs with its own CUDA kernels; the CPU kernels are
//! the reference those compositions are tested against.

use std::sync::atomic::{AtomicBool, Ordering};

/// A device as the command line names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceSpec {
    #[default]
    Cpu,
    Cuda(usize),
}

/// `--device`'s values, for error messages.
pub const ALLOWED: &str = "cpu, cuda or cuda:N (N a GPU index)";

impl std::str::FromStr for DeviceSpec {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim() {
            "cpu" => Ok(DeviceSpec::Cpu),
            "cuda" => Ok(DeviceSpec::Cuda(0)),
            other => match other.strip_prefix("cuda:").map(|n| n.parse::<usize>()) {
                Some(Ok(n)) => Ok(DeviceSpec::Cuda(n)),
                _ => Err(format!("device `{s}`: allowed {ALLOWED}")),
            },
        }
    }
}

impl std::fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DeviceSpec::Cpu => write!(f, "cpu"),
            DeviceSpec::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl DeviceSpec {
    /// Is this device compiled into this binary? A CPU-only build says which flag it lacks.
    pub fn check_built(&self) -> Result<(), String> {
        match self {
            DeviceSpec::Cpu => Ok(()),
            DeviceSpec::Cuda(_) if cfg!(feature = "cuda") => Ok(()),
            DeviceSpec::Cuda(_) => Err(format!(
                "device `{self}`: this binary was built without the `cuda` feature (allowed here: cpu); \
                 build with `cargo build --release --features cuda` (docs/gpu.md)"
            )),
        }
    }

    /// Open the device: the CPU, or CUDA GPU `N` (its driver and libraries are loaded here).
    pub fn open(&self) -> Result<candle_core::Device, String> {
        self.check_built()?;
        match self {
            DeviceSpec::Cpu => Ok(candle_core::Device::Cpu),
            DeviceSpec::Cuda(n) => {
                // cudarc panics when the driver library is missing (its dynamic loading): make that
                // an error that names the device, without the panic's backtrace
                let hook = std::panic::take_hook();
                std::panic::set_hook(Box::new(|_| {}));
                let opened = std::panic::catch_unwind(|| candle_core::Device::new_cuda(*n));
                std::panic::set_hook(hook);
                match opened {
                    Ok(Ok(dev)) => Ok(dev),
                    Ok(Err(e)) => Err(format!("device `{self}`: cannot open it: {e}")),
                    Err(panic) => {
                        let why = panic
                            .downcast_ref::<String>()
                            .map(String::as_str)
                            .or_else(|| panic.downcast_ref::<&str>().copied())
                            .unwrap_or("the CUDA libraries could not be loaded");
                        let why = why.split(" - ").next().unwrap_or(why);
                        Err(format!(
                            "device `{self}`: cannot open it: {why} (is there a GPU and its driver? docs/gpu.md)"
                        ))
                    }
                }
            }
        }
    }
}

static CURRENT: std::sync::RwLock<Option<candle_core::Device>> = std::sync::RwLock::new(None);

/// Make `dev` the device every policy of this process is built on (the CLI sets it once from
/// `--device`, as it sets the compute threads; unset, it is the CPU).
pub fn use_device(dev: candle_core::Device) {
    if let Ok(mut c) = CURRENT.write() {
        *c = Some(dev);
    }
}

/// The device policies are built on: the one [`use_device`] set, or the CPU.
pub fn current() -> candle_core::Device {
    CURRENT.read().ok().and_then(|c| c.clone()).unwrap_or(candle_core::Device::Cpu)
}

/// Open `spec`, make it the process's device and set the matmul precision: what `--device` and
/// `--precision` do. bf16 on the CPU is refused by name.
pub fn select(spec: DeviceSpec, precision: Precision) -> Result<(), String> {
    if precision == Precision::Bf16 && spec == DeviceSpec::Cpu {
        return Err("precision `bf16`: only with a GPU device (--device cuda[:N]); allowed on cpu: f32".into());
    }
    let dev = spec.open()?;
    use_device(dev);
    set_autocast_bf16(precision == Precision::Bf16);
    Ok(())
}

/// The process's device as provenance records it: `cpu`, or `cuda:N` (`cuda:N bf16` with autocast).
pub fn describe() -> String {
    match current().location() {
        candle_core::DeviceLocation::Cpu => "cpu".into(),
        candle_core::DeviceLocation::Cuda { gpu_id } => {
            let bf = if AUTOCAST_BF16.load(Ordering::Relaxed) { " bf16" } else { "" };
            format!("cuda:{gpu_id}{bf}")
        }
        other => format!("{other:?}"),
    }
}

static AUTOCAST_BF16: AtomicBool = AtomicBool::new(false);

/// Matmuls on a GPU in bf16 (inputs cast, products in f32), weights, gradients and LAMB in f32:
/// `--precision bf16`. The CPU path ignores it (its kernels are f32 throughout).
pub fn set_autocast_bf16(on: bool) {
    AUTOCAST_BF16.store(on, Ordering::Relaxed);
}

/// Is bf16 autocast on for matmuls on `dev`?
pub fn autocast_bf16(dev: &candle_core::Device) -> bool {
    !dev.is_cpu() && AUTOCAST_BF16.load(Ordering::Relaxed)
}

/// `a.matmul(b)`, in bf16 when autocast is on for their device (the result back in `a`'s dtype).
pub fn matmul(a: &candle_core::Tensor, b: &candle_core::Tensor) -> candle_core::Result<candle_core::Tensor> {
    if autocast_bf16(a.device()) {
        let bf = candle_core::DType::BF16;
        a.to_dtype(bf)?.matmul(&b.to_dtype(bf)?)?.to_dtype(a.dtype())
    } else {
        a.matmul(b)
    }
}

/// Precision of a GPU run's matmuls.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    #[default]
    F32,
    Bf16,
}

impl std::str::FromStr for Precision {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f32" => Ok(Precision::F32),
            "bf16" => Ok(Precision::Bf16),
            _ => Err(format!("precision `{s}`: allowed f32, bf16")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_parse_and_a_cpu_build_refuses_cuda_by_name() {
        assert_eq!("cpu".parse::<DeviceSpec>(), Ok(DeviceSpec::Cpu));
        assert_eq!("cuda".parse::<DeviceSpec>(), Ok(DeviceSpec::Cuda(0)));
        assert_eq!("cuda:3".parse::<DeviceSpec>(), Ok(DeviceSpec::Cuda(3)));
        for bad in ["gpu", "cuda:", "cuda:x", "cuda:-1", "CPU"] {
            let e = bad.parse::<DeviceSpec>().unwrap_err();
            assert!(e.contains(bad) && e.contains(ALLOWED), "{e}");
        }
        assert_eq!(DeviceSpec::Cuda(2).to_string(), "cuda:2");
        assert!(DeviceSpec::Cpu.open().unwrap().is_cpu());
        if !cfg!(feature = "cuda") {
            let e = DeviceSpec::Cuda(0).open().unwrap_err();
            assert!(e.contains("cuda:0") && e.contains("`cuda` feature"), "{e}");
        }
        assert_eq!("bf16".parse::<Precision>(), Ok(Precision::Bf16));
        assert!("fp16".parse::<Precision>().unwrap_err().contains("f32, bf16"));
    }

    #[test]
    fn autocast_never_touches_the_cpu() {
        set_autocast_bf16(true);
        let on = autocast_bf16(&candle_core::Device::Cpu);
        set_autocast_bf16(false);
        assert!(!on);
    }
}
