//! The 4D-stereo network (`BEVStereo4DOCC`) as one ONNX graph for one sample's calibration
//! *and poses*: the key frame, the previous frame and the stereo reference frame come in as
//! one input `(1, 3·N, 3, H, W)`, camera-major (`n·3 + f`), exactly the tensor `eval` feeds
//! the training graph.
//!
//! What the poses fix is lowered to constants, as the single-frame view transform is:
//! - each frame's lift into the key ego (`lift_with_key`): the same constant gathers and
//!   per-cell sums as the single-frame export (`super::splat`);
//! - the stereo cost volume (`bdc_engine::stereo::cost_volume`, BEVStereo's
//!   `calculate_cost_volumn` under `grid_sample`): the warp of the older frame's stage-0
//!   feature is four constant `Gather`s of its pixels times constant bilinear weights (the
//!   `StereoPlan` taps, zero outside the map as `grid_sample`'s zero padding); the cost is the
//!   L1 distance to the current feature summed in groups of 4 channels, plus the configured
//!   bias where the warped test channel is exactly 0, and a softmax over the depth bins;
//! - the depth net's camera vectors (`get_mlp_input`) are constant inputs of its MLPs.
//!
//! Other poses (another sample, another rig) need a new export; the metadata says whose these are.
use super::emit::{self, conv_or_norm, key, linear, Emit};
use super::graph::{Graph, V};
use super::{splat, INPUT};
use anyhow::{bail, Result};
use bdc_engine::stereo::{StereoPlan, GROUP};
use bdc_nn::net::bev_neck::StepKind;
use bdc_nn::net::bev_stereo4d::{camera_vectors, FramePoses, FRAMES};
use bdc_nn::net::depthnet::{Aspp, DepthConvLayer, DepthNet, Mlp, PoolLayer, SeLayer, MLP_INPUT};
use bdc_nn::net::resnet::ConvOrNorm;
use bdc_nn::net::{BevStereo4DOcc, StereoGeometry};

/// The 4D network as a graph for one sample; returns the graph, its input and logits, and the
/// frustum points in the grid over both lifted frames.
pub fn build_stereo_graph(net: &BevStereo4DOcc, input_shape: &[usize], geometry: &StereoGeometry) -> Result<(Graph, V, V, usize)> {
    build_stereo_graph_in_chunks(net, input_shape, geometry, CHUNK_VALUES)
}

