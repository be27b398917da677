//! `bdc-occ export --onnx`: a whole network, single-frame or 4D-stereo (`stereo`), as one standard ONNX graph (opset 17,
//! the default domain only), so that ONNX Runtime, OpenVINO, TensorRT or any NPU toolchain
//! runs it without our engine.
//!
//! - Input `images` `(1, N, 3, H, W)`: the six normalised camera images, exactly the tensor
//!   `eval` feeds the training graph (`--check` writes one). Output `logits`
//!   `(1, Dx, Dy, Dz, classes)`.
//! - The view transform (`bev_pool`, a custom CUDA op in the authors' code that no runtime
//!   has) depends on the calibration only, so it is lowered for one sample's calibration to
//!   standard operators: the kept frustum points' depth and pixel indices as constant
//!   `Gather`s, and the sums over their BEV cells as a tree of constant `Gather`s and `ReduceSum`s
//!   (`cell_sums`: no `ScatterND`, whose reduction races in ONNX Runtime and is missing
//!   in TensorRT). The model's metadata says which sample's calibration it holds.
//! - Binary layers are written as their float simulation (`Sign`, a convolution with sign(W)
//!   weights and zero padding after the sign, then × α; `emit`), and the metadata lists every
//!   binary convolution.
//! - The walk is over the training graph's module tree (bdc-nn), not the engine's lowered
//!   structs, so the export computes what `eval` computes.
pub mod emit;
pub mod graph;
pub mod proto;
pub mod stereo;

use crate::eval::{load_net, ModelSource};
use crate::inputs::test_stream;
use anyhow::{bail, Context, Result};
use bdc_nn::net::{BevDetOcc, CameraGeometry, OccNet};
use graph::{Graph, V};
use proto as pb;
use std::path::{Path, PathBuf};

/// The opset every node is written for.
pub const OPSET: i64 = 17;
/// ONNX IR version 8 goes with opset 17 (onnx/docs/Versioning.md).
pub const IR_VERSION: i64 = 8;
pub const INPUT: &str = "images";
pub const OUTPUT: &str = "logits";

/// What `--check` writes beside the model.
pub const CHECK_INPUT: &str = "input.npy";
pub const CHECK_LOGITS: &str = "logits.npy";

/// The files `--check` writes: the input, then the training graph's outputs (the logits, or a
/// detector's six maps).
pub fn check_files(detector: bool) -> Vec<String> {
    let mut v = vec![CHECK_INPUT.to_string()];
    if detector {
        v.extend(emit::DET_OUTPUTS.iter().map(|n| format!("{n}.npy")));
    } else {
        v.push(CHECK_LOGITS.to_string());
    }
    v
}

pub struct OnnxOptions {
    pub data: PathBuf,
    pub split: String,
    /// The sample whose calibration the model holds (`None`: the split's first).
    pub sample: Option<String>,
    pub out: PathBuf,
    /// Write the sample's input and the training graph's logits as `.npy` here.
    pub check: Option<PathBuf>,
}

#[derive(Debug)]
pub struct OnnxReport {
    pub bytes: u64,
    pub nodes: usize,
    pub binary_convs: usize,
    pub sample: String,
    /// Frustum points that land in the grid (the scatter's rows).
    pub points: usize,
    pub input_shape: Vec<usize>,
    pub output_shape: Vec<usize>,
    /// The 4D-stereo network (its graph holds the frames' poses too).
    pub stereo: bool,
}

/// The `(1, N, 3, H, W)` images and the calibration of one sample of `split`.
pub struct ExportSample {
    pub token: String,
    pub images: Vec<f32>,
    pub input_shape: Vec<usize>,
    pub geometry: CameraGeometry,
}

/// `sample`, or the split's first one, prepared as `eval` prepares it.
pub fn find_sample(cfg: &bdc_nn::net::NetConfig, data: &Path, split: &str, sample: Option<&str>) -> Result<ExportSample> {
    let mut seen = 0;
    for s in test_stream(cfg, data, split, Some(false))? {
        let s = s?;
        seen += 1;
        if sample.is_none_or(|t| t == s.token) {
            let (h, w) = s.input_size;
            let n = s.imgs.len() / (3 * (h * w) as usize);
            let geometry = crate::inputs::batch_geometry(std::slice::from_ref(&s));
            return Ok(ExportSample {
                token: s.token.clone(),
                images: s.imgs,
                input_shape: vec![1, n, 3, h as usize, w as usize],
                geometry,
            });
        }
    }
    bail!("--sample {}: not among the {seen} samples of the {split} split of {}", sample.unwrap_or("?"), data.display())
}

