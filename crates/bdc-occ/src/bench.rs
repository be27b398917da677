//! `bdc-occ bench`: the engine against float baselines, measured side by side in one run, on
//! the same shapes and thread counts (issue 6). Every record is a ratio of two timings taken
//! here and now; nothing is compared with a number measured elsewhere.
use anyhow::{Context, Result};
use bdc_engine::bconv::BinaryConvWeights;
use bdc_engine::bitpack;
use bdc_engine::fconv::{Affine, Epilogue, FloatConv};
use bdc_engine::layer::BinaryLayer;
use bdc_engine::output::{OutputStep, RPRelu, SignStep};
use bdc_engine::{Isa, Tensor};
use serde::Serialize;
use std::path::Path;
use std::time::Instant;

#[derive(Debug, Clone, Serialize)]
pub struct Record {
    pub name: String,
    pub isa: String,
    pub threads: usize,
    pub ms: f64,
    pub baseline: String,
    pub baseline_ms: f64,
    pub ratio: f64,
    /// Binary MACs per cycle per core (binary kernels only; from /proc/cpuinfo's clock).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub macs_per_cycle_per_core: Option<f64>,
    /// The float precision of our side (`f32`; binary layers are exact either way).
    pub precision: String,
    /// The CPU the record was measured on (CPUID brand, microarchitecture, caches): a ratio
    /// means nothing without it (issue 24).
    pub cpu: String,
}

pub struct BenchOptions {
    pub threads: Vec<usize>,
    /// Run ONNX Runtime through `scripts/bench_ort.py` for the float baselines.
    pub ort: bool,
    pub min_seconds: f64,
}

/// Median milliseconds of `f` (one warm-up; at least 3 runs, up to `min_seconds`).
pub fn time_ms(min_seconds: f64, mut f: impl FnMut()) -> f64 {
    f();
    let mut times = Vec::new();
    let start = Instant::now();
    while times.len() < 3 || (start.elapsed().as_secs_f64() < min_seconds && times.len() < 200) {
        let t = Instant::now();
        f();
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

fn cpu_mhz() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    text.lines().filter(|l| l.starts_with("cpu MHz")).filter_map(|l| l.split(':').nth(1)?.trim().parse().ok()).reduce(f64::max)
}

/// The project's one generator (`bdc_data::synth::world::Rng`, SplitMix64).
type Rng = bdc_data::synth::world::Rng;

/// ONNX Runtime's time for a float conv (+ bias + ReLU), via the script.
fn ort_conv_ms(shape: [usize; 7], threads: usize, min_seconds: f64) -> Result<f64> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/bench_ort.py");
    let arg = shape.iter().map(|v| v.to_string()).collect::<Vec<_>>().join(",");
    let out = std::process::Command::new("python3")
        .arg(&script)
        .args(["--conv", &arg, "--threads", &threads.to_string(), "--min-seconds", &min_seconds.to_string()])
        .output()
        .with_context(|| format!("cannot run {}", script.display()))?;
    if !out.status.success() {
        anyhow::bail!(
            "{} failed (is onnxruntime installed? `pip install onnxruntime onnx`): {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr).lines().last().unwrap_or("")
        );
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).context("bench_ort.py printed no JSON")?;
    v["ms"].as_f64().context("bench_ort.py: no `ms`")
}

/// The standard layer (issue 6): binary 3×3, 128→128, 100×100, with the fused output step
/// (α, BN, RPReLU, residual, next sign + pack).
fn standard_layer(rng: &mut Rng) -> (BinaryLayer, bdc_engine::PackedTensor, Tensor, SignStep) {
    let (c, h, w) = (128, 100, 100);
    let x = Tensor::from_vec(1, h, w, c, rng.vec(h * w * c));
    let packed = bitpack::pack(Isa::Scalar, &x, &vec![1.0; c], &vec![0.0; c]);
    let weights = BinaryConvWeights::from_latent(&rng.vec(c * c * 9), c, c, 3);
    let output = OutputStep {
        scale: weights.alpha.clone(),
        shift: rng.vec(c),
        rprelu: Some(RPRelu { bias0: rng.vec(c), slope: vec![0.25; c], bias1: rng.vec(c) }),
        residual_first: false,
    };
    let sign = SignStep { scale: vec![1.0; c], shift: rng.vec(c) };
    (BinaryLayer { weights, stride: 1, output }, packed, x, sign)
}

