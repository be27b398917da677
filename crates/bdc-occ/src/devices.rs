//! `--devices`: where training runs. `cpu` is burn's flex backend (the default). CUDA GPUs
//! are picked by index (`cuda`, `cuda:1`, `cuda:0,1,2,3`, or just `0,1`) and need a binary
//! built with `--features cuda`. Several GPUs train data-parallel with burn's own
//! collective all-reduce (NCCL on CUDA); flex has no collective operations, so multi-device
//! training is a CUDA-only mode.
use anyhow::{bail, Result};
use bdc_nn::burn::tensor::Device;
use std::fmt;
use std::str::FromStr;

#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    #[default]
    Cpu,
    Cuda(Vec<usize>),
}

impl FromStr for DeviceChoice {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        let s = s.trim();
        if s.eq_ignore_ascii_case("cpu") || s.eq_ignore_ascii_case("flex") {
            return Ok(DeviceChoice::Cpu);
        }
        let list = if s.eq_ignore_ascii_case("cuda") {
            "0"
        } else if let Some(rest) = s.strip_prefix("cuda:") {
            rest
        } else {
            s
        };
        let mut ids = Vec::new();
        for part in list.split(',') {
            let id: usize = part
                .trim()
                .parse()
                .map_err(|_| anyhow::anyhow!("--devices {s:?}: expected `cpu`, `cuda`, `cuda:0,1` or GPU indices like `0,1`"))?;
            if ids.contains(&id) {
                bail!("--devices {s:?}: GPU {id} is listed twice");
            }
            ids.push(id);
        }
        Ok(DeviceChoice::Cuda(ids))
    }
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DeviceChoice::Cpu => write!(f, "cpu"),
            DeviceChoice::Cuda(ids) => {
                write!(f, "cuda:{}", ids.iter().map(|i| i.to_string()).collect::<Vec<_>>().join(","))
            }
        }
    }
}

impl DeviceChoice {
    /// The inference devices (without autodiff), in rank order.
    pub fn devices(&self) -> Result<Vec<Device>> {
        match self {
            DeviceChoice::Cpu => Ok(vec![Device::flex()]),
            #[cfg(feature = "cuda")]
            DeviceChoice::Cuda(ids) => Ok(ids.iter().map(|&i| Device::cuda(i)).collect()),
            #[cfg(not(feature = "cuda"))]
            DeviceChoice::Cuda(_) => {
                bail!("--devices {self}: this bdc-occ was built without CUDA; rebuild with `cargo build --release --features cuda`")
            }
        }
    }
}
