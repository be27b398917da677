//! `--devices`: where training runs. `cpu` is burn's flex backend (the default). CUDA GPUs
//! are picked by index (`cuda`, `cuda:1`, `cuda:0,1,2,3`, or just `0,1`) and need a binary
//! built with `--features cuda`. Several GPUs train data-parallel with burn's own
//! collective all-reduce (NCCL on CUDA); flex has no collective operations, so multi-device
//! training across devices is a CUDA-only mode.
//!
//! `cpu:N` trains N data-parallel replicas on the CPU inside one process, one thread each
//! (`train.rs`, `CpuReplicas`), `--batch` samples each, the gradients averaged and the batch
//! norms synchronised across the replicas (`bdc_nn::layers::sync_batch_norm`), and each
//! replica's part of the loss divided by the whole step's normaliser (`train.rs`,
//! `StepShare`): `cpu:N --batch B` takes the steps of one net with `--batch N·B`, N threads
//! at a time. The demo trains its batch of 2 that way (`cpu:2 --batch 1`, ~1.5× faster per
//! epoch on 2 cores; BENCHMARKS.md, "Training throughput").
use anyhow::{bail, Result};
use bdc_nn::burn::tensor::Device;
use std::fmt;
use std::str::FromStr;

#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    #[default]
    Cpu,
    /// `cpu:N` (N ≥ 2): N replicas on the CPU, one thread each.
    CpuReplicas(usize),
    Cuda(Vec<usize>),
}

impl FromStr for DeviceChoice {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        let s = s.trim();
        if s.eq_ignore_ascii_case("cpu") || s.eq_ignore_ascii_case("flex") {
            return Ok(DeviceChoice::Cpu);
        }
        if let Some(n) = s.strip_prefix("cpu:").or_else(|| s.strip_prefix("flex:")) {
            let n: usize = n
                .trim()
                .parse()
                .map_err(|_| anyhow::anyhow!("--devices {s:?}: expected `cpu:N` with N the number of CPU replicas, e.g. `cpu:2`"))?;
            return match n {
                0 => bail!("--devices {s:?}: at least one CPU replica is needed"),
                1 => Ok(DeviceChoice::Cpu),
                n if n > MAX_CPU_REPLICAS => bail!("--devices {s:?}: at most {MAX_CPU_REPLICAS} CPU replicas"),
                n => Ok(DeviceChoice::CpuReplicas(n)),
            };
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
            DeviceChoice::CpuReplicas(n) => write!(f, "cpu:{n}"),
            DeviceChoice::Cuda(ids) => {
                write!(f, "cuda:{}", ids.iter().map(|i| i.to_string()).collect::<Vec<_>>().join(","))
            }
        }
    }
}

/// More CPU replicas than this is a typo, not a machine (each holds a copy of the graph).
pub const MAX_CPU_REPLICAS: usize = 256;

impl DeviceChoice {
    /// The inference devices (without autodiff), in rank order; `cpu:N` is one device.
    pub fn devices(&self) -> Result<Vec<Device>> {
        match self {
            DeviceChoice::Cpu | DeviceChoice::CpuReplicas(_) => Ok(vec![Device::flex()]),
            #[cfg(feature = "cuda")]
            DeviceChoice::Cuda(ids) => Ok(ids.iter().map(|&i| Device::cuda(i)).collect()),
            #[cfg(not(feature = "cuda"))]
            DeviceChoice::Cuda(_) => {
                bail!("--devices {self}: this bdc-occ was built without CUDA; rebuild with `cargo build --release --features cuda`")
            }
        }
    }
}

impl DeviceChoice {
    /// How many replicas share each device: N for `cpu:N`, else 1.
    pub fn replicas_per_device(&self) -> usize {
        match self {
            DeviceChoice::CpuReplicas(n) => *n,
            _ => 1,
        }
    }
}
