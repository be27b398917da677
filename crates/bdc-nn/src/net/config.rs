//! Network configuration: the mmdet-style `model` dict of the authors' configs (the same field
//! names and `type` class names), read from our `configs/*.toml` or from a fixture's JSON.
//!
//! Reading is strict: an unknown field is an error that suggests the closest valid name, a
//! `type` must be one of the authors' class names exactly (never a substring), the mmdet
//! bookkeeping fields the authors' configs carry (`num_stages`, `style`, `sid`, …) are accepted
//! only with the values this implementation follows, and every number is validated
//! ([`ModelConfig::validate`]) before anything is allocated.
use super::det_config::{CenterHeadCfg, DetTestCfg, DetTrainCfg};
use super::family::{BinaryRecipe, Family};
use super::lss::{GridConfig, LssConfig};
use crate::error::{NnError, Result};
use crate::units::{BdcVariant, KernelPlan};
use serde::{Deserialize, Serialize};

fn default_base() -> usize {
    64
}
fn default_out_indices() -> Vec<usize> {
    vec![2, 3]
}
fn default_depth() -> usize {
    50
}
fn default_two() -> Vec<usize> {
    vec![2, 2, 2]
}
fn default_downsample() -> usize {
    16
}
fn default_classes() -> usize {
    18
}
fn default_dz() -> usize {
    16
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImgBackboneCfg {
    #[serde(rename = "type", default = "resnet")]
    pub kind: String,
    #[serde(default = "default_depth")]
    pub depth: usize,
    #[serde(default = "default_base")]
    pub base_channels: usize,
    #[serde(default = "default_out_indices")]
    pub out_indices: Vec<usize>,
    #[serde(default)]
    pub with_bn: bool,
    /// mmdet's `ResNet` bookkeeping: only the values of the authors' configs are accepted.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub num_stages: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub strides: Option<Vec<usize>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub style: Option<String>,
    /// Gradient checkpointing: memory only, any value.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub with_cp: Option<bool>,
    /// mmdet training bookkeeping of the 4D configs: no frozen stages (−1), trainable BN
    /// (`{type = "BN", requires_grad = true}`), BN not frozen in training.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frozen_stages: Option<i64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub norm_cfg: Option<NormCfg>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub norm_eval: Option<bool>,
}

/// mmcv's `norm_cfg`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NormCfg {
    #[serde(rename = "type")]
    pub kind: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub requires_grad: Option<bool>,
}

