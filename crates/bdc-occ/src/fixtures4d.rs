//! The 4D-stereo fixtures (`../shared/fixtures-4d`, README there): whole `BEVStereo4DOCC`
//! networks with every recorded intermediate, the stereo cost volume and the SID depth loss.
use crate::fixture_compare::{check_argmax, geometry_from_inputs, host, tolerance, Checker, Outcome};
use anyhow::{anyhow, bail, Result};
use bdc_engine::geometry::Mat4;
use bdc_engine::stereo::{self, StereoCalibration, StereoPlan};
use bdc_nn::burn::tensor::{Device, Tensor, TensorData};
use bdc_nn::net::{BevStereo4DOcc, NetConfig, StereoGeometry};
use bdc_nn::state_dict::{Entry, LoadMode, StateDict};
use serde_json::Value;
use std::path::Path;

fn parts(pth: &Path) -> Result<(StateDict, StateDict, StateDict)> {
    Ok((
        StateDict::from_pth_key(pth, Some("state_dict"))?,
        StateDict::from_pth_key(pth, Some("inputs"))?,
        StateDict::from_pth_key(pth, Some("outputs"))?,
    ))
}

fn done(c: Checker) -> Outcome {
    if c.failures.is_empty() {
        Outcome::Passed(c.total)
    } else {
        Outcome::Failed(c.failures.join("; "), c.total)
    }
}

/// `[outer][b][n]` matrices as `(B, outer, N, 4, 4)` f32.
fn batch_major(m: &[Vec<Vec<Mat4>>]) -> Vec<f32> {
    let (outer, b) = (m.len(), m.first().map_or(0, |x| x.len()));
    let mut out = Vec::new();
    for bi in 0..b {
        for f in m.iter().take(outer) {
            for mat in &f[bi] {
                out.extend(mat.iter().flatten().map(|&v| v as f32));
            }
        }
    }
    out
}

/// A whole 4D network: built from the JSON's reduced config, loaded strictly, every recorded
/// intermediate compared, and the argmax except at near-ties.
pub fn run_network(json: &Value, pth: &Path, device: &Device) -> Result<Outcome> {
    let cfg = NetConfig::from_fixture_args(json.get("args").unwrap_or(&Value::Null))?;
    let device = device.clone();
    let (weights, inputs, outputs) = parts(pth)?;
    let (net, _) = bdc_nn::state_dict::load(BevStereo4DOcc::new(&cfg.model, &device)?, &weights, LoadMode::Strict, &device)?;
    let imgs = inputs.get("imgs").ok_or_else(|| anyhow!("inputs lack `imgs`"))?;
    let s = &imgs.shape;
    if s.len() != 5 || s[1] % 3 != 0 {
        bail!("imgs must be (B, 3·N, 3, H, W), got {s:?}");
    }
    let imgs_t = Tensor::<5>::from_data(TensorData::new(imgs.values.clone(), [s[0], s[1], s[2], s[3], s[4]]), &device);
    let geometry = StereoGeometry::from_frame_major(&geometry_from_inputs(&inputs)?, s[1] / 3)?;
    let out = net.forward(imgs_t, &geometry)?;
    let mut c = Checker::new(tolerance(json));
    let cmp = |c: &mut Checker, name: &str, got: Vec<f32>| {
        if let Some(reference) = outputs.get(name) {
            c.check(name, &got, reference)
        }
    };
    cmp(&mut c, "sensor2keyegos", batch_major(&out.sensor2keyegos));
    cmp(&mut c, "curr2adjsensor", batch_major(&out.curr2adjsensor));
    cmp(&mut c, "frame2.stereo_feat", host(out.frame2_stereo_feat.clone()));
    for (f, fr) in out.frames.iter().enumerate() {
        let p = |k: &str| format!("frame{f}.{k}");
        cmp(&mut c, &p("stereo_feat"), host(fr.stereo_feat.clone()));
        for (i, t) in fr.img_backbone.iter().enumerate() {
            cmp(&mut c, &p(&format!("img_backbone.{}", i + 1)), host(t.clone()));
        }
        cmp(&mut c, &p("neck"), host(fr.neck.clone()));
        cmp(&mut c, &p("mlp_input"), host(fr.mlp_input.clone()));
        cmp(&mut c, &p("depthnet.bn"), host(fr.depth_net.bn.clone()));
        cmp(&mut c, &p("depthnet.reduce_conv"), host(fr.depth_net.reduce_conv.clone()));
        cmp(&mut c, &p("depthnet.context_se"), host(fr.depth_net.context_se.clone()));
        cmp(&mut c, &p("depthnet.depth_se"), host(fr.depth_net.depth_se.clone()));
        cmp(&mut c, &p("cost_volume"), host(fr.cost_volume.clone()));
        cmp(&mut c, &p("cost_volume_net"), host(fr.depth_net.cost_volume_net.clone()));
        cmp(&mut c, &p("depthnet.depth_conv.2"), host(fr.depth_net.depth_conv_2.clone()));
        cmp(&mut c, &p("depthnet.aspp"), host(fr.depth_net.aspp.clone()));
        cmp(&mut c, &p("depth_net"), host(fr.depth_net.out.clone()));
        cmp(&mut c, &p("depth"), host(fr.depth.clone()));
        cmp(&mut c, &p("ego_coor"), fr.lifted.ego_coor.iter().flat_map(|q| q.map(|v| v as f32)).collect());
        cmp(&mut c, &p("bev"), host(fr.bev.clone()));
        cmp(&mut c, &p("pre_process"), host(fr.pre_process.clone()));
    }
    cmp(&mut c, "bev_cat", host(out.bev_cat.clone()));
    for (i, t) in out.bev_backbone.iter().enumerate() {
        cmp(&mut c, &format!("bev_backbone.{i}"), host(t.clone()));
    }
    cmp(&mut c, "bev_neck", host(out.bev_neck.clone()));
    cmp(&mut c, "occ_head.final_conv", host(out.final_conv.clone()));
    let logits = host(out.logits.clone());
    if outputs.get("occ_logits").is_none() {
        c.failures.push("outputs lack `occ_logits`, the main output".into());
    }
    cmp(&mut c, "occ_logits", logits.clone());
    check_argmax(&mut c, "occ_argmax", &logits, &outputs);
    // Every recorded output must have been compared: a name we do not produce is a failure.
    let missed: Vec<String> = outputs.entries.keys().filter(|k| *k != "occ_argmax" && !c.compared.contains(k)).cloned().collect();
    for k in missed {
        c.failures.push(format!("{k}: an output this checker does not produce"));
    }
    Ok(done(c))
}