/// The part every single-frame graph shares: the input, the image backbone and neck, and the
/// view transform for one calibration; `(graph, input, BEV, frustum points in the grid)`.
fn image_to_bev(
    backbone: &bdc_nn::net::resnet::ImgBackbone,
    neck: &bdc_nn::net::bevdet_occ::ImgNeck,
    vt: &bdc_nn::net::lss::LssViewTransformer,
    lss: &bdc_nn::net::lss::LssConfig,
    input_shape: &[usize],
    geometry: &CameraGeometry,
) -> Result<(Graph, V, V, usize)> {
    let [b, n, c, h, w] = <[usize; 5]>::try_from(input_shape).map_err(|_| anyhow::anyhow!("input shape {input_shape:?}"))?;
    if b != 1 {
        bail!("the ONNX export is for batch 1 (its view transform holds one sample's calibration), got {b}");
    }
    if [h, w] != lss.input_size {
        bail!("images are {h}×{w}, the config expects {:?}", lss.input_size);
    }
    let lifted = lss.lift(geometry)?;
    let mut g = Graph::default();
    let input = V { name: g.fresh(INPUT), shape: input_shape.to_vec() };
    let x = g.reshape(&input, &[n, c, h, w]);
    let feats = emit::img_backbone(backbone, &mut g, &x)?;
    let neck = emit::img_neck(neck, &mut g, &feats)?;
    let bev = view_transform(vt, &mut g, &neck, &lifted)?;
    Ok((g, input, bev, lifted.point_index.len()))
}

/// The single-frame network as a graph for one calibration.
pub fn build_graph(net: &BevDetOcc, input_shape: &[usize], geometry: &CameraGeometry) -> Result<(Graph, V, V, usize)> {
    let (mut g, input, bev, points) =
        image_to_bev(&net.img_backbone, &net.img_neck, &net.img_view_transformer, &net.lss, input_shape, geometry)?;
    let logits = emit::bev_encoder_and_head(&net.img_bev_encoder_backbone, &net.img_bev_encoder_neck, &net.occ_head, &mut g, &bev)?;
    Ok((g, input, logits, points))
}

/// BEVDet-Occ as a graph for one calibration: the image parts and the view transform as the
/// single-frame network writes them, the BEV feature unfolded into voxels `(1, C, Dz, Dy, Dx)`,
/// then the 3D encoder and head ([`emit::voxel_encoder_and_head`]).
pub fn build_voxel_graph(net: &bdc_nn::net::BevDetOcc3D, input_shape: &[usize], geometry: &CameraGeometry) -> Result<(Graph, V, V, usize)> {
    let (mut g, input, bev, points) =
        image_to_bev(&net.img_backbone, &net.img_neck, &net.img_view_transformer, &net.lss, input_shape, geometry)?;
    let [dx, dy, dz] = net.img_view_transformer.grid_size;
    let c = net.img_view_transformer.out_channels;
    let v = g.reshape(&bev, &[1, dz, c, dy, dx]);
    let voxels = g.transpose(&v, &[0, 2, 1, 3, 4]);
    let logits = emit::voxel_encoder_and_head(net, &mut g, &voxels)?;
    Ok((g, input, logits, points))
}

/// The BEVDet detector as a graph for one calibration: the image encoder, the view transform
/// and the BEV encoder as the occupancy networks write them, then the detection head's six
/// maps ([`emit::DET_OUTPUTS`]); the boxes are decoded outside (`bdc_data::detection::decode`).
pub fn build_det_graph(net: &bdc_nn::net::BevDet, input_shape: &[usize], geometry: &CameraGeometry) -> Result<(Graph, V, Vec<V>, usize)> {
    let (mut g, input, bev, points) =
        image_to_bev(&net.img_backbone, &net.img_neck, &net.img_view_transformer, &net.lss, input_shape, geometry)?;
    let stages = emit::bev_backbone(&net.img_bev_encoder_backbone, &mut g, &bev)?;
    let (first, deepest) = match (stages.first(), stages.last()) {
        (Some(f), Some(d)) => (f.clone(), d.clone()),
        _ => bail!("the BEV backbone has no stages"),
    };
    let bev_neck = emit::bev_neck(&net.img_bev_encoder_neck, &mut g, &first, &deepest)?;
    let maps = emit::center_head(&net.pts_bbox_head, &mut g, &bev_neck)?;
    Ok((g, input, maps, points))
}