fn resnet() -> String {
    "ResNet".into()
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImgNeckCfg {
    #[serde(rename = "type")]
    pub kind: String,
    pub in_channels: Vec<usize>,
    pub out_channels: usize,
    #[serde(default)]
    pub with_bn: bool,
    /// mmdet's `CustomFPN` bookkeeping (one output, from the first level).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub num_outs: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start_level: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub out_ids: Option<Vec<usize>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub with_cp: Option<bool>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridCfg {
    pub x: [f64; 3],
    pub y: [f64; 3],
    pub z: [f64; 3],
    pub depth: [f64; 3],
}

impl GridCfg {
    /// The engine's grid (the geometry both graphs pool with).
    pub fn grid(&self) -> GridConfig {
        GridConfig { x: self.x, y: self.y, z: self.z, depth: self.depth }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewTransformerCfg {
    #[serde(rename = "type", default = "lss_view_transformer")]
    pub kind: String,
    pub grid_config: GridCfg,
    pub input_size: [usize; 2],
    pub in_channels: usize,
    pub out_channels: usize,
    #[serde(default = "default_downsample")]
    pub downsample: usize,
    /// Spacing-increasing depth bins (4D configs only): must be false here.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sid: Option<bool>,
    /// The single-frame LSS collapses z into one BEV plane: must be true.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub collapse_z: Option<bool>,
    /// The weight of the depth loss (`get_depth_loss`, fixtures-4d README §3): 0.05 in the
    /// authors' 4D configs (unset means 0.05 there). A single-frame config that sets it adds
    /// BEVDepth's lidar depth supervision on its linear bins, which the paper's single-frame
    /// BEVDetOCC does not have (unset: no depth loss); the demo config uses it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss_depth_weight: Option<f64>,
    /// 4D: the stereo depth net.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depthnet_cfg: Option<DepthNetCfg>,
}

/// The 4D view transformer's `depthnet_cfg`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthNetCfg {
    /// Deformable conv after the ASPP: must be false (the authors' 4D configs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub use_dcn: Option<bool>,
    pub aspp_mid_channels: usize,
    /// The stereo cost volume: must be true.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stereo: Option<bool>,
    /// Added to the L1 cost where the warped previous feature is exactly zero (5 in the
    /// authors' configs).
    #[serde(default = "default_stereo_bias")]
    pub bias: f64,
}

fn default_stereo_bias() -> f64 {
    5.0
}

/// The 4D model's `pre_process` net (applied to each frame's BEV before concatenation).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PreProcessCfg {
    #[serde(rename = "type")]
    pub kind: String,
    #[serde(rename = "numC_input")]
    pub num_c_input: usize,
    pub num_layer: Vec<usize>,
    pub num_channels: Vec<usize>,
    pub stride: Vec<usize>,
    /// Which stage outputs are returned: `[0]`, the one stage.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub backbone_output_ids: Option<Vec<usize>>,
    #[serde(default)]
    pub with_bn: bool,
}

/// The head's `loss_occ` (mmdet `CrossEntropyLoss`): only the authors' values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossOccCfg {
    #[serde(rename = "type")]
    pub kind: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub use_sigmoid: Option<bool>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ignore_index: Option<i64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss_weight: Option<f64>,
}