fn mats<const R: usize, const C: usize>(e: &Entry) -> Result<Vec<Vec<[[f64; C]; R]>>> {
    let (b, n) = (*e.shape.first().unwrap_or(&0), *e.shape.get(1).unwrap_or(&0));
    if e.values.len() != b * n * R * C {
        bail!("a {R}×{C} matrix input has shape {:?}", e.shape);
    }
    Ok((0..b)
        .map(|bi| {
            (0..n)
                .map(|ni| {
                    let v = &e.values[(bi * n + ni) * R * C..];
                    std::array::from_fn(|i| std::array::from_fn(|j| v[i * C + j] as f64))
                })
                .collect()
        })
        .collect())
}

/// The cost-volume fixture's inputs: the plan from its calibration and frustum, the two
/// features (NCHW), their channels and map size, and the bias.
struct CostVolumeCase {
    plan: StereoPlan,
    prev: Vec<f32>,
    curr: Vec<f32>,
    channels: usize,
    cameras: usize,
    hw: [usize; 2],
    bias: f32,
}

fn cost_volume_case(json: &Value, inputs: &StateDict) -> Result<CostVolumeCase> {
    let get = |k: &str| inputs.get(k).ok_or_else(|| anyhow!("inputs lack `{k}`"));
    let (prev, curr) = (get("prev")?, get("curr")?);
    let [cameras, ch, h, w] = prev.shape[..] else { bail!("prev must be (B·N, C, H, W), got {:?}", prev.shape) };
    let fr = get("frustum")?;
    let [d, fh, fw, 3] = fr.shape[..] else { bail!("frustum must be (D, H, W, 3), got {:?}", fr.shape) };
    if (fh, fw) != (h, w) {
        bail!("frustum {fh}×{fw} vs stereo map {h}×{w}");
    }
    let frustum: Vec<[f64; 3]> = fr.values.chunks(3).map(|p| [p[0] as f64, p[1] as f64, p[2] as f64]).collect();
    let k2s = mats::<4, 4>(get("k2s_sensor")?)?;
    let intrins = mats::<3, 3>(get("intrins")?)?;
    let post_rots = mats::<3, 3>(get("post_rots")?)?;
    let pt = get("post_trans")?;
    let post_trans: Vec<Vec<[f64; 3]>> = (0..pt.shape[0])
        .map(|b| (0..pt.shape[1]).map(|n| std::array::from_fn(|i| pt.values[(b * pt.shape[1] + n) * 3 + i] as f64)).collect())
        .collect();
    let calib = StereoCalibration { k2s: &k2s, intrins: &intrins, post_rots: &post_rots, post_trans: &post_trans };
    Ok(CostVolumeCase {
        plan: StereoPlan::new(&calib, &frustum, d, h, w)?,
        prev: prev.values.clone(),
        curr: curr.values.clone(),
        channels: ch,
        cameras,
        hw: [h, w],
        bias: json.pointer("/args/bias").and_then(Value::as_f64).unwrap_or(5.0) as f32,
    })
}

