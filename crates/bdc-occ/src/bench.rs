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

struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
    fn vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.next()).collect()
    }
}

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
fn standard_layer(rng: &mut Lcg) -> (BinaryLayer, bdc_engine::PackedTensor, Tensor, SignStep) {
    let (c, h, w) = (128, 100, 100);
    let x = Tensor::from_vec(1, h, w, c, rng.vec(h * w * c));
    let packed = bitpack::pack(Isa::Scalar, &x, &vec![1.0; c], &vec![0.0; c]);
    let weights = BinaryConvWeights::from_latent(&rng.vec(c * c * 9), c, c, 3);
    let output = OutputStep {
        scale: weights.alpha.clone(),
        shift: rng.vec(c),
        rprelu: Some(RPRelu { bias0: rng.vec(c), slope: vec![0.25; c], bias1: rng.vec(c) }),
    };
    let sign = SignStep { scale: vec![1.0; c], shift: rng.vec(c) };
    (BinaryLayer { weights, stride: 1, output }, packed, x, sign)
}

fn float_conv(rng: &mut Lcg, ci: usize, co: usize, k: usize, stride: usize) -> FloatConv {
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
    let mut rng = Lcg(42);
    let mhz = cpu_mhz();
    let (layer, packed, residual, sign) = standard_layer(&mut rng);
    let fconv = float_conv(&mut rng, 128, 128, 3, 1);
    let macs = 100.0 * 100.0 * 128.0 * 128.0 * 9.0;
    for &threads in &opts.threads {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
        pool.install(|| -> Result<()> {
            let float_ms = time_ms(opts.min_seconds, || {
                let _ = fconv.forward(&residual, Epilogue { residual: None, relu: true });
            });
            let ort_ms = if opts.ort { Some(ort_conv_ms([1, 128, 100, 100, 128, 3, 1], threads, opts.min_seconds)?) } else { None };
            for isa in Isa::available() {
                let ms = time_ms(opts.min_seconds, || {
                    let _ = layer.forward(isa, &packed, Some(&residual), true, Some(&sign));
                });
                let per_core = mhz.map(|f| macs / (ms * 1e-3) / (f * 1e6) / threads as f64);
                let mut push = |baseline: &str, baseline_ms: f64| {
                    records.push(Record {
                        name: "standard_layer".into(),
                        isa: isa.name().into(),
                        threads,
                        ms,
                        baseline: baseline.into(),
                        baseline_ms,
                        ratio: baseline_ms / ms,
                        macs_per_cycle_per_core: per_core,
                    })
                };
                if let Some(o) = ort_ms {
                    push("onnxruntime_conv3x3_f32", o);
                }
                push("engine_float_conv3x3_f32", float_ms);
            }
            if opts.ort {
                for &(c, h, w, co, k, s) in &RESNET50_LAYERS {
                    let conv = float_conv(&mut rng, c, co, k, s);
                    let x = Tensor::from_vec(1, h, w, c, rng.vec(h * w * c));
                    let ms = time_ms(opts.min_seconds, || {
                        let _ = conv.forward(&x, Epilogue { residual: None, relu: true });
                    });
                    let o = ort_conv_ms([1, c, h, w, co, k, s], threads, opts.min_seconds)?;
                    records.push(Record {
                        name: format!("resnet50_conv_{c}x{h}x{w}_to_{co}_k{k}s{s}"),
                        isa: "gemm-crate".into(),
                        threads,
                        ms,
                        baseline: "onnxruntime".into(),
                        baseline_ms: o,
                        ratio: o / ms,
                        macs_per_cycle_per_core: None,
                    });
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
            "| {} | {} | {} | {:.3} | {} | {:.3} | {:.2}× | {} |\n",
            r.name,
            r.isa,
            r.threads,
            r.ms,
            r.baseline,
            r.baseline_ms,
            r.ratio,
            r.macs_per_cycle_per_core.map_or("".into(), |v| format!("{v:.0}"))
        );
    }
    s
}