fn lss_view_transformer() -> String {
    "LSSViewTransformer".into()
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BevBackboneCfg {
    #[serde(rename = "type")]
    pub kind: String,
    #[serde(rename = "numC_input")]
    pub num_c_input: usize,
    pub num_channels: Vec<usize>,
    #[serde(default = "default_two")]
    pub num_layer: Vec<usize>,
    #[serde(default = "default_two")]
    pub stride: Vec<usize>,
    #[serde(default)]
    pub with_bn: bool,
    /// `CustomResNet3D` (BEVDet-Occ): which stages it returns, all three (`[0, 1, 2]`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub backbone_output_ids: Option<Vec<usize>>,
    /// Gradient checkpointing (memory only; accepted either way).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub with_cp: Option<bool>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BevNeckCfg {
    #[serde(rename = "type")]
    pub kind: String,
    pub in_channels: usize,
    pub out_channels: usize,
    #[serde(default)]
    pub with_bn: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeadCfg {
    #[serde(rename = "type")]
    pub kind: String,
    pub in_dim: usize,
    pub out_dim: usize,
    #[serde(rename = "Dz", default = "default_dz")]
    pub dz: usize,
    #[serde(default = "default_classes")]
    pub num_classes: usize,
    #[serde(default)]
    pub with_bn: bool,
    /// The camera-masked loss (spec §3.5): must be true.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub use_mask: Option<bool>,
    /// The MLP predicter after the final conv: must be true.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub use_predicter: Option<bool>,
    /// Class-wise loss weights: must be false.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub class_wise: Option<bool>,
    /// FlashOcc's `class_balance` (`BEVOCCHead2D`): weights each voxel's CE by
    /// `1/ln(f_c + 0.001)` of its label's nuScenes frequency and divides by the weights' sum
    /// (`crate::loss::class_balance_weights`). Off in every BDC config (spec §3.5) and in the
    /// demo's, which sets `class_weights` instead.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub class_balance: Option<bool>,
    /// Explicit per-class loss weights (one per class, free last), used like `class_balance`'s
    /// (weighted mean over the visible voxels). Not in any authors' config: the demo lowers
    /// free's weight, which fills ~90 % of the visible voxels and otherwise wins every voxel
    /// the network is unsure of (BENCHMARKS.md, "A demo that sees objects").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub class_weights: Option<Vec<f64>>,
    /// Post-hoc logit adjustment τ (Menon et al., "Long-tail learning via logit adjustment",
    /// ICLR 2021, §4): a loss that weights class c by w_c moves the optimal logits by
    /// +ln w_c, so a network trained with `class_weights` (or `class_balance`) over-predicts
    /// the up-weighted classes. At inference the head's logits get −τ·ln w_c (τ = 1 undoes the
    /// weighting fully, 0 keeps it). Training is unchanged: the offset is folded into the
    /// predicter's last bias when a checkpoint is loaded for inference
    /// ([`crate::net::head::fold_logit_adjustment`]), so `eval`, the engine and exports agree.
    /// Not in any authors' config; the demo uses 0.5 (BENCHMARKS.md, "A demo that sees objects").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub logit_adjustment: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss_occ: Option<LossOccCfg>,
}

impl HeadCfg {
    /// The per-class weights of the occupancy loss: the explicit `class_weights`, else
    /// FlashOcc's `class_balance` weights, else `None` (the plain masked mean).
    pub fn loss_class_weights(&self) -> Option<Vec<f32>> {
        match (&self.class_weights, self.class_balance) {
            (Some(w), _) => Some(w.iter().map(|&v| v as f32).collect()),
            (None, Some(true)) => Some(crate::loss::class_balance_weights(self.num_classes)),
            _ => None,
        }
    }

    /// The per-class offsets −τ·ln w_c that `logit_adjustment` adds to the logits at
    /// inference, `None` when it is off (validation guarantees weights > 0 when it is on).
    pub fn logit_offsets(&self) -> Option<Vec<f32>> {
        let tau = self.logit_adjustment.filter(|&t| t != 0.0)?;
        let w = self.loss_class_weights()?;
        Some(w.iter().map(|&v| (-tau * (v as f64).ln()) as f32).collect())
    }
}

/// BDC unit options for the ablations (paper Tables 3–5); absent means the final BDConv.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BdcOptions {
    /// "V0".."V3".
    #[serde(default)]
    pub variant: Option<String>,
    #[serde(default)]
    pub mul_biconv_n: Option<usize>,
    /// e.g. "3->1".
    #[serde(default)]
    pub kernels: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// The detector class: `BEVDetOCC` (the single-frame model, the default) or
    /// `BEVStereo4DOCC` (the two-frame 4D-stereo model).
    #[serde(rename = "type", default, skip_serializing_if = "Option::is_none")]
    pub kind: Option<String>,
    /// 4D: the previous BEV is not warped into the key frame (must be false), one adjacent
    /// frame (must be 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub align_after_view_transfromation: Option<bool>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub num_adj: Option<usize>,
    pub img_backbone: ImgBackboneCfg,
    pub img_neck: ImgNeckCfg,
    pub img_view_transformer: ViewTransformerCfg,
    pub img_bev_encoder_backbone: BevBackboneCfg,
    pub img_bev_encoder_neck: BevNeckCfg,
    /// 4D only; in the authors' key order it comes after the BEV neck.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pre_process: Option<PreProcessCfg>,
    /// The occupancy models' head; absent in a detector.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub occ_head: Option<HeadCfg>,
    /// The detector's head (`type = "BEVDet"`): CenterPoint's, float or binarized.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pts_bbox_head: Option<CenterHeadCfg>,
    /// The detector's target and decoding settings (CenterPoint's `train_cfg` / `test_cfg`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub train_cfg: Option<DetTrainCfg>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub test_cfg: Option<DetTestCfg>,
    #[serde(default)]
    pub bdc: Option<BdcOptions>,
}

/// A config file: a name, the model, and (for later parts) data and training settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetConfig {
    #[serde(default)]
    pub name: String,
    pub model: ModelConfig,
}