/// `DepthNet.calculate_cost_volumn`: the grid, the warped previous feature, the L1 cost, the
/// exact-zero `invalid` mask (compared exactly) and the cost volume.
pub fn run_cost_volume(json: &Value, pth: &Path) -> Result<Outcome> {
    let (_, inputs, outputs) = parts(pth)?;
    let case = cost_volume_case(json, &inputs)?;
    Ok(check_cost_volume(json, &case, &outputs)?.0)
}

/// The NCHW cost volume of `case` checked against the fixture's outputs; also returns it.
fn check_cost_volume(json: &Value, case: &CostVolumeCase, outputs: &StateDict) -> Result<(Outcome, Vec<f32>)> {
    let plan = &case.plan;
    let cv = stereo::cost_volume(plan, &case.prev, &case.curr, case.channels, case.bias, true)?;
    let mut c = Checker::new(tolerance(json));
    // Every output the fixture records is compared; only the main one must be recorded (the
    // intermediates were reassembled from captured calls, and a fixture may lack one).
    let cmp = |c: &mut Checker, name: &str, got: &[f32]| match outputs.get(name) {
        Some(reference) => c.check(name, got, reference),
        None if name == "cost_volume" => c.failures.push(format!("outputs lack `{name}`, the main output")),
        None => {}
    };
    cmp(&mut c, "cost_volume", &cv.cost_volume);
    cmp(&mut c, "cost_l1", &cv.cost_l1);
    cmp(&mut c, "warped_prev", &cv.warped_prev);
    cmp(&mut c, "grid", &plan.grid.iter().flatten().copied().collect::<Vec<f32>>());
    match outputs.get("invalid") {
        Some(r) if r.values.len() == cv.invalid.len() => {
            let differ = r.values.iter().zip(&cv.invalid).filter(|(a, b)| (**a != 0.0) != **b).count();
            if differ > 0 {
                c.failures.push(format!("invalid: {differ} of {} samples differ (must match exactly)", r.values.len()));
            }
        }
        Some(r) => c.failures.push(format!("invalid: {} values, {} computed", r.values.len(), cv.invalid.len())),
        None => {}
    }
    Ok((done(c), cv.cost_volume))
}

/// `get_depth_loss`: the patch minima, SID indices, one-hot labels and foreground mask
/// (exactly), and the loss.
pub fn run_depth_loss(json: &Value, pth: &Path, device: &Device) -> Result<Outcome> {
    run_depth_loss_with(json, pth, false, device)
}

/// `--engine`: the same targets, and the loss summed in plain f64 on the host (no burn), as a
/// deployment that monitors its depth head would compute it.
pub fn run_engine_depth_loss(json: &Value, pth: &Path) -> Result<Outcome> {
    run_depth_loss_with(json, pth, true, &Device::flex())
}

