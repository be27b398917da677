//! Network configuration: the mmdet-style `model` dict of the authors' configs (the same field
//! names and `type` class names), read from our `configs/*.toml` or from a fixture's JSON.
//! Unknown fields (mmdet bookkeeping such as `style` or `num_stages`) are ignored.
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
}

fn resnet() -> String {
    "ResNet".into()
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImgNeckCfg {
    #[serde(rename = "type")]
    pub kind: String,
    pub in_channels: Vec<usize>,
    pub out_channels: usize,
    #[serde(default)]
    pub with_bn: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GridCfg {
    pub x: [f64; 3],
    pub y: [f64; 3],
    pub z: [f64; 3],
    pub depth: [f64; 3],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewTransformerCfg {
    #[serde(rename = "type", default)]
    pub kind: String,
    pub grid_config: GridCfg,
    pub input_size: [usize; 2],
    pub in_channels: usize,
    pub out_channels: usize,
    #[serde(default = "default_downsample")]
    pub downsample: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BevNeckCfg {
    #[serde(rename = "type")]
    pub kind: String,
    pub in_channels: usize,
    pub out_channels: usize,
    #[serde(default)]
    pub with_bn: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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
}

/// BDC unit options for the ablations (paper Tables 3–5); absent means the final BDConv.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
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
pub struct ModelConfig {
    pub img_backbone: ImgBackboneCfg,
    pub img_neck: ImgNeckCfg,
    pub img_view_transformer: ViewTransformerCfg,
    pub img_bev_encoder_backbone: BevBackboneCfg,
    pub img_bev_encoder_neck: BevNeckCfg,
    pub occ_head: HeadCfg,
    #[serde(default)]
    pub bdc: Option<BdcOptions>,
}

/// A config file: a name, the model, and (for later parts) data and training settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NetConfig {
    #[serde(default)]
    pub name: String,
    pub model: ModelConfig,
}

impl NetConfig {
    pub fn from_toml_str(text: &str) -> Result<Self> {
        toml::from_str(text).map_err(|e| NnError::Config(format!("config: {e}")))
    }

    pub fn from_file(path: &std::path::Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| NnError::Read { path: path.display().to_string(), reason: e.to_string() })?;
        let parsed = match path.extension().and_then(|e| e.to_str()) {
            Some("json") => serde_json::from_str(&text).map_err(|e| NnError::Config(format!("{}: {e}", path.display()))),
            _ => toml::from_str(&text).map_err(|e| NnError::Config(format!("{}: {e}", path.display()))),
        };
        let mut cfg: NetConfig = parsed?;
        if cfg.name.is_empty() {
            cfg.name = path.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
        }
        Ok(cfg)
    }

    /// From a whole-network fixture's `args` (`{"variant", "model": {...}}`).
    pub fn from_fixture_args(args: &serde_json::Value) -> Result<Self> {
        let model: ModelConfig = serde_json::from_value(args.get("model").cloned().unwrap_or_default())
            .map_err(|e| NnError::Config(format!("fixture model config: {e}")))?;
        let name = args.get("variant").and_then(|v| v.as_str()).unwrap_or("").to_string();
        Ok(Self { name, model })
    }
}

impl ModelConfig {
    fn recipe(&self, type_name: &str, with_bn: bool) -> Result<Option<BinaryRecipe>> {
        let Some(family) = Family::from_type_name(type_name) else { return Ok(None) };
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
        self.recipe(&self.img_backbone.kind, self.img_backbone.with_bn)
    }
    pub fn img_neck_recipe(&self) -> Result<Option<BinaryRecipe>> {
        self.recipe(&self.img_neck.kind, self.img_neck.with_bn)
    }
    pub fn bev_backbone_recipe(&self) -> Result<Option<BinaryRecipe>> {
        self.recipe(&self.img_bev_encoder_backbone.kind, self.img_bev_encoder_backbone.with_bn)
    }
    pub fn bev_neck_recipe(&self) -> Result<Option<BinaryRecipe>> {
        self.recipe(&self.img_bev_encoder_neck.kind, self.img_bev_encoder_neck.with_bn)
    }
    pub fn head_recipe(&self) -> Result<Option<BinaryRecipe>> {
        self.recipe(&self.occ_head.kind, self.occ_head.with_bn)
    }

    pub fn lss(&self) -> LssConfig {
        let v = &self.img_view_transformer;
        let g = &v.grid_config;
        LssConfig {
            grid: GridConfig { x: g.x, y: g.y, z: g.z, depth: g.depth },
            input_size: v.input_size,
            in_channels: v.in_channels,
            out_channels: v.out_channels,
            downsample: v.downsample,
        }
    }
}