impl NetConfig {
    pub fn from_toml_str(text: &str) -> Result<Self> {
        let cfg: NetConfig = toml::from_str(text).map_err(|e| NnError::Config(format!("config: {}", with_suggestion(&e.to_string()))))?;
        cfg.model.validate()?;
        Ok(cfg)
    }

    pub fn from_file(path: &std::path::Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| NnError::ReadConfig { path: path.display().to_string(), source })?;
        let parsed = match path.extension().and_then(|e| e.to_str()) {
            Some("json") => serde_json::from_str(&text).map_err(|e| e.to_string()),
            _ => toml::from_str(&text).map_err(|e| e.to_string()),
        };
        let mut cfg: NetConfig = parsed.map_err(|e| NnError::Config(format!("{}: {}", path.display(), with_suggestion(&e))))?;
        cfg.model.validate().map_err(|e| match e {
            NnError::Config(m) => NnError::Config(format!("{}: {m}", path.display())),
            other => other,
        })?;
        if cfg.name.is_empty() {
            cfg.name = path.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
        }
        Ok(cfg)
    }

    /// From a whole-network fixture's `args` (`{"variant", "model": {...}}`).
    pub fn from_fixture_args(args: &serde_json::Value) -> Result<Self> {
        let model: ModelConfig = serde_json::from_value(args.get("model").cloned().unwrap_or_default())
            .map_err(|e| NnError::Config(format!("fixture model config: {}", with_suggestion(&e.to_string()))))?;
        model.validate()?;
        let name = args.get("variant").and_then(|v| v.as_str()).unwrap_or("").to_string();
        Ok(Self { name, model })
    }
}

/// Levenshtein distance (for "did you mean").
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut prev = row[0];
        row[0] = i + 1;
        for (j, &cb) in b.iter().enumerate() {
            let cur = row[j + 1];
            row[j + 1] = (prev + usize::from(ca != cb)).min(row[j] + 1).min(cur + 1);
            prev = cur;
        }
    }
    row[b.len()]
}

/// The candidate closest to `name`, when it is close enough to be a typo.
pub fn closest<'a>(name: &str, candidates: impl IntoIterator<Item = &'a str>) -> Option<&'a str> {
    let lower = name.to_ascii_lowercase();
    candidates
        .into_iter()
        .map(|c| (edit_distance(&lower, &c.to_ascii_lowercase()), c))
        .filter(|&(d, c)| d <= (c.len() / 3).max(2))
        .min_by_key(|&(d, _)| d)
        .map(|(_, c)| c)
}

/// Adds "did you mean" to serde's `unknown field `x`, expected one of `a`, `b`` messages.
fn with_suggestion(msg: &str) -> String {
    let Some(start) = msg.find("unknown field `") else { return msg.to_string() };
    let rest = &msg[start + "unknown field `".len()..];
    let Some(end) = rest.find('`') else { return msg.to_string() };
    let (name, tail) = (&rest[..end], &rest[end + 1..]);
    let expected: Vec<&str> = tail.split('`').skip(1).step_by(2).collect();
    match closest(name, expected) {
        Some(c) => format!("{}\n(did you mean `{c}` instead of `{name}`?)", msg.trim_end()),
        None => msg.to_string(),
    }
}