/// [`build_stereo_graph`] with the cost volume warped in chunks of depth bins of at most
/// `chunk_values` warped values (at least one bin).
pub fn build_stereo_graph_in_chunks(
    net: &BevStereo4DOcc,
    input_shape: &[usize],
    geometry: &StereoGeometry,
    chunk_values: usize,
) -> Result<(Graph, V, V, usize)> {
    let [b, n3, c, h, w] = <[usize; 5]>::try_from(input_shape).map_err(|_| anyhow::anyhow!("input shape {input_shape:?}"))?;
    if b != 1 {
        bail!("the ONNX export is for batch 1 (it holds one sample's calibration and poses), got {b}");
    }
    if [h, w] != net.lss.input_size || n3 % FRAMES != 0 {
        bail!("images are {n3} × {h}×{w}; the config expects {FRAMES} frames × N cameras of {:?}", net.lss.input_size);
    }
    let n = n3 / FRAMES;
    let poses = FramePoses::of(geometry)?;
    let mut g = Graph::default();
    let input = V { name: g.fresh(INPUT), shape: input_shape.to_vec() };
    // Camera-major (n, f) to frame-major (f, n).
    let x = g.reshape(&input, &[n, FRAMES, c, h, w]);
    let x = g.transpose(&x, &[1, 0, 2, 3, 4]);
    let x = g.reshape(&x, &[FRAMES * n, c, h, w]);
    // Frames 0 and 1 through the whole image encoder at once (eval-mode layers are per
    // image); frame 2 only to its stage-0 stereo feature.
    let recent = g.slice(&x, 0, 0, 2 * n);
    let oldest = g.slice(&x, 0, 2 * n, 3 * n);
    let feats = emit::img_backbone(&net.img_backbone, &mut g, &recent)?;
    if feats.len() < 2 {
        bail!("the 4D image backbone gives {} outputs; it needs the stereo stage and the neck's", feats.len());
    }
    let neck = emit::img_neck(&net.img_neck, &mut g, &feats[1..])?;
    let stereo_recent = feats[0].clone();
    let stereo_oldest = emit::img_backbone_stages(&net.img_backbone, &mut g, &oldest, &[0])?.remove(0);
    let (d, ctx) = (net.lss.depth_channels(), net.lss.out_channels);
    let depths = net.lss.depth_values();
    let (sh, sw) = (stereo_recent.dim(2), stereo_recent.dim(3));
    let mut pre = [None, None];
    let mut points = 0;
    for f in [1usize, 0] {
        let frame = &geometry.frames[f];
        let curr = g.slice(&stereo_recent, 0, f * n, (f + 1) * n);
        let prev = if f == 1 { stereo_oldest.clone() } else { g.slice(&stereo_recent, 0, n, 2 * n) };
        let plan = net.stereo_plan(frame, &poses.curr2adjsensor[f], &depths, sh, sw)?;
        let cv = cost_volume(&mut g, &format!("frame{f}/cost_volume"), &plan, &prev, &curr, net.stereo_bias, chunk_values)?;
        let mlp = camera_vectors(frame, &poses.sensor2keyegos[0]);
        let mlp = g.constant(&format!("frame{f}/mlp_input"), &[n, MLP_INPUT], &mlp);
        let frame_neck = g.slice(&neck, 0, f * n, (f + 1) * n);
        let out = depth_net(&net.img_view_transformer.depth_net, &mut g, "img_view_transformer.depth_net", &frame_neck, &mlp, &cv)?;
        let lifted = net.lss.lift_with_key(frame, &poses.keys)?;
        points += lifted.point_index.len();
        let bev = splat(&mut g, &format!("frame{f}/img_view_transformer"), &out, d, ctx, net.lss.grid.size(), &lifted);
        pre[f] = Some(emit::bev_backbone_at(&net.pre_process_net, &mut g, "pre_process_net", &bev)?.remove(0));
    }
    let [Some(pre0), Some(pre1)] = [pre[0].take(), pre[1].take()] else { bail!("both frames ran") };
    let bev = g.concat(&[pre1, pre0], 1);
    let logits = emit::bev_encoder_and_head(&net.img_bev_encoder_backbone, &net.img_bev_encoder_neck, &net.occ_head, &mut g, &bev)?;
    Ok((g, input, logits, points))
}

/// Warped feature values a cost-volume chunk may hold (16 M, 64 MB in f32).
const CHUNK_VALUES: usize = 1 << 24;

