//! `--devices`: where training runs. `cpu` is burn's flex backend (the default). CUDA GPUs
//! are picked by index (`cuda`, `cuda:1`, `cuda:0,1,2,3`, or just `0,1`) and need a binary
//! built with `--features cuda`. Several GPUs train data-parallel with burn's own
//! collective all-reduce (NCCL on CUDA); flex has no collective operations, so multi-device
//! training across devices is a CUDA-only mode.
//!
//! `wgpu` (a binary built with `--features wgpu`) trains on burn's wgpu backend, on whichever
//! graphics API wgpu finds first (Vulkan on Linux), its kernels compiled from WGSL by naga:
//! `wgpu` takes the best adapter, `wgpu:cpu` a software device (Mesa's lavapipe, what CI runs
//! the GPU tests on), `wgpu:N` the N-th discrete GPU. `vulkan`, `vulkan:cpu`, `vulkan:N`
//! (`--features vulkan`) pin Vulkan and compile cubecl's kernels straight to SPIR-V, the faster
//! path on a real GPU (lavapipe crashes compiling those; BENCHMARKS.md, "GPU backends").
//! cubecl's wgpu runtime has no collective operations, so it is one device at a time.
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
    /// One adapter of burn's wgpu backend.
    Wgpu {
        api: GraphicsApi,
        adapter: GpuAdapter,
    },
}

/// The graphics API a wgpu device runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GraphicsApi {
    /// `wgpu…`: wgpu's choice (Vulkan first on Linux), kernels compiled from WGSL.
    Auto,
    /// `vulkan…`: Vulkan only, kernels compiled to SPIR-V (`--features vulkan`).
    Vulkan,
}

/// Which adapter `wgpu…` / `vulkan…` names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GpuAdapter {
    /// `wgpu`: wgpu's choice (a high-power GPU first; `CUBECL_WGPU_DEFAULT_DEVICE` overrides).
    Best,
    /// `wgpu:cpu`: a software device such as Mesa's lavapipe.
    Cpu,
    /// `wgpu:N`: the N-th discrete GPU.
    Discrete(usize),
}

impl GraphicsApi {
    fn prefix(self) -> &'static str {
        match self {
            GraphicsApi::Auto => "wgpu",
            GraphicsApi::Vulkan => "vulkan",
        }
    }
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
        for api in [GraphicsApi::Auto, GraphicsApi::Vulkan] {
            let prefix = api.prefix();
            let rest = if s.eq_ignore_ascii_case(prefix) {
                None
            } else if let Some(rest) = s.strip_prefix(prefix).and_then(|r| r.strip_prefix(':')) {
                Some(rest.trim())
            } else {
                continue;
            };
            let adapter = match rest {
                None => GpuAdapter::Best,
                Some(r) if r.eq_ignore_ascii_case("cpu") => GpuAdapter::Cpu,
                Some(r) => match r.parse::<usize>() {
                    Ok(i) => GpuAdapter::Discrete(i),
                    Err(_) if r.contains(',') => {
                        bail!("--devices {s:?}: {prefix} trains on one device (cubecl's wgpu runtime has no all-reduce); use CUDA for several GPUs")
                    }
                    Err(_) => bail!("--devices {s:?}: expected `{prefix}`, `{prefix}:cpu` or `{prefix}:N` (the N-th discrete GPU)"),
                },
            };
            return Ok(DeviceChoice::Wgpu { api, adapter });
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
                .map_err(|_| anyhow::anyhow!("--devices {s:?}: expected `cpu`, `cpu:N`, `cuda`, `cuda:0,1`, GPU indices like `0,1`, or `wgpu`, `wgpu:cpu`, `wgpu:N`, `vulkan…`"))?;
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
            DeviceChoice::Wgpu { api, adapter } => match adapter {
                GpuAdapter::Best => write!(f, "{}", api.prefix()),
                GpuAdapter::Cpu => write!(f, "{}:cpu", api.prefix()),
                GpuAdapter::Discrete(i) => write!(f, "{}:{i}", api.prefix()),
            },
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
            DeviceChoice::Cuda(ids) => {
                let devices: Vec<Device> = ids.iter().map(|&i| Device::cuda(i)).collect();
                for d in &devices {
                    probe(d, self)?;
                }
                Ok(devices)
            }
            #[cfg(not(feature = "cuda"))]
            DeviceChoice::Cuda(_) => {
                bail!("--devices {self}: this bdc-occ was built without CUDA; rebuild with `cargo build --release --features cuda`")
            }
            #[cfg(feature = "wgpu")]
            DeviceChoice::Wgpu { api, adapter } => {
                use bdc_nn::burn::tensor::DeviceKind;
                let kind = match adapter {
                    GpuAdapter::Best => DeviceKind::DefaultDevice,
                    GpuAdapter::Cpu => DeviceKind::Cpu,
                    GpuAdapter::Discrete(i) => DeviceKind::DiscreteGpu(*i),
                };
                let device = match api {
                    GraphicsApi::Auto => Device::wgpu(kind),
                    #[cfg(feature = "vulkan")]
                    GraphicsApi::Vulkan => Device::vulkan(kind),
                    #[cfg(not(feature = "vulkan"))]
                    GraphicsApi::Vulkan => bail!(
                        "--devices {self}: this bdc-occ was built without SPIR-V; rebuild with `cargo build --release --features vulkan`, or use `wgpu…` (WGSL, any API)"
                    ),
                };
                probe(&device, self)?;
                Ok(vec![device])
            }
            #[cfg(not(feature = "wgpu"))]
            DeviceChoice::Wgpu { .. } => {
                bail!("--devices {self}: this bdc-occ was built without the GPU backend; rebuild with `cargo build --release --features wgpu` (or `vulkan`)")
            }
        }
    }
}

/// Runs one tiny op on `device` and reads it back, so that a missing driver or GPU is an
/// error naming the device before a run folder is written, not a panic deep inside a step
/// (wgpu and cubecl panic when no adapter matches).
pub fn probe(device: &Device, name: &DeviceChoice) -> Result<()> {
    use bdc_nn::burn::tensor::Tensor;
    let run = crate::panics::guard(|| (Tensor::<1>::from_floats([1.0, -2.0, 3.5], device) * 2.0).into_data().try_to_vec::<f32>());
    match run {
        Ok(Ok(v)) if v == [2.0, -4.0, 7.0] => Ok(()),
        Ok(Ok(v)) => bail!("device {name}: computed 2·[1, −2, 3.5] as {v:?}"),
        Ok(Err(e)) => bail!("device {name}: could not read a tensor back: {e:?}"),
        Err(why) => bail!("device {name} could not start ({why}); is its driver installed (Vulkan: a loader and an ICD such as Mesa's `mesa-vulkan-drivers`; CUDA: the NVIDIA driver)?"),
    }
}

impl DeviceChoice {
    /// The one device of a choice that names one (`cpu:N` and several GPUs are refused).
    pub fn single(&self) -> Result<Device> {
        if let DeviceChoice::CpuReplicas(_) = self {
            bail!("--device {self}: name one device (`cpu`, not CPU replicas)");
        }
        let mut devices = self.devices()?;
        if devices.len() != 1 {
            bail!("--device {self}: name one device, not {}", devices.len());
        }
        Ok(devices.remove(0))
    }

    /// How many replicas share each device: N for `cpu:N`, else 1.
    pub fn replicas_per_device(&self) -> usize {
        match self {
            DeviceChoice::CpuReplicas(n) => *n,
            _ => 1,
        }
    }
}
