//! `bdc-occ check-fixtures`: runs the golden fixtures made by the authors' PyTorch modules
//! (format: ARCHITECTURE.md "Golden fixtures") through our modules and compares outputs, gradients and the BN
//! running statistics after a train-mode step.
use anyhow::{anyhow, bail, Context, Result};
use bdc_nn::burn::tensor::{Device, Tensor, TensorData};
use bdc_nn::net::{BevDetOcc, NetConfig};
use bdc_nn::spec::{DescribedModule, ModuleSpec};
use bdc_nn::state_dict::{Entry, LoadMode, StateDict};
use serde_json::Value;
use std::path::{Path, PathBuf};

use crate::fixture_compare::{check_argmax, host, tolerance, Checker};
pub use crate::fixture_compare::{compare, geometry_from_inputs, Deviation, Outcome, Tolerance};

#[derive(Debug, Clone)]
pub struct FixtureResult {
    pub name: String,
    pub outcome: Outcome,
}

/// Lists the fixtures (`NAME.json` with a `NAME.pth` beside it) in the given folders or files,
/// sorted by name.
pub fn discover(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut found: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("cannot list {}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.extension().is_some_and(|x| x == "json"))
                .collect();
            found.sort();
            out.extend(found);
        } else if p.is_file() {
            out.push(p.with_extension("json"));
        } else {
            bail!("{} is neither a fixture folder nor a fixture file", p.display());
        }
    }
    Ok(out)
}

fn to_tensor(e: &Entry, device: &Device) -> Tensor<4> {
    let mut shape = e.shape.clone();
    while shape.len() < 4 {
        shape.insert(0, 1);
    }
    Tensor::from_data(TensorData::new(e.values.clone(), shape), device)
}

/// Which implementation runs the fixtures.
#[derive(Debug, Clone)]
pub enum Runner {
    /// The training graph (burn) on a device (flex, Vulkan, CUDA), forward and, for gradient
    /// fixtures, backward.
    TrainingGraph(Device),
    /// The bit-packed engine, on every ISA path this CPU has (eval fixtures only).
    Engine,
}

fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not valid JSON", path.display()))
}

/// Runs one fixture given its JSON path.
pub fn check_one(json_path: &Path) -> FixtureResult {
    check_one_with(json_path, &Runner::training_graph())
}

impl Runner {
    /// The training graph on burn's flex CPU backend (the default).
    pub fn training_graph() -> Self {
        Runner::TrainingGraph(Device::flex())
    }
}

/// Runs one fixture through `runner`.
pub fn check_one_with(json_path: &Path, runner: &Runner) -> FixtureResult {
    let name = json_path.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
    // A module that cannot run the fixture's input (e.g. a channel count the description does
    // not match) must be a failed fixture, not an aborted run.
    let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| match runner {
        Runner::TrainingGraph(device) => run_fixture(json_path, device),
        Runner::Engine => run_engine_fixture(json_path),
    }));
    let outcome = match run {
        Ok(Ok(o)) => o,
        Ok(Err(e)) => Outcome::Failed(format!("{e:#}"), Deviation::default()),
        Err(panic) => {
            let msg = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "unknown panic".into());
            Outcome::Failed(format!("the module could not run the fixture's input: {msg}"), Deviation::default())
        }
    };
    FixtureResult { name, outcome }
}