/// `stereo::cost_volume` for one frame of batch 1: `prev`, `curr` `(N, C, h, w)`; returns
/// `(N, D, h, w)`, the softmax over the depth bins of −(grouped L1 + bias·invalid).
fn cost_volume(g: &mut Graph, p: &str, plan: &StereoPlan, prev: &V, curr: &V, bias: f32, chunk_values: usize) -> Result<V> {
    let (n, c, h, w) = (prev.dim(0), prev.dim(1), prev.dim(2), prev.dim(3));
    let (d, plane) = (plan.depth, h * w);
    if plan.cameras != n || plan.h != h || plan.w != w || plan.taps.len() != n * d * plane {
        bail!("{p}: a plan for {} cameras × {} × {}×{} against features {:?}", plan.cameras, plan.depth, plan.h, plan.w, prev.shape);
    }
    if c % GROUP != 0 || c == 0 {
        bail!("{p}: {c} stereo channels are not groups of {GROUP}");
    }
    // Every camera's pixels as rows `(N·h·w, C)`; tap t of sample s reads row cam·plane + pixel.
    let rows = g.transpose(prev, &[0, 2, 3, 1]);
    let rows = g.reshape(&rows, &[n * plane, c]);
    let current = g.transpose(curr, &[0, 2, 3, 1]);
    let current = g.reshape(&current, &[n, 1, plane, c / GROUP, GROUP]);
    let test_channel = GROUP * (c / GROUP - 1);
    // The warped features of a chunk of depth bins at a time, so that a runtime never holds
    // more than ~`chunk_values` of them (at full size one bin is 6 × 64 × 176 rows of 256
    // channels, 69 MB; all 88 at once would be 6 GB per tap).
    let per_bin = n * plane * c;
    let bins = (chunk_values / per_bin).clamp(1, d);
    let (mut l1_parts, mut invalid_parts) = (Vec::new(), Vec::new());
    for d0 in (0..d).step_by(bins) {
        let dc = bins.min(d - d0);
        let q = format!("{p}/bins{d0}_{}", d0 + dc);
        let samples = n * dc * plane;
        let mut warped: Option<V> = None;
        for t in 0..4 {
            let mut index = Vec::with_capacity(samples);
            let mut weight = Vec::with_capacity(samples);
            for cam in 0..n {
                let taps = &plan.taps[cam * d * plane + d0 * plane..cam * d * plane + (d0 + dc) * plane];
                for tap in taps {
                    let (pixel, wt) = tap[t];
                    index.push((cam * plane + pixel as usize) as i64);
                    weight.push(wt);
                }
            }
            let index = g.ints(&format!("{q}/tap{t}_index"), &index);
            let weight = g.constant(&format!("{q}/tap{t}_weight"), &[samples, 1], &weight);
            let picked = g.gather_rows(&rows, &index);
            let term = g.mul(&picked, &weight);
            // ((t0 + t1) + t2) + t3, the reference's fold from 0.
            warped = Some(match warped {
                Some(acc) => g.add(&acc, &term),
                None => term,
            });
        }
        let warped = warped.expect("four taps");
        // Invalid where the warped test channel (the last group's first) is exactly zero.
        let test = g.slice(&warped, 1, test_channel, test_channel + 1);
        let invalid = g.is_zero(&test);
        invalid_parts.push(g.reshape(&invalid, &[n, dc, plane]));
        // L1 over each group of 4 channels, then over the groups.
        let warped = g.reshape(&warped, &[n, dc, plane, c / GROUP, GROUP]);
        let diff = g.binary("Sub", &warped, &current);
        let diff = g.abs(&diff);
        let groups = g.reduce_sum(&diff, 4);
        l1_parts.push(g.reduce_sum(&groups, 3));
    }
    let (l1, invalid) = if l1_parts.len() == 1 {
        (l1_parts.remove(0), invalid_parts.remove(0))
    } else {
        (g.concat(&l1_parts, 1), g.concat(&invalid_parts, 1))
    };
    let penalty = g.scale(&invalid, bias);
    let cost = g.add(&l1, &penalty);
    let z = g.scale(&cost, -1.0);
    let cv = g.softmax(&z, 1);
    Ok(g.reshape(&cv, &[n, d, h, w]))
}

fn mlp(m: &Mlp, g: &mut Graph, p: &str, x: &V) -> V {
    let h = linear(&m.fc1, g, &key(p, "fc1"), x);
    let h = g.relu(&h);
    linear(&m.fc2, g, &key(p, "fc2"), &h)
}

fn se(s: &SeLayer, g: &mut Graph, p: &str, x: &V, z: &V) -> Result<V> {
    let r = s.conv_reduce.emit(g, &key(p, "conv_reduce"), z)?;
    let r = g.relu(&r);
    let e = s.conv_expand.emit(g, &key(p, "conv_expand"), &r)?;
    let gate = g.sigmoid(&e);
    Ok(g.mul(x, &gate))
}

