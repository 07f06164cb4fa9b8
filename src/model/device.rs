//! Where candle runs: `--device auto|cpu|cuda[:N]` on every command that runs candle.

use crate::error::{Error, Result};
use candle_core::Device;
use std::fmt;
use std::str::FromStr;

/// A `--device` value. `Auto` is CUDA device 0 when this binary has candle's CUDA and the
/// device answers, else the CPU (with one warning on a CUDA build, so a GPU build that falls
/// back is not silently slow).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    #[default]
    Auto,
    Cpu,
    Cuda(usize),
}

impl FromStr for DeviceChoice {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "auto" => Ok(Self::Auto),
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda(0)),
            _ => s
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(Self::Cuda)
                .ok_or_else(|| format!("`{s}` is not a device: use auto, cpu, cuda or cuda:N")),
        }
    }
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Auto => f.write_str("auto"),
            Self::Cpu => f.write_str("cpu"),
            Self::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl DeviceChoice {
    /// The candle device. An explicit `cuda:N` that cannot be had is an error (exit 2): a
    /// user who asked for the GPU is not given hours on the CPU instead.
    pub fn open(self) -> Result<Device> {
        match self {
            Self::Cpu => Ok(Device::Cpu),
            Self::Auto => Ok(auto()),
            Self::Cuda(n) => cuda(n).map_err(|msg| Error::Usage {
                flag: format!("--device {self}"),
                msg,
            }),
        }
    }
}

/// `cpu` or `cuda:N`, for the lines that say where a command ran.
pub fn label(d: &Device) -> String {
    match d.location() {
        candle_core::DeviceLocation::Cuda { gpu_id } => format!("cuda:{gpu_id}"),
        candle_core::DeviceLocation::Cpu => "cpu".into(),
        other => format!("{other:?}"),
    }
}

/// Auto's answer, found once per process: the warning is printed once and CUDA is
/// initialized once however many models a command loads.
fn auto() -> Device {
    static AUTO: std::sync::OnceLock<Device> = std::sync::OnceLock::new();
    AUTO.get_or_init(|| match cuda(0) {
        Ok(d) => d,
        Err(why) => {
            if cfg!(feature = "candle-cuda") {
                tracing::warn!("--device auto: {why}; candle runs on the CPU");
            }
            Device::Cpu
        }
    })
    .clone()
}

#[cfg(feature = "candle-cuda")]
fn cuda(n: usize) -> std::result::Result<Device, String> {
    Device::new_cuda(n).map_err(|e| {
        // The driver's reason, without the backtrace candle attaches under RUST_BACKTRACE.
        let why = match e {
            candle_core::Error::WithBacktrace { inner, .. } => inner.to_string(),
            e => e.to_string(),
        };
        format!("CUDA device {n} is not usable ({why})")
    })
}

#[cfg(not(feature = "candle-cuda"))]
fn cuda(_: usize) -> std::result::Result<Device, String> {
    Err(
        "this litevla was built without candle's CUDA (build it with \
         scripts/build-cuda.sh --candle)"
            .into(),
    )
}

/// The `--device` flag, for commands to flatten.
#[derive(Debug, Clone, Copy, Default, clap::Args)]
pub struct DeviceArg {
    /// Where candle runs: auto (CUDA device 0 when this binary has candle's CUDA and it
    /// answers, else the CPU), cpu, cuda or cuda:N.
    #[arg(
        long = "device",
        default_value = "auto",
        value_name = "auto|cpu|cuda[:N]"
    )]
    pub device: DeviceChoice,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_values_parse_and_print_back() {
        for (s, d) in [
            ("auto", DeviceChoice::Auto),
            ("cpu", DeviceChoice::Cpu),
            ("cuda:0", DeviceChoice::Cuda(0)),
            ("cuda:3", DeviceChoice::Cuda(3)),
        ] {
            assert_eq!(s.parse::<DeviceChoice>().unwrap(), d);
            assert_eq!(d.to_string(), s);
        }
        assert_eq!(
            "cuda".parse::<DeviceChoice>().unwrap(),
            DeviceChoice::Cuda(0)
        );
        for bad in ["gpu", "cuda:", "cuda:x", "cuda:-1", "CPU", ""] {
            let e = bad.parse::<DeviceChoice>().unwrap_err();
            assert!(e.contains("auto, cpu, cuda or cuda:N"), "{bad}: {e}");
        }
    }

    #[test]
    fn cpu_and_auto_open_without_a_gpu_and_an_explicit_cuda_names_why_it_cannot() {
        assert!(DeviceChoice::Cpu.open().unwrap().is_cpu());
        // No test machine has a GPU; on one that has, auto is CUDA (scripts/gpu-bench.sh).
        if cuda(0).is_err() {
            assert!(DeviceChoice::Auto.open().unwrap().is_cpu());
            let e = DeviceChoice::Cuda(0).open().unwrap_err().to_string();
            assert!(e.starts_with("--device cuda:0 "), "{e}");
            let why = if cfg!(feature = "candle-cuda") {
                "CUDA device 0 is not usable"
            } else {
                "built without candle's CUDA"
            };
            assert!(e.contains(why), "{e}");
        }
    }
}