impl ModelConfig {
    fn recipe(&self, slot: Slot, type_name: &str, with_bn: bool) -> Result<Option<BinaryRecipe>> {
        let Some(family) = slot.family(type_name)? else { return Ok(None) };
        let mut r = BinaryRecipe::new(family, with_bn);
        if let Some(opts) = &self.bdc {
            if let Some(v) = &opts.variant {
                r.bdc.variant = match v.to_ascii_uppercase().as_str() {
                    "V0" => BdcVariant::V0,
                    "V1" => BdcVariant::V1,
                    "V2" => BdcVariant::V2,
                    "V3" => BdcVariant::V3,
                    other => return Err(NnError::Config(format!("unknown BDC variant `{other}`"))),
                };
                r.bdc.kernels = KernelPlan::default_for(r.bdc.variant);
            }
            if let Some(n) = opts.mul_biconv_n {
                r.bdc.mul_biconv_n = n;
            }
            if let Some(k) = &opts.kernels {
                r.bdc.kernels = KernelPlan::parse(k)?;
            }
        }
        Ok(Some(r))
    }

    pub fn img_backbone_recipe(&self) -> Result<Option<BinaryRecipe>> {
        self.recipe(Slot::ImgBackbone, &self.img_backbone.kind, self.img_backbone.with_bn)
    }
    pub fn img_neck_recipe(&self) -> Result<Option<BinaryRecipe>> {
        self.recipe(Slot::ImgNeck, &self.img_neck.kind, self.img_neck.with_bn)
    }
    pub fn bev_backbone_recipe(&self) -> Result<Option<BinaryRecipe>> {
        self.recipe(Slot::BevBackbone, &self.img_bev_encoder_backbone.kind, self.img_bev_encoder_backbone.with_bn)
    }
    pub fn bev_neck_recipe(&self) -> Result<Option<BinaryRecipe>> {
        self.recipe(Slot::BevNeck, &self.img_bev_encoder_neck.kind, self.img_bev_encoder_neck.with_bn)
    }
    pub fn head_recipe(&self) -> Result<Option<BinaryRecipe>> {
        let h = self.occ_head()?;
        self.recipe(Slot::Head, &h.kind, h.with_bn)
    }
    pub fn det_head_recipe(&self) -> Result<Option<BinaryRecipe>> {
        let h = self.det_head()?;
        self.recipe(Slot::DetHead, &h.kind, h.with_bn)
    }

    /// The occupancy head's config; an error for a detector.
    pub fn occ_head(&self) -> Result<&HeadCfg> {
        self.occ_head
            .as_ref()
            .ok_or_else(|| NnError::Config("model.occ_head: missing; this is a detector (pts_bbox_head), not an occupancy network".into()))
    }

    /// The detection head's config; an error for an occupancy network.
    pub fn det_head(&self) -> Result<&CenterHeadCfg> {
        self.pts_bbox_head
            .as_ref()
            .ok_or_else(|| NnError::Config("model.pts_bbox_head: missing; this is an occupancy network (occ_head), not a detector".into()))
    }

    /// BEVDet-Occ: the 3D-convolution BEV encoder and head (`CustomResNet3D`, `LSSFPN3D`,
    /// `BEVOCCHead3D`) on an uncollapsed voxel feature.
    pub fn is_voxel(&self) -> bool {
        self.img_bev_encoder_backbone.kind == "CustomResNet3D"
    }

    /// Whether this is the BEVDet detector (`type = "BEVDet"`).
    pub fn is_detector(&self) -> bool {
        self.kind.as_deref() == Some("BEVDet")
    }
    pub fn pre_process_recipe(&self) -> Result<Option<BinaryRecipe>> {
        match &self.pre_process {
            Some(p) => self.recipe(Slot::PreProcess, &p.kind, p.with_bn),
            None => Ok(None),
        }
    }

    /// Whether this is the 4D-stereo model (`type = "BEVStereo4DOCC"`).
    pub fn is_stereo(&self) -> bool {
        self.kind.as_deref() == Some("BEVStereo4DOCC")
    }

    pub fn lss(&self) -> LssConfig {
        let v = &self.img_view_transformer;
        let g = &v.grid_config;
        LssConfig {
            grid: g.grid(),
            input_size: v.input_size,
            in_channels: v.in_channels,
            out_channels: v.out_channels,
            downsample: v.downsample,
            sid: v.sid.unwrap_or(false),
        }
    }
}