fn float_conv(rng: &mut Rng, ci: usize, co: usize, k: usize, stride: usize) -> FloatConv {
    let bn = Affine { scale: rng.vec(co), shift: rng.vec(co) };
    FloatConv::from_oihw(&rng.vec(co * ci * k * k), None, Some(&bn), co, ci, k, stride, k / 2)
}

/// ResNet-50 layers at BDC-T's input (one camera, 256×704): `(c, h, w, co, k, stride)`.
const RESNET50_LAYERS: [(usize, usize, usize, usize, usize, usize); 6] = [
    (3, 256, 704, 64, 7, 2),
    (64, 64, 176, 64, 3, 1),
    (64, 64, 176, 256, 1, 1),
    (128, 32, 88, 128, 3, 1),
    (256, 16, 44, 256, 3, 1),
    (1024, 16, 44, 256, 1, 1),
];

pub fn run(opts: &BenchOptions) -> Result<Vec<Record>> {
    let mut records = Vec::new();
    let mut rng = Rng::new(42);
    let mhz = cpu_mhz();
    let (layer, packed, residual, sign) = standard_layer(&mut rng);
    let fconv = float_conv(&mut rng, 128, 128, 3, 1);
    let macs = 100.0 * 100.0 * 128.0 * 128.0 * 9.0;
    for &threads in &opts.threads {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
        pool.install(|| -> Result<()> {
            let float_ms = time_ms(opts.min_seconds, || {
                let _ = fconv.forward(Isa::current().kernels(), &residual, Epilogue { residual: None, relu: true });
            });
            let ort_ms = if opts.ort { Some(ort_conv_ms([1, 128, 100, 100, 128, 3, 1], threads, opts.min_seconds)?) } else { None };
            for isa in Isa::available() {
                let ms = time_ms(opts.min_seconds, || {
                    let _ = layer.forward(isa, &packed, Some(&residual), true, Some(&sign));
                });
                let per_core = mhz.map(|f| macs / (ms * 1e-3) / (f * 1e6) / threads as f64);
                let mut push = |baseline: &str, baseline_ms: f64| {
                    records.push(Record {
                        macs_per_cycle_per_core: per_core,
                        ..record("standard_layer", isa.name(), threads, ms, baseline, baseline_ms)
                    })
                };
                if let Some(o) = ort_ms {
                    push("onnxruntime_conv3x3_f32", o);
                }
                push(&format!("engine_float_conv3x3_{}", bdc_engine::fconv::Precision::current().name()), float_ms);
            }
            if opts.ort {
                for &(c, h, w, co, k, s) in &RESNET50_LAYERS {
                    let conv = float_conv(&mut rng, c, co, k, s);
                    let x = Tensor::from_vec(1, h, w, c, rng.vec(h * w * c));
                    let ms = time_ms(opts.min_seconds, || {
                        let _ = conv.forward(Isa::current().kernels(), &x, Epilogue { residual: None, relu: true });
                    });
                    let o = ort_conv_ms([1, c, h, w, co, k, s], threads, opts.min_seconds)?;
                    records.push(record(&format!("resnet50_conv_{c}x{h}x{w}_to_{co}_k{k}s{s}"), "sgemm", threads, ms, "onnxruntime", o));
                }
            }
            Ok(())
        })?;
    }
    Ok(records)
}

/// The records as a Markdown table.
pub fn table(records: &[Record]) -> String {
    let mut s = String::from("| name | isa | threads | ms | baseline | baseline ms | speed-up | binary MACs/cycle/core |\n|---|---|---:|---:|---|---:|---:|---:|\n");
    for r in records {
        s += &format!(
            "| {} | {} | {} | {:.3} | {} | {} | {} | {} |\n",
            r.name,
            r.isa,
            r.threads,
            r.ms,
            r.baseline,
            // `--ours-only` records have no baseline: a dash, not NaN.
            if r.baseline_ms.is_finite() { format!("{:.3}", r.baseline_ms) } else { "–".into() },
            if r.ratio.is_finite() { format!("{:.2}×", r.ratio) } else { "–".into() },
            r.macs_per_cycle_per_core.map_or("".into(), |v| format!("{v:.0}"))
        );
    }
    s
}