/// `LssViewTransformer::forward` + `lss::pool` for a fixed calibration: the depth net, the
/// depth softmax, and the lift-splat as constant gathers and a constant sum per cell (`cell_sums`).
fn view_transform(vt: &bdc_nn::net::lss::LssViewTransformer, g: &mut Graph, feat: &V, lifted: &bdc_nn::net::lss::Lifted) -> Result<V> {
    use emit::Emit;
    let x = vt.depth_net.emit(g, "img_view_transformer.depth_net", feat)?;
    Ok(splat(g, "img_view_transformer", &x, vt.depth_bins, vt.out_channels, vt.grid_size, lifted))
}

/// `lss::pool` of one sample for a fixed calibration: `x` the depth net's output
/// `(N, D + C, fH, fW)` (depth logits, then context); returns the BEV `(1, Dz·C, Dy, Dx)`.
pub(crate) fn splat(g: &mut Graph, p: &str, x: &V, d: usize, c: usize, grid_size: [usize; 3], lifted: &bdc_nn::net::lss::Lifted) -> V {
    let (bn, fh, fw) = (x.dim(0), x.dim(2), x.dim(3));
    let logits = g.channels(x, 0, d);
    let depth = g.softmax(&logits, 1);
    let context = g.channels(x, d, d + c);
    let context = g.transpose(&context, &[0, 2, 3, 1]);
    let context_rows = g.reshape(&context, &[bn * fh * fw, c]);
    let depth_flat = g.reshape(&depth, &[bn * d * fh * fw]);
    let [dx, dy, dz] = grid_size;
    let cells = dz * dy * dx;
    let k = lifted.point_index.len();
    let rows = if k == 0 {
        g.zeros(&format!("{p}/bev_rows"), &[cells, c])
    } else {
        let point = g.ints(&format!("{p}/point_index"), &lifted.point_index);
        let pixel = g.ints(&format!("{p}/pixel_index"), &lifted.pixel_index);
        let weight = g.gather_rows(&depth_flat, &point);
        let weight = g.reshape(&weight, &[k, 1]);
        let picked = g.gather_rows(&context_rows, &pixel);
        let values = g.mul(&picked, &weight);
        cell_sums(g, p, &values, &lifted.cell_index, cells)
    };
    let bev = g.reshape(&rows, &[1, dz, dy, dx, c]);
    let bev = g.transpose(&bev, &[0, 1, 4, 2, 3]);
    g.reshape(&bev, &[1, dz * c, dy, dx])
}