fn run_depth_loss_with(json: &Value, pth: &Path, host_sum: bool, device: &Device) -> Result<Outcome> {
    use bdc_nn::loss::{depth_loss, DepthTargets};
    let (_, inputs, outputs) = parts(pth)?;
    let args = json.get("args").ok_or_else(|| anyhow!("no args"))?;
    let grid: bdc_nn::net::config::GridCfg = serde_json::from_value(args.get("grid_config").cloned().unwrap_or_default())?;
    let input_size: [usize; 2] = serde_json::from_value(args.get("input_size").cloned().unwrap_or_default())?;
    let downsample = args.get("downsample").and_then(Value::as_u64).unwrap_or(16) as usize;
    let lss = bdc_engine::geometry::LssConfig {
        grid: bdc_engine::geometry::GridConfig { x: grid.x, y: grid.y, z: grid.z, depth: grid.depth },
        input_size,
        in_channels: 1,
        out_channels: 1,
        downsample,
        sid: args.get("sid").and_then(Value::as_bool).unwrap_or(false),
    };
    let weight = args.get("loss_depth_weight").and_then(Value::as_f64).unwrap_or(0.05);
    let gt = inputs.get("gt_depth").ok_or_else(|| anyhow!("inputs lack `gt_depth`"))?;
    let [b, n, h, w] = gt.shape[..] else { bail!("gt_depth must be (B, N, H, W), got {:?}", gt.shape) };
    let preds = inputs.get("depth_preds").ok_or_else(|| anyhow!("inputs lack `depth_preds`"))?;
    let [bn, d, fh, fw] = preds.shape[..] else { bail!("depth_preds must be (B·N, D, fH, fW), got {:?}", preds.shape) };
    if bn != b * n || d != lss.depth_channels() || (fh, fw) != (h / downsample, w / downsample) {
        bail!("depth_preds {:?} do not match gt_depth {:?} and D = {}", preds.shape, gt.shape, lss.depth_channels());
    }
    let targets = DepthTargets::new(&gt.values, bn, h, w, downsample, &lss);
    let device = device.clone();
    let p = Tensor::<4>::from_data(TensorData::new(preds.values.clone(), [bn, d, fh, fw]), &device);
    let loss = if host_sum {
        // BCE over the foreground rows, each log clamped at −100 as PyTorch's.
        let mut sum = 0.0f64;
        for (row, bin) in targets.bin.iter().enumerate() {
            let Some(k) = bin else { continue };
            let (cam, pix) = (row / (fh * fw), row % (fh * fw));
            for dd in 0..d {
                let q = preds.values[(cam * d + dd) * fh * fw + pix] as f64;
                sum -= if dd == *k { q.ln().max(-100.0) } else { (1.0 - q).ln().max(-100.0) };
            }
        }
        vec![(weight * sum / targets.foreground().max(1) as f64) as f32]
    } else {
        host(depth_loss(p, &targets, weight))
    };
    let mut c = Checker::new(tolerance(json));
    let exact = |c: &mut Checker, name: &str, got: &[f32]| match outputs.get(name) {
        Some(r) if r.values.len() == got.len() => {
            let differ = r.values.iter().zip(got).filter(|(a, b)| a != b).count();
            if differ > 0 {
                c.failures.push(format!("{name}: {differ} of {} values differ (must match exactly)", got.len()));
            }
        }
        Some(r) => c.failures.push(format!("{name}: {} values, {} computed", r.values.len(), got.len())),
        None => {}
    };
    let mut labels = vec![0.0f32; targets.bin.len() * d];
    for (i, bin) in targets.bin.iter().enumerate() {
        if let Some(k) = bin {
            labels[i * d + k] = 1.0;
        }
    }
    exact(&mut c, "depth_labels", &labels);
    exact(&mut c, "fg_mask", &targets.bin.iter().map(|b| if b.is_some() { 1.0 } else { 0.0 }).collect::<Vec<_>>());
    for (name, got) in [("gt_depth_patch_min", &targets.patch_min), ("gt_depth_sid_index", &targets.index), ("loss_depth", &loss)] {
        match outputs.get(name) {
            Some(r) => c.check(name, got, r),
            None if name == "loss_depth" => c.failures.push(format!("outputs lack `{name}`, the main output")),
            None => {}
        }
    }
    Ok(done(c))
}