// ---------------------------------------------------------------------------------------------
// Full-size comparisons (`bench --full`): a BDC unit at each BEV-encoder size against the
// training graph's eval forward of the same unit; BDC-T's BEV encoder + head against float
// FlashOcc's, both in the engine; the whole BDC-T network against the training graph's eval
// forward (latency here, peak memory in child processes that hold only one of them); and the
// deploy file against the float checkpoint.
use bdc_nn::burn::tensor::{Device, Distribution, Tensor as BurnTensor};
use bdc_nn::net::{BevDetOcc, NetConfig};

/// The process's peak resident memory (`VmHWM`), MiB.
pub fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok()))
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// A nuScenes-like six-camera rig for `b` samples at `input` (front-left key camera, nuScenes
/// intrinsics scaled to the input width, bottom crop), for timing and memory work.
pub fn rig(b: usize, input: [usize; 2]) -> bdc_nn::net::CameraGeometry {
    let yaws: [f64; 6] = [55.0, 0.0, -55.0, 110.0, 180.0, -110.0];
    let id4 = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];
    let cam = |yaw: f64| {
        let (s, c) = yaw.to_radians().sin_cos();
        let r0 = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]];
        let rz = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
        let mut m = id4;
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = (0..3).map(|k| rz[i][k] * r0[k][j]).sum();
            }
        }
        m[0][3] = c;
        m[1][3] = s;
        m[2][3] = 1.5;
        m
    };
    let scale = input[1] as f64 / 1600.0;
    let k = [[1266.0 * scale, 0.0, 816.0 * scale], [0.0, 1266.0 * scale, 491.0 * scale], [0.0, 0.0, 1.0]];
    let crop_top = 900.0 * scale - input[0] as f64;
    let eye3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    bdc_nn::net::CameraGeometry {
        sensor2egos: vec![yaws.iter().map(|&y| cam(y)).collect(); b],
        ego2globals: vec![vec![id4; 6]; b],
        intrins: vec![vec![k; 6]; b],
        post_rots: vec![vec![eye3; 6]; b],
        post_trans: vec![vec![[0.0, -crop_top, 0.0]; 6]; b],
        bda: vec![eye3; b],
    }
}

fn random_net(config: &Path) -> Result<(NetConfig, BevDetOcc)> {
    let cfg = NetConfig::from_file(config)?;
    let device = Device::flex();
    device.seed(7);
    let net = BevDetOcc::new(&cfg.model, &device)?;
    Ok((cfg, net))
}

/// The BEV encoder + head of `net` on a random BEV map, as a timed closure.
fn bev_part(net: &bdc_engine::net::Network, i: Isa) -> impl FnMut() + '_ {
    let [dx, dy, dz] = net.view_transformer.grid;
    let c = dz * net.view_transformer.out_channels;
    let mut rng = Rng::new(9);
    let bev = Tensor::from_vec(1, dy, dx, c, rng.vec(dy * dx * c));
    move || {
        let _ = net.bev_encoder_and_head(i, &bev);
    }
}

fn record(name: &str, isa: &str, threads: usize, ms: f64, baseline: &str, baseline_ms: f64) -> Record {
    Record {
        name: name.into(),
        isa: isa.into(),
        threads,
        ms,
        baseline: baseline.into(),
        baseline_ms,
        ratio: baseline_ms / ms,
        macs_per_cycle_per_core: None,
        precision: bdc_engine::fconv::Precision::current().name().into(),
        cpu: cpu(),
    }
}

/// [`Record::cpu`] of this machine.
pub fn cpu() -> String {
    bdc_engine::cpu::Cpu::get().describe()
}

/// One record of `scripts/bench_peers.py`.
#[derive(Debug, Clone, serde::Deserialize)]
struct PeerRecord {
    name: String,
    engine: String,
    precision: String,
    ms: f64,
}