/// Each BEV cell's sum of its points' rows (`values`, one row per kept frustum point;
/// `cell_index` its cell), written with Gather, Concat, Reshape and ReduceSum only: no
/// `ScatterND`. ONNX Runtime's CPU `ScatterND` with `reduction = "add"` races on repeated
/// indices when it runs on more than one thread (microsoft/onnxruntime#18048): two runs of the
/// same session on the same input differed by 2–15 % of a map's largest value on the demo
/// detector, where every cell holds several points; and TensorRT's scatter has no reduction.
///
/// A sum tree of fan-in [`CELL_SUM_FAN_IN`]: each level gathers every cell's items (its points,
/// then the previous level's partial sums) in groups of the fan-in, a zero row padding the last
/// group, and sums each group (`ReduceSum`); a cell of `n` points is done after
/// `⌈log_fan_in n⌉` levels (three for the densest cell of a full-size BEV grid). The values
/// differ from the training graph's sequential scatter by the summation order only (runtime
/// rounding, ~1e-7 relative). One Gather finally puts the sums, or a zero row for an empty
/// cell, in cell order.
fn cell_sums(g: &mut Graph, p: &str, values: &V, cell_index: &[i64], cells: usize) -> V {
    let c = values.dim(1);
    // Each used cell's items: rows of the level's input (first, its points in their order).
    let mut items: Vec<Vec<i64>> = vec![Vec::new(); cells];
    for (k, &cell) in cell_index.iter().enumerate() {
        items[cell as usize].push(k as i64);
    }
    let used: Vec<usize> = (0..cells).filter(|&cell| !items[cell].is_empty()).collect();
    let mut items: Vec<Vec<i64>> = used.iter().map(|&cell| std::mem::take(&mut items[cell])).collect();
    let mut rows = values.clone();
    let mut level = 0;
    loop {
        // The level's input with a zero row after it, for the padding of the last groups.
        let pad = rows.dim(0) as i64;
        let zero = g.zeros(&format!("{p}/bev_sum{level}_pad"), &[1, c]);
        let padded = g.concat(&[rows, zero], 0);
        let mut index = Vec::new();
        for list in items.iter_mut() {
            let start = (index.len() / CELL_SUM_FAN_IN) as i64;
            let groups = list.len().div_ceil(CELL_SUM_FAN_IN);
            for group in list.chunks(CELL_SUM_FAN_IN) {
                index.extend_from_slice(group);
                index.extend(std::iter::repeat_n(pad, CELL_SUM_FAN_IN - group.len()));
            }
            *list = (start..start + groups as i64).collect();
        }
        let groups = index.len() / CELL_SUM_FAN_IN;
        let index = g.ints(&format!("{p}/bev_sum{level}_items"), &index);
        let picked = g.gather_rows(&padded, &index);
        let picked = g.reshape(&picked, &[groups, CELL_SUM_FAN_IN, c]);
        rows = g.reduce_sum(&picked, 1);
        level += 1;
        if items.iter().all(|l| l.len() == 1) {
            break;
        }
    }
    // `rows` now holds one sum per used cell, in `used` order; then the zero row.
    let zero = g.zeros(&format!("{p}/bev_empty"), &[1, c]);
    let all = g.concat(&[rows, zero], 0);
    let mut row_of_cell = vec![used.len() as i64; cells];
    for (r, &cell) in used.iter().enumerate() {
        row_of_cell[cell] = r as i64;
    }
    let index = g.ints(&format!("{p}/bev_cell_rows"), &row_of_cell);
    g.gather_rows(&all, &index)
}

/// Items summed per group of [`cell_sums`]' tree: eight keeps the padding small (a cell of one
/// point gathers seven zero rows beside it) and the tree shallow.
const CELL_SUM_FAN_IN: usize = 8;

fn entry(key: &str, value: String) -> pb::StringStringEntryProto {
    pb::StringStringEntryProto { key: key.to_string(), value }
}

/// The model file: the graph, its input and output, and the metadata.
pub fn model_proto(g: Graph, input: &V, logits: &V, metadata: Vec<(&str, String)>) -> pb::ModelProto {
    model_proto_outputs(g, input, std::slice::from_ref(logits), metadata)
}

/// [`model_proto`] with several outputs (the detector's six maps).
pub fn model_proto_outputs(g: Graph, input: &V, outputs: &[V], metadata: Vec<(&str, String)>) -> pb::ModelProto {
    let graph = pb::GraphProto {
        name: "bdc_occ".into(),
        node: g.nodes,
        initializer: g.initializers,
        input: vec![graph::value_info(&input.name, &input.shape)],
        output: outputs.iter().map(|o| graph::value_info(&o.name, &o.shape)).collect(),
    };
    pb::ModelProto {
        ir_version: IR_VERSION,
        opset_import: vec![pb::OperatorSetIdProto { domain: String::new(), version: OPSET }],
        producer_name: "bdc-occ".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        graph: Some(graph),
        metadata_props: metadata.into_iter().map(|(k, v)| entry(k, v)).collect(),
    }
}

/// Either network as a graph for `sample` (the 4D one for its calibration and its frames'
/// poses, `stereo`).
pub fn build_any_graph(net: &OccNet, sample: &ExportSample) -> Result<(Graph, V, V, usize)> {
    match net {
        OccNet::Single(n) => build_graph(n, &sample.input_shape, &sample.geometry),
        OccNet::Voxel(n) => build_voxel_graph(n, &sample.input_shape, &sample.geometry),
        OccNet::Stereo(n) => {
            let cameras = sample.input_shape[1] / bdc_nn::net::bev_stereo4d::FRAMES;
            let geometry = bdc_nn::net::StereoGeometry::from_frame_major(&sample.geometry, cameras)?;
            stereo::build_stereo_graph(n, &sample.input_shape, &geometry)
        }
    }
}

