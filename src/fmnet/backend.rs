//! Where the network computes: burn's flex backend on the CPU (always built), or a GPU through burn's
//! wgpu or CUDA backend when heatcorr is built with the `wgpu` or `cuda` cargo feature.
//!
//! burn 0.22 dispatches on a device *value* (`Tensor<D>` has no backend type parameter), so the choice is
//! made at run time; the GPU backends only exist in a build that enabled their feature. A build without
//! one answers a request for it with a plain error, never a panic.

use super::FmNetError;
use burn::tensor::Device;
use std::fmt;
use std::str::FromStr;

/// The compute device of training: `cpu`, `wgpu` (wgpu's default adapter: a Vulkan, Metal or DX12 GPU)
/// or `cuda` / `cuda:N` (the N-th CUDA device, 0 by default).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum ComputeDevice {
    #[default]
    Cpu,
    Wgpu,
    Cuda(usize),
}

impl ComputeDevice {
    /// The burn device (without autodiff; call `.autodiff()` on it to train). An error when this
    /// build lacks the backend's cargo feature.
    pub fn device(&self) -> Result<Device, FmNetError> {
        match *self {
            ComputeDevice::Cpu => Ok(Device::flex()),
            ComputeDevice::Wgpu => wgpu_device(),
            ComputeDevice::Cuda(index) => cuda_device(index),
        }
    }

    pub fn is_cpu(&self) -> bool {
        matches!(self, ComputeDevice::Cpu)
    }
}

#[cfg(feature = "wgpu")]
fn wgpu_device() -> Result<Device, FmNetError> {
    // lazy: the adapter is opened on first use (wgpu picks a high-power GPU, or the one named by
    // CUBECL_WGPU_DEFAULT_DEVICE)
    Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice))
}

#[cfg(not(feature = "wgpu"))]
fn wgpu_device() -> Result<Device, FmNetError> {
    Err(FmNetError::Device(
        "this build has no wgpu support: rebuild with --features wgpu".into(),
    ))
}

#[cfg(feature = "cuda")]
fn cuda_device(index: usize) -> Result<Device, FmNetError> {
    Ok(Device::cuda(index))
}

#[cfg(not(feature = "cuda"))]
fn cuda_device(_index: usize) -> Result<Device, FmNetError> {
    Err(FmNetError::Device(
        "this build has no cuda support: rebuild with --features cuda".into(),
    ))
}

/// A device name that is none of `cpu`, `wgpu`, `cuda`, `cuda:N`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown compute device {0:?} (expected cpu, wgpu, cuda or cuda:N)")]
pub struct ParseDeviceError(String);

impl FromStr for ComputeDevice {
    type Err = ParseDeviceError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || ParseDeviceError(s.to_string());
        match s.trim().to_ascii_lowercase().as_str() {
            "cpu" => Ok(ComputeDevice::Cpu),
            "wgpu" => Ok(ComputeDevice::Wgpu),
            "cuda" => Ok(ComputeDevice::Cuda(0)),
            other => match other.strip_prefix("cuda:") {
                // digits only: usize's parser would also take a leading '+'
                Some(n) if !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()) => {
                    n.parse().map(ComputeDevice::Cuda).map_err(|_| bad())
                }
                _ => Err(bad()),
            },
        }
    }
}

impl fmt::Display for ComputeDevice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ComputeDevice::Cpu => f.write_str("cpu"),
            ComputeDevice::Wgpu => f.write_str("wgpu"),
            ComputeDevice::Cuda(i) => write!(f, "cuda:{i}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Tensor, TensorData};

    #[test]
    fn parses_the_device_names() {
        let ok = [
            ("cpu", ComputeDevice::Cpu),
            ("CPU", ComputeDevice::Cpu),
            ("wgpu", ComputeDevice::Wgpu),
            ("cuda", ComputeDevice::Cuda(0)),
            ("cuda:0", ComputeDevice::Cuda(0)),
            ("cuda:1", ComputeDevice::Cuda(1)),
            ("cuda:12", ComputeDevice::Cuda(12)),
        ];
        for (s, d) in ok {
            assert_eq!(s.parse::<ComputeDevice>(), Ok(d), "{s}");
        }
        for s in [
            "", "gpu", "cuda:", "cuda:x", "cuda:-1", "cuda:+1", "cuda1", "cuda:1:2", "wgpu:0",
            "metal",
        ] {
            let e = s.parse::<ComputeDevice>().unwrap_err();
            assert!(
                e.to_string().contains("expected cpu, wgpu, cuda"),
                "{s}: {e}"
            );
        }
        assert_eq!(ComputeDevice::default(), ComputeDevice::Cpu);
    }

    #[test]
    fn display_round_trips() {
        for d in [
            ComputeDevice::Cpu,
            ComputeDevice::Wgpu,
            ComputeDevice::Cuda(0),
            ComputeDevice::Cuda(3),
        ] {
            assert_eq!(d.to_string().parse::<ComputeDevice>(), Ok(d));
        }
        assert!(ComputeDevice::Cpu.is_cpu());
        assert!(!ComputeDevice::Wgpu.is_cpu());
        assert!(!ComputeDevice::Cuda(0).is_cpu());
    }

    #[test]
    fn cpu_device_computes() {
        let dev = ComputeDevice::Cpu.device().unwrap();
        let a = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, 2.0, 3.0, 4.0], [2, 2]), &dev);
        let s: Vec<f32> = a.clone().matmul(a).into_data().try_to_vec().unwrap();
        assert_eq!(s, vec![7.0, 10.0, 15.0, 22.0]);
    }

    #[cfg(not(feature = "wgpu"))]
    #[test]
    fn wgpu_without_the_feature_is_a_plain_error() {
        let e = ComputeDevice::Wgpu.device().unwrap_err();
        assert!(matches!(e, FmNetError::Device(_)), "{e:?}");
        assert_eq!(
            e.to_string(),
            "this build has no wgpu support: rebuild with --features wgpu"
        );
    }

    #[cfg(not(feature = "cuda"))]
    #[test]
    fn cuda_without_the_feature_is_a_plain_error() {
        for i in [0, 1] {
            let e = ComputeDevice::Cuda(i).device().unwrap_err();
            assert!(matches!(e, FmNetError::Device(_)), "{e:?}");
            assert_eq!(
                e.to_string(),
                "this build has no cuda support: rebuild with --features cuda"
            );
        }
    }
}