fn run_fixture(json_path: &Path, device: &Device) -> Result<Outcome> {
    let json = read_json(json_path)?;
    let kind = json.get("kind").and_then(Value::as_str).unwrap_or("");
    let pth = json_path.with_extension("pth");
    match kind {
        "BEVDetOCC" => return run_network_fixture(&json, &pth, device),
        "BEVStereo4DOCC" => return crate::fixtures4d::run_network(&json, &pth, device),
        "DepthNet.calculate_cost_volumn" => return crate::fixtures4d::run_cost_volume(&json, &pth),
        "LSSViewTransformerBEVDepth.get_depth_loss" => return crate::fixtures4d::run_depth_loss(&json, &pth, device),
        _ => {}
    }
    let spec = ModuleSpec::from_json(&json)?;
    let train = json.get("mode").and_then(Value::as_str) == Some("train");
    let device = if train { device.clone().autodiff() } else { device.clone() };
    let weights = StateDict::from_pth_key(&pth, Some("state_dict"))?;
    let inputs = StateDict::from_pth_key(&pth, Some("inputs"))?;
    let outputs = StateDict::from_pth_key(&pth, Some("outputs"))?;
    let (module, _) = DescribedModule::build(&spec, &device)?.load(&weights, LoadMode::Strict)?;
    let tol = tolerance(&json);

    let x_entry = inputs.get("x").ok_or_else(|| anyhow!("{}: inputs lack `x`", pth.display()))?;
    let mut x = to_tensor(x_entry, &device);
    if train {
        x = x.require_grad();
    }
    let y = module.forward(x.clone());
    let y_ref = outputs.get("y").ok_or_else(|| anyhow!("{}: outputs lack `y`", pth.display()))?;
    if y.dims().to_vec() != y_ref.shape {
        bail!("output shape {:?}, reference {:?}", y.dims(), y_ref.shape);
    }
    let mut c = Checker::new(tol);
    c.check("y", &host(y.clone()), y_ref);

    if train {
        let grads_ref = StateDict::from_pth_key(&pth, Some("grads"))?;
        let r = inputs.get("R").ok_or_else(|| anyhow!("{}: inputs lack `R`", pth.display()))?;
        let loss = (y * to_tensor(r, &device)).sum();
        let grads = loss.backward();
        let dx = x.grad(&grads).ok_or_else(|| anyhow!("no gradient reached the input"))?;
        let dx_ref = grads_ref.get("input.x").ok_or_else(|| anyhow!("grads lack `input.x`"))?;
        c.check("grad input.x", &host(dx), dx_ref);
        let ours = module.grads(&grads);
        for (key, reference) in grads_ref.entries.iter().filter_map(|(k, v)| Some((k.strip_prefix("param.")?, v))) {
            match ours.get(key) {
                Some(g) if g.values.len() == reference.values.len() => c.check(&format!("grad {key}"), &g.values, reference),
                Some(g) => c.failures.push(format!("grad {key}: shape {:?}, reference {:?}", g.shape, reference.shape)),
                None => c.failures.push(format!("grad {key}: no gradient")),
            }
        }
        let state = module.state();
        for (key, reference) in outputs.entries.iter().filter_map(|(k, v)| Some((k.strip_prefix("state_after.")?, v))) {
            match state.get(key) {
                Some(s) => c.check(&format!("state_after {key}"), &s.values, reference),
                None => c.failures.push(format!("state_after {key}: no such buffer")),
            }
        }
    }
    Ok(if c.failures.is_empty() { Outcome::Passed(c.total) } else { Outcome::Failed(c.failures.join("; "), c.total) })
}

/// A whole network (`BEVDetOCC`): built from the reduced config in the JSON, every recorded
/// intermediate compared, and the argmax compared except at near-ties.
/// A whole-network fixture's network (built from the JSON's reduced config, loaded strictly),
/// inputs and outputs.
fn load_network_fixture(json: &Value, pth: &Path, device: &Device) -> Result<(BevDetOcc, StateDict, StateDict)> {
    let cfg = NetConfig::from_fixture_args(json.get("args").unwrap_or(&Value::Null))?;
    let weights = StateDict::from_pth_key(pth, Some("state_dict"))?;
    let inputs = StateDict::from_pth_key(pth, Some("inputs"))?;
    let outputs = StateDict::from_pth_key(pth, Some("outputs"))?;
    let (net, _) = bdc_nn::state_dict::load(BevDetOcc::new(&cfg.model, device)?, &weights, LoadMode::Strict, device)?;
    Ok((net, inputs, outputs))
}

fn run_network_fixture(json: &Value, pth: &Path, device: &Device) -> Result<Outcome> {
    let (net, inputs, outputs) = load_network_fixture(json, pth, device)?;
    let imgs = inputs.get("imgs").ok_or_else(|| anyhow!("inputs lack `imgs`"))?;
    let s = &imgs.shape;
    if s.len() != 5 {
        bail!("imgs must be (B, N, 3, H, W), got {s:?}");
    }
    let imgs_t = Tensor::<5>::from_data(TensorData::new(imgs.values.clone(), [s[0], s[1], s[2], s[3], s[4]]), device);
    let geometry = geometry_from_inputs(&inputs)?;
    let out = net.forward(imgs_t, &geometry)?;
    let mut c = Checker::new(tolerance(json));
    let compare_named = |c: &mut Checker, name: &str, got: Vec<f32>| {
        if let Some(reference) = outputs.get(name) {
            c.check(name, &got, reference)
        }
    };
    let s2k: Vec<f32> = out.lifted.sensor2keyego.iter().flatten().flat_map(|m| m.iter().flatten().map(|v| *v as f32)).collect();
    compare_named(&mut c, "sensor2keyego", s2k);
    for (i, f) in out.img_backbone.iter().enumerate() {
        compare_named(&mut c, &format!("img_backbone.{i}"), host(f.clone()));
    }
    compare_named(&mut c, "neck", host(out.neck.clone()));
    compare_named(&mut c, "depth_net", host(out.depth_net.clone()));
    compare_named(&mut c, "depth", host(out.depth.clone()));
    let ego: Vec<f32> = out.lifted.ego_coor.iter().flat_map(|p| p.map(|v| v as f32)).collect();
    compare_named(&mut c, "ego_coor", ego);
    compare_named(&mut c, "bev", host(out.bev.clone()));
    for (i, f) in out.bev_backbone.iter().enumerate() {
        compare_named(&mut c, &format!("bev_backbone.{i}"), host(f.clone()));
    }
    compare_named(&mut c, "bev_neck", host(out.bev_neck.clone()));
    compare_named(&mut c, "occ_head.final_conv", host(out.final_conv.clone()));
    let logits = host(out.logits.clone());
    compare_named(&mut c, "occ_logits", logits.clone());
    check_argmax(&mut c, "occ_argmax", &logits, &outputs);
    Ok(if c.failures.is_empty() { Outcome::Passed(c.total) } else { Outcome::Failed(c.failures.join("; "), c.total) })
}