/// A whole 4D network through the engine on every ISA path: the frames' stereo features, necks,
/// cost volumes, depth probabilities, BEVs and pre-processed BEVs, `bev_cat` and the logits
/// within tolerance, the argmax except at near-ties, and the logits identical across paths.
pub fn run_engine_network(json: &Value, pth: &Path) -> Result<Outcome> {
    use bdc_engine::{Isa, Tensor as EngineTensor};
    let cfg = NetConfig::from_fixture_args(json.get("args").unwrap_or(&Value::Null))?;
    let device = Device::flex();
    let (weights, inputs, outputs) = parts(pth)?;
    let (net, _) = bdc_nn::state_dict::load(BevStereo4DOcc::new(&cfg.model, &device)?, &weights, LoadMode::Strict, &device)?;
    let engine = crate::lower::stereo_network(&net)?;
    let imgs = inputs.get("imgs").ok_or_else(|| anyhow!("inputs lack `imgs`"))?;
    let [b, n3, c, h, w] = imgs.shape[..] else { bail!("imgs must be (B, 3·N, 3, H, W), got {:?}", imgs.shape) };
    let n = n3 / 3;
    // Camera-major `n·3 + f` → one NHWC batch per frame.
    let plane = c * h * w;
    let frame = |f: usize| {
        let mut v = Vec::with_capacity(b * n * plane);
        for bi in 0..b {
            for ni in 0..n {
                let i = bi * n3 + ni * 3 + f;
                v.extend_from_slice(&imgs.values[i * plane..(i + 1) * plane]);
            }
        }
        EngineTensor::from_nchw(b * n, c, h, w, &v)
    };
    let xs = [frame(0), frame(1), frame(2)];
    let geo = StereoGeometry::from_frame_major(&geometry_from_inputs(&inputs)?, n)?;
    let mut ck = Checker::new(tolerance(json));
    let mut first: Option<Vec<f32>> = None;
    let d = engine.depth_net.depth_bins;
    for isa in Isa::available() {
        let out =
            engine.forward(isa, [&xs[0], &xs[1], &xs[2]], [&geo.frames[0], &geo.frames[1], &geo.frames[2]]).map_err(|e| anyhow!(e))?;
        let mut named = |name: &str, got: Vec<f32>| {
            if let Some(reference) = outputs.get(name) {
                ck.check(&format!("{name} ({isa})"), &got, reference);
            }
        };
        for f in 0..2 {
            let (im, bev) = (&out.frames[f], &out.bevs[f]);
            named(&format!("frame{f}.stereo_feat"), im.stereo_feat.to_nchw());
            named(&format!("frame{f}.neck"), im.neck.to_nchw());
            named(&format!("frame{f}.cost_volume"), im.cost_volume.to_nchw());
            let dn = bev.depth_net.to_nchw();
            let per = bev.depth_net.h * bev.depth_net.w;
            let ch = bev.depth_net.c;
            named(&format!("frame{f}.depth"), (0..bev.depth_net.n).flat_map(|k| dn[k * ch * per..(k * ch + d) * per].to_vec()).collect());
            named(&format!("frame{f}.bev"), bev.bev.to_nchw());
            named(&format!("frame{f}.pre_process"), bev.pre_process.to_nchw());
        }
        named("bev_cat", out.bev_cat.to_nchw());
        named("occ_logits", out.logits.clone());
        check_argmax(&mut ck, &format!("occ_argmax ({isa})"), &out.logits, &outputs);
        match &first {
            None => first = Some(out.logits),
            Some(f) if *f != out.logits => ck.failures.push(format!("{isa}: logits differ from the {} path", Isa::Scalar)),
            _ => {}
        }
    }
    if !ck.compared.iter().any(|k| k.starts_with("occ_logits")) {
        ck.failures.push("no occ_logits to compare".into());
    }
    Ok(done(ck))
}

/// The cost volume through the engine's NHWC path: the same values as the reference layout.
pub fn run_engine_cost_volume(json: &Value, pth: &Path) -> Result<Outcome> {
    // The NCHW run (the training graph's) must pass first; then the NHWC path must give the
    // same cost volume bit for bit.
    let (_, inputs, outputs) = parts(pth)?;
    let c = cost_volume_case(json, &inputs)?;
    let (nchw, reference) = check_cost_volume(json, &c, &outputs)?;
    let ([h, w], ch, d) = (c.hw, c.channels, c.plan.depth);
    let to_nhwc = |v: &[f32]| bdc_engine::Tensor::from_nchw(c.cameras, ch, h, w, v).data;
    let nhwc = stereo::cost_volume_nhwc(&c.plan, &to_nhwc(&c.prev), &to_nhwc(&c.curr), ch, c.bias)?;
    let back = bdc_engine::Tensor::from_vec(c.cameras, h, w, d, nhwc).to_nchw();
    Ok(match nchw {
        Outcome::Passed(dev) if back == reference => Outcome::Passed(dev),
        Outcome::Passed(_) => Outcome::Failed("the NHWC cost volume differs from the NCHW one".into(), Default::default()),
        other => other,
    })
}