/// `bench --peers`: FlashOcc's float parts in ONNX Runtime fp32, OpenVINO fp32 and OpenVINO's
/// default precision (`scripts/bench_peers.py`, same thread count), beside the engine's own
/// time for the same part in this run: the image backbone and neck of six cameras, the float
/// FlashOcc BEV encoder + neck + head, BDC-T's binary one, and whole frames (the peers' parts
/// summed; the LSS view transform, not an ONNX op, counts on our side only).
///
/// `rounds` alternates the two sides (ours, the peers, ours, …) and keeps each part's fastest
/// round on both sides: on a shared VM whose speed swings 2× over minutes, one round of each
/// can put ours in a slow minute and the peers in a fast one (or the reverse). `ours_only`
/// times our side alone (records against `none`), to compare two builds of ours.
pub fn run_peers(configs: &Path, threads: usize, min_seconds: f64, isa: Isa, rounds: usize, ours_only: bool) -> Result<Vec<Record>> {
    let mut ours: Vec<(&'static str, f64)> = Vec::new();
    let mut peers: Vec<PeerRecord> = Vec::new();
    for _ in 0..rounds.max(1) {
        keep_fastest(&mut ours, our_parts(configs, threads, min_seconds, isa)?, |a, b| a.0 == b.0, |r| r.1);
        if !ours_only {
            keep_fastest(
                &mut peers,
                peer_parts(threads, min_seconds)?,
                |a, b| (&a.name, &a.engine, &a.precision) == (&b.name, &b.engine, &b.precision),
                |r| r.ms,
            );
        }
    }
    if ours_only {
        return Ok(ours.into_iter().map(|(name, ms)| record(name, isa.name(), threads, ms, "none", f64::NAN)).collect());
    }
    Ok(pair_with_peers(&ours, &peers, isa, threads))
}

/// Merges a round into the fastest so far, record by record.
fn keep_fastest<T>(best: &mut Vec<T>, round: Vec<T>, same: impl Fn(&T, &T) -> bool, ms: impl Fn(&T) -> f64) {
    for r in round {
        match best.iter_mut().find(|b| same(b, &r)) {
            Some(b) if ms(&r) < ms(b) => *b = r,
            Some(_) => {}
            None => best.push(r),
        }
    }
}

/// One run of `scripts/bench_peers.py`.
fn peer_parts(threads: usize, min_seconds: f64) -> Result<Vec<PeerRecord>> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/bench_peers.py");
    let o = std::process::Command::new("python3")
        .arg(&script)
        .args(["--threads", &threads.to_string(), "--min-seconds", &min_seconds.max(1.0).to_string()])
        .output()
        .context("cannot run python3 scripts/bench_peers.py (pip install onnx onnxruntime openvino)")?;
    if !o.status.success() {
        anyhow::bail!("scripts/bench_peers.py failed: {}", String::from_utf8_lossy(&o.stderr));
    }
    serde_json::from_slice(&o.stdout).context("scripts/bench_peers.py printed no JSON list")
}

/// Our side of `bench --peers`: each part's time on `isa`'s kernels.
fn our_parts(configs: &Path, threads: usize, min_seconds: f64, isa: Isa) -> Result<Vec<(&'static str, f64)>> {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    let (_, flash) = random_net(&configs.join("flashocc-r50.toml"))?;
    let ef = crate::lower::network(&flash)?;
    let (_, bdct) = random_net(&configs.join("bdc-t.toml"))?;
    let eb = crate::lower::network(&bdct)?;
    let [h, w] = flash.lss.input_size;
    let mut rng = Rng::new(5);
    let cams: Vec<Tensor> = (0..6).map(|_| Tensor::from_vec(1, h, w, 3, rng.vec(h * w * 3))).collect();
    let geometry = rig(1, [h, w]);
    pool.install(|| -> Result<Vec<(&'static str, f64)>> {
        // As the network runs them (`Network::logits`): the six cameras through
        // `ResNet::forward_images`, the neck on all six at once.
        let camera = |i: usize| cams[i].clone();
        let resnet = time_ms(min_seconds, || {
            let _ = ef.img_backbone.forward_images(isa, cams.len(), &camera);
        });
        let feats = ef.img_backbone.forward_images(isa, cams.len(), &camera);
        let fpn = time_ms(min_seconds, || {
            let _ = ef.img_neck.forward(isa, &feats);
        });
        let flash_bev = time_ms(min_seconds, bev_part(&ef, isa));
        let bdct_bev = time_ms(min_seconds, bev_part(&eb, isa));
        let (plan_f, plan_b) = (crate::lower::pool_plan(&flash, &geometry)?, crate::lower::pool_plan(&bdct, &geometry)?);
        // The deployment path (`Deployed::run`): logits only, intermediates freed early.
        let flash_net = time_ms(0.0, || {
            let _ = ef.logits(isa, cams.len(), &camera, &plan_f, 1);
        });
        let bdct_net = time_ms(0.0, || {
            let _ = eb.logits(isa, cams.len(), &camera, &plan_b, 1);
        });
        // The standard binary layer (fused output step) against one float conv of its shape.
        let mut lrng = Rng::new(42);
        let (layer, packed, residual, sign) = standard_layer(&mut lrng);
        let standard = time_ms(min_seconds, || {
            let _ = layer.forward(isa, &packed, Some(&residual), true, Some(&sign));
        });
        Ok(vec![
            ("standard_layer_conv3x3_128x100x100", standard),
            ("resnet50_6x256x704", resnet),
            ("custom_fpn_6x16x44", fpn),
            ("flashocc_bev_encoder_neck_head_64x200x200", flash_bev),
            ("bdc_t_bev_encoder_neck_head_64x200x200", bdct_bev),
            ("flashocc_network_6x256x704", flash_net),
            ("bdc_t_network_6x256x704", bdct_net),
        ])
    })
}