/// The network `net` (loaded from `src`, whose config text the metadata keeps) as ONNX bytes
/// for `sample`'s calibration (and, for the 4D network, its frames' poses), and the report's
/// counts (without `bytes`).
pub fn export_bytes(
    src: &ModelSource,
    cfg: &bdc_nn::net::NetConfig,
    net: &OccNet,
    sample: &ExportSample,
    split: &str,
) -> Result<(Vec<u8>, OnnxReport)> {
    let (g, input, logits, points) = build_any_graph(net, sample)?;
    let binary = serde_json::to_string(&g.binary_convs)?;
    let binary_convs = g.binary_convs.len();
    let nodes = g.nodes.len();
    let calibration = serde_json::json!({
        "sample": sample.token,
        "split": split,
        "frustum_points_in_grid": points,
        "sensor2ego": sample.geometry.sensor2egos[0],
        "intrinsics": sample.geometry.intrins[0],
        "post_rot": sample.geometry.post_rots[0],
        "post_tran": sample.geometry.post_trans[0],
        "bda": sample.geometry.bda[0],
        "ego2global": sample.geometry.ego2globals[0],
    });
    let holds = if matches!(net, OccNet::Stereo(_)) {
        "the view transforms and the stereo cost volumes hold the calibration and the three frames' poses"
    } else {
        "the view transform holds the calibration"
    };
    let config_text = std::fs::read_to_string(&src.config).with_context(|| format!("cannot read {}", src.config.display()))?;
    let metadata = vec![
        ("bdc_occ.config", config_text),
        ("bdc_occ.checkpoint", src.checkpoint.display().to_string()),
        (
            "bdc_occ.calibration",
            format!(
                "{holds} of sample {} ({split}); other rigs, image augmentations or poses need a new export: {calibration}",
                sample.token
            ),
        ),
        ("bdc_occ.binary_convolutions", binary),
        (
            "bdc_occ.binary_convolutions_note",
            "each listed Conv has weights sign(W) in {-1, 0, +1} and is followed by a Mul by its per-output-channel \
             alpha; where input_sign is true its input is a Sign output, so a runtime may pack both to bits and \
             compute it with XNOR/popcount (elsewhere it is a binary-weight conv of a float input)"
                .to_string(),
        ),
        (
            "bdc_occ.input",
            if matches!(net, OccNet::Stereo(_)) {
                format!(
                    "{INPUT} {:?}: the normalised camera images (mmcv BGR mean/std) of the key, previous and stereo-reference \
                     frames, camera-major (camera n, frame f at n·3 + f), as `eval` feeds them",
                    input.shape
                )
            } else {
                format!("{INPUT} {:?}: the normalised camera images (mmcv BGR mean/std), as `eval` feeds them", input.shape)
            },
        ),
        ("bdc_occ.output", format!("{OUTPUT} {:?}: (1, Dx, Dy, Dz, classes) logits, class 17 = free", logits.shape)),
        ("bdc_occ.model", cfg.name.clone()),
    ];
    let (input_shape, output_shape) = (input.shape.clone(), logits.shape.clone());
    let model = model_proto(g, &input, &logits, metadata);
    let bytes = prost::Message::encode_to_vec(&model);
    Ok((
        bytes,
        OnnxReport {
            bytes: 0,
            nodes,
            binary_convs,
            sample: sample.token.clone(),
            points,
            input_shape,
            output_shape,
            stereo: matches!(net, OccNet::Stereo(_)),
        },
    ))
}

/// The training graph's logits for one sample (what `--check` writes and the tests compare).
pub fn reference_logits(net: &OccNet, sample: &ExportSample) -> Result<Vec<f32>> {
    use bdc_nn::burn::tensor::{Device, Tensor, TensorData};
    let x = Tensor::<5>::from_data(TensorData::new(sample.images.clone(), sample.input_shape.clone()), &Device::flex());
    let logits = net.forward(x, &sample.geometry)?.logits;
    logits.into_data().convert::<f32>().try_into_vec::<f32>().map_err(|e| anyhow::anyhow!("{e:?}"))
}

fn write_npy(path: &Path, shape: &[usize], values: &[f32]) -> Result<()> {
    use npyz::WriterBuilder;
    let mut bytes = Vec::new();
    {
        let shape: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
        let mut w = npyz::WriteOptions::new().default_dtype().shape(&shape).writer(&mut bytes).begin_nd()?;
        w.extend(values.iter().copied())?;
        w.finish()?;
    }
    crate::run_dir::replace_file(path, &bytes)
}