/// Runs all fixtures, printing one line each and the totals; returns (passed, failed, skipped).
pub fn check_all(paths: &[PathBuf], out: &mut dyn std::io::Write) -> Result<(usize, usize, usize)> {
    check_all_with(paths, &Runner::training_graph(), out)
}

/// As `check_all`, through `runner`.
pub fn check_all_with(paths: &[PathBuf], runner: &Runner, out: &mut dyn std::io::Write) -> Result<(usize, usize, usize)> {
    let fixtures = discover(paths)?;
    let (mut passed, mut failed, mut skipped) = (0, 0, 0);
    for f in &fixtures {
        let r = check_one_with(f, runner);
        match &r.outcome {
            Outcome::Passed(d) => {
                passed += 1;
                writeln!(out, "ok      {:<40} max abs {:.2e}  max rel {:.2e}", r.name, d.max_abs, d.max_rel)?;
            }
            Outcome::Failed(why, d) => {
                failed += 1;
                writeln!(out, "FAILED  {:<40} max abs {:.2e}  max rel {:.2e}  {why}", r.name, d.max_abs, d.max_rel)?;
            }
            Outcome::Skipped(why) => {
                skipped += 1;
                writeln!(out, "skipped {:<40} {why}", r.name)?;
            }
        }
    }
    if skipped > 0 {
        writeln!(out, "{skipped} skipped")?;
    }
    writeln!(out, "{passed} passed, {failed} failed")?;
    Ok((passed, failed, skipped))
}

/// An eval fixture through the engine: lowered from the fixture's state dict, run on every
/// ISA path; the outputs must be within the fixture's tolerance of the reference and
/// identical across ISA paths (the popcounts are exact and the float steps shared).
fn run_engine_fixture(json_path: &Path) -> Result<Outcome> {
    use bdc_engine::{Isa, Tensor as EngineTensor};
    let json = read_json(json_path)?;
    let kind = json.get("kind").and_then(Value::as_str).unwrap_or("");
    if json.get("mode").and_then(Value::as_str) == Some("train") {
        return Ok(Outcome::Skipped("a gradient fixture (the engine has no backward)".into()));
    }
    let pth = json_path.with_extension("pth");
    if kind == "BEVDetOCC" {
        return run_engine_network_fixture(&json, &pth);
    }
    match kind {
        "BEVStereo4DOCC" => return crate::fixtures4d::run_engine_network(&json, &pth),
        "DepthNet.calculate_cost_volumn" => return crate::fixtures4d::run_engine_cost_volume(&json, &pth),
        "LSSViewTransformerBEVDepth.get_depth_loss" => return crate::fixtures4d::run_engine_depth_loss(&json, &pth),
        _ => {}
    }
    let weights = StateDict::from_pth_key(&pth, Some("state_dict"))?;
    let inputs = StateDict::from_pth_key(&pth, Some("inputs"))?;
    let outputs = StateDict::from_pth_key(&pth, Some("outputs"))?;
    // The module tree fixes the structure (strides, shapes); the walk reads the weights.
    let spec = ModuleSpec::from_json(&json)?;
    let (module, _) = DescribedModule::build(&spec, &Device::flex())?.load(&weights, LoadMode::Strict)?;
    let unit = crate::lower::any_module(&module.state(), "", &module.module)?;
    let x = inputs.get("x").ok_or_else(|| anyhow!("{}: inputs lack `x`", pth.display()))?;
    let y_ref = outputs.get("y").ok_or_else(|| anyhow!("{}: outputs lack `y`", pth.display()))?;
    let [n, c, h, w] = x.shape[..] else { bail!("input `x` has shape {:?}, expected NCHW", x.shape) };
    let x = EngineTensor::from_nchw(n, c, h, w, &x.values);
    let mut c = Checker::new(tolerance(&json));
    let mut first: Option<Vec<f32>> = None;
    for isa in Isa::available() {
        let y = unit.forward(isa, &x);
        if [y.n, y.c, y.h, y.w].to_vec() != y_ref.shape {
            bail!("{isa}: output shape {:?} (NCHW), reference {:?}", [y.n, y.c, y.h, y.w], y_ref.shape);
        }
        let y = y.to_nchw();
        c.check(&format!("y ({isa})"), &y, y_ref);
        match &first {
            None => first = Some(y),
            Some(f) if *f != y => c.failures.push(format!("{isa}: output differs from the {} path", Isa::Scalar)),
            _ => {}
        }
    }
    Ok(if c.failures.is_empty() { Outcome::Passed(c.total) } else { Outcome::Failed(c.failures.join("; "), c.total) })
}