/// Our parts against the peers' same parts (BDC-T's BEV part against FlashOcc's; whole frames
/// against the peers' three parts summed).
fn pair_with_peers(ours: &[(&'static str, f64)], peers: &[PeerRecord], isa: Isa, threads: usize) -> Vec<Record> {
    // Each (engine, precision) once, in the script's order.
    let mut engines: Vec<(String, String)> = Vec::new();
    for p in peers {
        let e = (p.engine.clone(), p.precision.clone());
        if !engines.contains(&e) {
            engines.push(e);
        }
    }
    let peer_ms =
        |part: &str, e: &(String, String)| peers.iter().find(|p| p.name == part && p.engine == e.0 && p.precision == e.1).map(|p| p.ms);
    let mut out = Vec::new();
    for &(name, ms) in ours {
        for e in &engines {
            // Our part against the same part; BDC-T's against FlashOcc's; whole frames against
            // the peers' backbone + neck + BEV parts summed.
            let base = match name {
                "bdc_t_bev_encoder_neck_head_64x200x200" => peer_ms("flashocc_bev_encoder_neck_head_64x200x200", e),
                "flashocc_network_6x256x704" | "bdc_t_network_6x256x704" => {
                    ["resnet50_6x256x704", "custom_fpn_6x16x44", "flashocc_bev_encoder_neck_head_64x200x200"]
                        .iter()
                        .map(|p| peer_ms(p, e))
                        .sum::<Option<f64>>()
                }
                part => peer_ms(part, e),
            };
            if let Some(b) = base {
                out.push(record(
                    name,
                    isa.name(),
                    threads,
                    ms,
                    &format!("flashocc_{} {} {}", if name.contains("network") { "float_parts" } else { "same_part" }, e.0, e.1),
                    b,
                ));
            }
        }
    }
    out
}

/// `bench --full`: see the section comment. `configs` is the folder holding `bdc-t.toml` and
/// `flashocc-r50.toml`.
pub fn run_full(configs: &Path, threads: usize, min_seconds: f64, work: &Path, isa: Isa) -> Result<Vec<Record>> {
    let mut out = Vec::new();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    // Built and lowered once: timed here, then saved for the peak-memory children.
    let (_, bdct) = random_net(&configs.join("bdc-t.toml"))?;
    let eb = crate::lower::network(&bdct)?;
    pool.install(|| -> Result<()> {
        // One BDC unit per BEV-encoder size (BDC-T: with_bn = false).
        let device = Device::flex();
        device.seed(3);
        for (c, s) in [(128usize, 100usize), (256, 50), (512, 25)] {
            let unit = bdc_nn::units::BdcUnit::new(&bdc_nn::units::BdcConfig::v3(false), c, c, 1, &device)?;
            let sd = bdc_nn::state_dict::collect(&unit);
            let engine_unit = crate::lower::bdc_unit(&sd, "", &unit)?;
            let x = BurnTensor::<4>::random([1, c, s, s], Distribution::Normal(0.0, 1.0), &device);
            let xv = x.clone().into_data().convert::<f32>().try_into_vec::<f32>().unwrap_or_default();
            let xe = Tensor::from_nchw(1, c, s, s, &xv);
            use bdc_nn::units::Forward;
            let graph_ms = time_ms(min_seconds, || {
                let _ = unit.forward(x.clone()).into_data();
            });
            for i in Isa::available() {
                let ms = time_ms(min_seconds, || {
                    let _ = engine_unit.forward(i, &xe);
                });
                out.push(record(&format!("bdc_unit_{c}x{s}x{s}"), i.name(), threads, ms, "training_graph_eval", graph_ms));
            }
        }
        // BEV encoder + head: BDC-T against float FlashOcc, both in the engine.
        let (_, flash) = random_net(&configs.join("flashocc-r50.toml"))?;
        let ef = crate::lower::network(&flash)?;
        let flash_ms = time_ms(min_seconds, bev_part(&ef, isa));
        for i in Isa::available() {
            let ms = time_ms(min_seconds, bev_part(&eb, i));
            out.push(record("bdc_t_bev_encoder_and_head", i.name(), threads, ms, "flashocc_bev_encoder_and_head_engine_float", flash_ms));
        }
        // The whole BDC-T network, 6 × 256 × 704: engine against the training graph (eval).
        let [h, w] = bdct.lss.input_size;
        let geometry = rig(1, [h, w]);
        let x = BurnTensor::<5>::random([1, 6, 3, h, w], Distribution::Normal(0.0, 1.0), &Device::flex());
        let xv = x.clone().into_data().convert::<f32>().try_into_vec::<f32>().unwrap_or_default();
        let graph_ms = time_ms(0.0, || {
            let _ = bdct.forward(x.clone(), &geometry).map(|o| o.logits.into_data());
        });
        let plan = crate::lower::pool_plan(&bdct, &geometry)?;
        let xe = Tensor::from_nchw(6, 3, h, w, &xv);
        for i in Isa::available() {
            let ms = time_ms(0.0, || {
                let _ = eb.forward(i, &xe, &plan, 1);
            });
            out.push(record("bdc_t_network_6x256x704", i.name(), threads, ms, "training_graph_eval", graph_ms));
        }
        out.extend(bench_4d(configs, threads)?);
        Ok(())
    })?;
    // Peak memory, each side in its own process holding only its model.
    std::fs::create_dir_all(work)?;
    let model = work.join("bdc-t-random.bdc");
    let meta = std::fs::read_to_string(configs.join("bdc-t.toml"))?;
    bdc_engine::format::save(&eb, &meta, &model)?;
    let ckpt = work.join("bdc-t-random.safetensors");
    bdc_nn::state_dict::collect(&bdct).save_safetensors(&ckpt)?;
    drop((eb, bdct));
    let exe = std::env::current_exe()?;
    let child = |what: &str, arg: &Path| -> Result<f64> {
        let o =
            std::process::Command::new(&exe).args(["bench-peak", what]).arg(arg).env("RAYON_NUM_THREADS", threads.to_string()).output()?;
        if !o.status.success() {
            anyhow::bail!("bench-peak {what}: {}", String::from_utf8_lossy(&o.stderr));
        }
        String::from_utf8_lossy(&o.stdout).trim().parse::<f64>().context("bench-peak printed no number")
    };
    let engine_mib = child("engine", &model)?;
    let graph_mib = child("graph", &configs.join("bdc-t.toml"))?;
    out.push(record("bdc_t_network_peak_rss_mib", isa.name(), threads, engine_mib, "training_graph_eval_peak_rss_mib", graph_mib));
    let (mb, cb) = (std::fs::metadata(&model)?.len() as f64 / 1048576.0, std::fs::metadata(&ckpt)?.len() as f64 / 1048576.0);
    out.push(record("bdc_t_deploy_file_mib", "-", threads, mb, "float_checkpoint_mib", cb));
    Ok(out)
}

/// The three frames of a 4D sample on the benchmark rig: the ego 4 m further ahead per frame
/// (8 m/s at nuScenes' 0.5 s between key frames).
pub fn rig_4d(input: [usize; 2]) -> bdc_nn::net::StereoGeometry {
    let frames = (0..3)
        .map(|f| {
            let mut g = rig(1, input);
            for m in g.ego2globals[0].iter_mut() {
                m[0][3] = -4.0 * f as f64;
            }
            g
        })
        .collect();
    bdc_nn::net::StereoGeometry { frames }
}

/// `bench --full`'s 4D part: the whole BDC-T-4D at 6 × 256 × 704, the training graph's
/// three-frame forward against the engine's (same work) and against one video-stream step
/// (one new frame, the previous frame's image features cached).
pub fn bench_4d(configs: &Path, threads: usize) -> Result<Vec<Record>> {
    let cfg = NetConfig::from_file(&configs.join("bdc-t-4d.toml"))?;
    let device = Device::flex();
    device.seed(11);
    let net = bdc_nn::net::BevStereo4DOcc::new(&cfg.model, &device)?;
    let engine = crate::lower::stereo_network(&net)?;
    let [h, w] = net.lss.input_size;
    let geo = rig_4d([h, w]);
    let x = BurnTensor::<5>::random([1, 18, 3, h, w], Distribution::Normal(0.0, 1.0), &device);
    let xv = x.clone().into_data().convert::<f32>().try_into_vec::<f32>().unwrap_or_default();
    let graph_ms = time_ms(0.0, || {
        let _ = net.forward(x.clone(), &geo).map(|o| o.logits.into_data());
    });
    drop(net);
    // Camera-major `n·3 + f` → one NHWC batch per frame.
    let plane = 3 * h * w;
    let frame = |f: usize| {
        let v: Vec<f32> = (0..6).flat_map(|n| xv[(n * 3 + f) * plane..(n * 3 + f + 1) * plane].iter().copied()).collect();
        Tensor::from_nchw(6, 3, h, w, &v)
    };
    let xs = [frame(0), frame(1), frame(2)];
    let mut out = Vec::new();
    for i in Isa::available().into_iter().filter(|i| *i >= Isa::Avx2) {
        let full = time_ms(0.0, || {
            let _ = engine.forward(i, [&xs[0], &xs[1], &xs[2]], [&geo.frames[0], &geo.frames[1], &geo.frames[2]]);
        });
        out.push(record("bdc_t_4d_network_6x256x704", i.name(), threads, full, "training_graph_eval_3_frames", graph_ms));
        // The stream sees t−2 and t−1 first; each timed step is then a new frame with the
        // previous one cached (its plans included: the relative pose changes every frame).
        let mut stream = bdc_engine::stereo_net::StereoStream::new();
        for f in [2, 1] {
            stream.step(&engine, i, &xs[f], &geo.frames[f]).map_err(|e| anyhow::anyhow!(e))?;
        }
        let step = time_ms(0.0, || {
            let _ = stream.step(&engine, i, &xs[0], &geo.frames[0]);
        });
        out.push(record("bdc_t_4d_stream_step_6x256x704", i.name(), threads, step, "training_graph_eval_3_frames", graph_ms));
    }
    Ok(out)
}

/// The child side of the peak-memory measurement: one full-size forward, prints VmHWM (MiB).
pub fn peak(what: &str, arg: &Path) -> Result<f64> {
    match what {
        "engine" => {
            let d = crate::deploy::Deployed::load(arg)?;
            let [h, w] = d.network.input_size;
            let plan = d.plan(&rig(1, [h, w]))?;
            let mut rng = Rng::new(1);
            let _ = d.run(Isa::current(), &rng.vec(6 * 3 * h * w), &plan)?;
        }
        "graph" => {
            let (cfg, net) = random_net(arg)?;
            let [h, w] = cfg.model.img_view_transformer.input_size;
            let x = BurnTensor::<5>::random([1, 6, 3, h, w], Distribution::Normal(0.0, 1.0), &Device::flex());
            let _ = net.forward(x, &rig(1, [h, w]))?.logits.into_data();
        }
        other => anyhow::bail!("bench-peak: `{other}` is neither engine nor graph"),
    }
    Ok(peak_rss_mib())
}