fn aspp(a: &Aspp, g: &mut Graph, p: &str, x: &V) -> Result<V> {
    let mut branches = Vec::new();
    for (name, br) in [("aspp1", &a.aspp1), ("aspp2", &a.aspp2), ("aspp3", &a.aspp3), ("aspp4", &a.aspp4)] {
        let y = br.atrous_conv.emit(g, &format!("{p}.{name}.atrous_conv"), x)?;
        let y = br.bn.emit(g, &format!("{p}.{name}.bn"), &y)?;
        branches.push(g.relu(&y));
    }
    let mut pooled = x.clone();
    for (i, layer) in a.global_avg_pool.iter().enumerate() {
        let lp = format!("{p}.global_avg_pool.{i}");
        pooled = match layer {
            PoolLayer::Step(s) if s.kind == StepKind::GlobalAvgPool => g.global_avg_pool(&pooled),
            PoolLayer::Step(_) => g.relu(&pooled),
            PoolLayer::Conv(c) => c.emit(g, &lp, &pooled)?,
            PoolLayer::Norm(bn) => bn.emit(g, &lp, &pooled)?,
        };
    }
    // `conv1(cat[x1..x4, broadcast(pooled)])` as `conv1_a(cat[x1..x4]) + conv1_b(pooled)`
    // with conv1's weight split along its inputs (a 1×1 conv, no bias): the broadcast of the
    // 1 × 1 pooled map (the align-corners resize) becomes the Add's. Same sums, another
    // order; and tract's optimiser fails on a broadcast (`Expand`, `Tile`) feeding a
    // `Concat` then a `Conv`.
    let cat = g.concat(&branches, 1);
    let weight = a.conv1.weight.val();
    let [co, ci, kh, kw] = weight.dims();
    let mid = pooled.dim(1);
    let w = weight.into_data().convert::<f32>().try_into_vec::<f32>().map_err(|e| anyhow::anyhow!("{p}.conv1.weight: {e:?}"))?;
    anyhow::ensure!(
        kh == 1 && kw == 1 && ci == cat.dim(1) + mid,
        "{p}.conv1: weight {co}×{ci}×{kh}×{kw} for {} + {mid} inputs",
        cat.dim(1)
    );
    let split = |from: usize, to: usize| -> Vec<f32> { (0..co).flat_map(|o| w[o * ci + from..o * ci + to].to_vec()).collect() };
    let wa = g.constant(&format!("{p}.conv1.weight/branches"), &[co, ci - mid, 1, 1], &split(0, ci - mid));
    let wb = g.constant(&format!("{p}.conv1.weight/image_pool"), &[co, mid, 1, 1], &split(ci - mid, ci));
    let ya = g.conv(&format!("{p}.conv1"), &cat, &wa, None, 1, 0, 1, 1);
    let yb = g.conv(&format!("{p}.conv1/image_pool"), &pooled, &wb, None, 1, 0, 1, 1);
    let y = g.add(&ya, &yb);
    let y = a.bn1.emit(g, &key(p, "bn1"), &y)?;
    Ok(g.relu(&y))
}

/// `DepthNet::forward` in eval mode: `x` the frame's neck `(N, C, fH, fW)`, `mlp_input`
/// `(N, 27)`, `cv` the cost volume; returns `cat[depth logits, context]`.
fn depth_net(dn: &DepthNet, g: &mut Graph, p: &str, x: &V, mlp_input: &V, cv: &V) -> Result<V> {
    let n = mlp_input.dim(0);
    let m = g.reshape(mlp_input, &[n, MLP_INPUT, 1, 1]);
    let m = dn.bn.emit(g, &key(p, "bn"), &m)?;
    let m = g.reshape(&m, &[n, MLP_INPUT]);
    let reduce = conv_or_norm(&dn.reduce_conv, g, &key(p, "reduce_conv"), x)?;
    // A ReLU follows `reduce_conv`'s closing BN (`DepthNet::forward`).
    let reduce = if matches!(dn.reduce_conv.last(), Some(ConvOrNorm::Norm(_))) { g.relu(&reduce) } else { reduce };
    let gate = |g: &mut Graph, which: &Mlp, name: &str| {
        let z = mlp(which, g, &key(p, name), &m);
        let c = z.dim(1);
        g.reshape(&z, &[n, c, 1, 1])
    };
    let context_gate = gate(g, &dn.context_mlp, "context_mlp");
    let context_se = se(&dn.context_se, g, &key(p, "context_se"), &reduce, &context_gate)?;
    let context = dn.context_conv.emit(g, &key(p, "context_conv"), &context_se)?;
    let depth_gate = gate(g, &dn.depth_mlp, "depth_mlp");
    let depth_se = se(&dn.depth_se, g, &key(p, "depth_se"), &reduce, &depth_gate)?;
    let cv = conv_or_norm(&dn.cost_volumn_net, g, &key(p, "cost_volumn_net"), cv)?;
    let mut h = g.concat(&[depth_se, cv], 1);
    for (i, layer) in dn.depth_conv.iter().enumerate() {
        let lp = format!("{p}.depth_conv.{i}");
        h = match layer {
            DepthConvLayer::Block(b) => b.emit(g, &lp, &h)?,
            DepthConvLayer::Aspp(a) => aspp(a, g, &lp, &h)?,
            DepthConvLayer::Conv(c) => c.emit(g, &lp, &h)?,
        };
    }
    Ok(g.concat(&[h, context], 1))
}