/// `export --onnx`: writes `o.out` (and with `check`, the sample's input and our logits).
pub fn export(src: &ModelSource, o: &OnnxOptions) -> Result<OnnxReport> {
    if bdc_nn::net::NetConfig::from_file(&src.config)?.model.is_detector() {
        return export_detector(src, o);
    }
    // The weights are read once: the graph and the `--check` logits come from the same net.
    let (cfg, net) = load_net(src)?;
    let sample = find_sample(&cfg, &o.data, &o.split, o.sample.as_deref())?;
    let (bytes, mut report) = export_bytes(src, &cfg, &net, &sample, &o.split)?;
    if let Some(dir) = o.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    crate::run_dir::replace_file(&o.out, &bytes)?;
    report.bytes = bytes.len() as u64;
    if let Some(dir) = &o.check {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        write_npy(&dir.join(CHECK_INPUT), &sample.input_shape, &sample.images)?;
        let logits = reference_logits(&net, &sample)?;
        write_npy(&dir.join(CHECK_LOGITS), &report.output_shape, &logits)?;
    }
    Ok(report)
}

/// `export --onnx` of a detector: the graph of [`build_det_graph`] for one sample's
/// calibration; with `check`, the sample's input and the training graph's six maps
/// (`<name>.npy`).
fn export_detector(src: &ModelSource, o: &OnnxOptions) -> Result<OnnxReport> {
    use bdc_nn::burn::tensor::{Device, Tensor, TensorData};
    let (cfg, net) = crate::detect::load_detector_on(src, &Device::flex())?;
    let sample = find_sample(&cfg, &o.data, &o.split, o.sample.as_deref())?;
    let (g, input, maps, points) = build_det_graph(&net, &sample.input_shape, &sample.geometry)?;
    let (nodes, binary_convs) = (g.nodes.len(), g.binary_convs.len());
    let binary = serde_json::to_string(&g.binary_convs)?;
    let config_text = std::fs::read_to_string(&src.config).with_context(|| format!("cannot read {}", src.config.display()))?;
    let shapes: Vec<String> = maps.iter().map(|m| format!("{} {:?}", m.name, m.shape)).collect();
    let metadata = vec![
        ("bdc_occ.config", config_text),
        ("bdc_occ.checkpoint", src.checkpoint.display().to_string()),
        (
            "bdc_occ.calibration",
            format!(
                "the view transform holds the calibration of sample {} ({}); other rigs or image augmentations need a new export",
                sample.token, o.split
            ),
        ),
        ("bdc_occ.binary_convolutions", binary),
        ("bdc_occ.input", format!("{INPUT} {:?}: the normalised camera images (mmcv BGR mean/std), as `eval` feeds them", input.shape)),
        (
            "bdc_occ.output",
            format!(
                "{}: CenterPoint's raw maps (1, c, Dy, Dx): sub-cell offset, gravity-centre z, log sizes, (sin, cos) of the yaw, \
                 velocity, class logits; decode with CenterPointBBoxCoder and BEVDet's scale-NMS (bdc_data::detection::decode)",
                shapes.join(", ")
            ),
        ),
        ("bdc_occ.model", cfg.name.clone()),
    ];
    let (input_shape, output_shape) = (input.shape.clone(), maps[5].shape.clone());
    let bytes = prost::Message::encode_to_vec(&model_proto_outputs(g, &input, &maps, metadata));
    if let Some(dir) = o.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    crate::run_dir::replace_file(&o.out, &bytes)?;
    if let Some(dir) = &o.check {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        write_npy(&dir.join(CHECK_INPUT), &sample.input_shape, &sample.images)?;
        let x = Tensor::<5>::from_data(TensorData::new(sample.images.clone(), sample.input_shape.clone()), &Device::flex());
        let t = net.forward(x, &sample.geometry)?.tasks.into_iter().next().ok_or_else(|| anyhow::anyhow!("the head has no task"))?;
        for (name, m) in emit::DET_OUTPUTS.iter().zip([t.reg, t.height, t.dim, t.rot, t.vel, t.heatmap]) {
            let shape = m.dims().to_vec();
            let v = m.into_data().convert::<f32>().try_into_vec::<f32>().map_err(|e| anyhow::anyhow!("{e:?}"))?;
            write_npy(&dir.join(format!("{name}.npy")), &shape, &v)?;
        }
    }
    Ok(OnnxReport {
        bytes: bytes.len() as u64,
        nodes,
        binary_convs,
        sample: sample.token.clone(),
        points,
        input_shape,
        output_shape,
        stereo: false,
    })
}