/// A whole network through the engine on every ISA path: the intermediates the fixture
/// records (neck, BEV, BEV stages, BEV neck, logits) within tolerance, the argmax equal except
/// at the reference's near-ties, and the logits identical across ISA paths.
fn run_engine_network_fixture(json: &Value, pth: &Path) -> Result<Outcome> {
    use bdc_engine::{Isa, Tensor as EngineTensor};
    let (net, inputs, outputs) = load_network_fixture(json, pth, &Device::flex())?;
    let engine = match crate::lower::network(&net) {
        Ok(e) => e,
        Err(e) => return Ok(Outcome::Skipped(format!("{e:#}"))),
    };
    let imgs = inputs.get("imgs").ok_or_else(|| anyhow!("inputs lack `imgs`"))?;
    let [b, n, c, h, w] = imgs.shape[..] else { bail!("imgs must be (B, N, 3, H, W), got {:?}", imgs.shape) };
    let x = EngineTensor::from_nchw(b * n, c, h, w, &imgs.values);
    let geometry = geometry_from_inputs(&inputs)?;
    let plan = crate::lower::pool_plan(&net, &geometry)?;
    let mut ck = Checker::new(tolerance(json));
    let mut first: Option<Vec<f32>> = None;
    for isa in Isa::available() {
        let out = engine.forward(isa, &x, &plan, b);
        let mut named = |name: &str, got: Vec<f32>| {
            if let Some(reference) = outputs.get(name) {
                ck.check(&format!("{name} ({isa})"), &got, reference);
            }
        };
        named("neck", out.neck.to_nchw());
        named("bev", out.bev.to_nchw());
        for (i, f) in out.bev_backbone.iter().enumerate() {
            named(&format!("bev_backbone.{i}"), f.to_nchw());
        }
        named("bev_neck", out.bev_neck.to_nchw());
        named("occ_logits", out.logits.clone());
        check_argmax(&mut ck, &format!("occ_argmax ({isa})"), &out.logits, &outputs);
        match &first {
            None => first = Some(out.logits),
            Some(f) if *f != out.logits => ck.failures.push(format!("{isa}: logits differ from the {} path", Isa::Scalar)),
            _ => {}
        }
    }
    Ok(if ck.failures.is_empty() { Outcome::Passed(ck.total) } else { Outcome::Failed(ck.failures.join("; "), ck.total) })
}

/// `full`'s part classes and `with_bn` choices on the reduced model of a whole-network fixture,
/// so that every shipped network can be built and run at the fixtures' size.
pub fn with_parts_of(reduced: &bdc_nn::net::ModelConfig, full: &bdc_nn::net::ModelConfig) -> bdc_nn::net::ModelConfig {
    let mut m = reduced.clone();
    m.img_backbone.kind = full.img_backbone.kind.clone();
    m.img_neck.kind = full.img_neck.kind.clone();
    m.img_neck.with_bn = full.img_neck.with_bn;
    m.img_bev_encoder_backbone.kind = full.img_bev_encoder_backbone.kind.clone();
    m.img_bev_encoder_backbone.with_bn = full.img_bev_encoder_backbone.with_bn;
    m.img_bev_encoder_neck.kind = full.img_bev_encoder_neck.kind.clone();
    m.img_bev_encoder_neck.with_bn = full.img_bev_encoder_neck.with_bn;
    if let (Some(h), Some(f)) = (&mut m.occ_head, &full.occ_head) {
        h.kind = f.kind.clone();
        h.with_bn = f.with_bn;
    }
    m
}