/// The five places of the network whose `type` names a class (float or one binarized family).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Slot {
    ImgBackbone,
    ImgNeck,
    BevBackbone,
    BevNeck,
    Head,
    /// The 4D model's `pre_process` (float `CustomResNet`, or `BinaryResNetBDC`).
    PreProcess,
    /// The detector's `pts_bbox_head` (`CenterHead`, or `BEV_CenterHead<Family>`).
    DetHead,
}

const FAMILIES: [Family; 5] = [Family::Bdc, Family::Bbcu, Family::BiSRNet, Family::ReActNet, Family::BiMatting];

impl Slot {
    /// Every place, in the config's order.
    pub const ALL: [Slot; 7] =
        [Slot::ImgBackbone, Slot::ImgNeck, Slot::BevBackbone, Slot::BevNeck, Slot::Head, Slot::PreProcess, Slot::DetHead];

    /// The class name of this place for `family` (`None`: the float class).
    pub fn class_name(self, family: Option<Family>) -> String {
        family.map_or_else(|| self.float_class().to_string(), |f| self.binary_class(f))
    }

    /// The config table of this place (`img_neck`, `occ_head`, …).
    pub fn field(self) -> &'static str {
        match self {
            Slot::ImgBackbone => "img_backbone",
            Slot::ImgNeck => "img_neck",
            Slot::BevBackbone => "img_bev_encoder_backbone",
            Slot::BevNeck => "img_bev_encoder_neck",
            Slot::Head => "occ_head",
            Slot::PreProcess => "pre_process",
            Slot::DetHead => "pts_bbox_head",
        }
    }

    /// The float class of this place.
    fn float_class(self) -> &'static str {
        match self {
            Slot::ImgBackbone => "ResNet",
            Slot::ImgNeck => "CustomFPN",
            Slot::BevBackbone => "CustomResNet",
            Slot::BevNeck => "FPN_LSS",
            Slot::Head => "BEVOCCHead2D",
            Slot::PreProcess => "CustomResNet",
            Slot::DetHead => "CenterHead",
        }
    }

    /// The authors' class name of `family` at this place (the binarized image backbone,
    /// `BinaryResNet<Family>`, is ours: BDC-S).
    fn binary_class(self, family: Family) -> String {
        let tag = family.name();
        match self {
            Slot::ImgBackbone => format!("BinaryResNet{tag}"),
            Slot::ImgNeck => format!("Binary_CustomFPN_{tag}"),
            Slot::BevBackbone => match family {
                Family::ReActNet | Family::BiMatting => format!("BinaryResNet{tag}"),
                _ => format!("BinaryResNet{tag}Down"),
            },
            Slot::BevNeck => format!("Binary_FPN_LSS_{tag}_Up"),
            Slot::Head => format!("BEVOCCHead2D{tag}"),
            Slot::PreProcess => format!("BinaryResNet{tag}"),
            Slot::DetHead => format!("BEV_CenterHead{tag}"),
        }
    }

    /// Every class name accepted here.
    pub fn classes(self) -> Vec<String> {
        std::iter::once(self.float_class().to_string()).chain(FAMILIES.iter().map(|&f| self.binary_class(f))).collect()
    }

    /// The family of an exact class name (`None`: the float class); any other name is an error.
    pub fn family(self, name: &str) -> Result<Option<Family>> {
        if name == self.float_class() {
            return Ok(None);
        }
        if let Some(&f) = FAMILIES.iter().find(|&&f| self.binary_class(f) == name) {
            return Ok(Some(f));
        }
        let classes = self.classes();
        let hint = closest(name, classes.iter().map(|s| s.as_str())).map(|c| format!(" (did you mean `{c}`?)")).unwrap_or_default();
        Err(NnError::Config(format!(
            "{}.type = `{name}` is not a class this implementation knows{hint}; expected one of {}",
            self.field(),
            classes.join(", ")
        )))
    }
}
