//! The detector's part of the `model` dict (BEVDet, `type = "BEVDet"`; docs/bdc-det-spec.md
//! §1.3–1.5): `pts_bbox_head` with the authors' field names, and the `train_cfg` / `test_cfg`
//! of CenterPoint. As everywhere in the configs, mmdet bookkeeping is accepted only with the
//! values this implementation follows, and every number is checked in `validate`.
use serde::{Deserialize, Serialize};

fn default_share() -> usize {
    64
}

/// One task of the head: its classes (BEVDet has one task of all ten).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskCfg {
    pub num_class: usize,
    pub class_names: Vec<String>,
}

/// `common_heads`: (output channels, convs) per regression map; only BEVDet's values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommonHeadsCfg {
    pub reg: [usize; 2],
    pub height: [usize; 2],
    pub dim: [usize; 2],
    pub rot: [usize; 2],
    pub vel: [usize; 2],
}

/// `CenterPointBBoxCoder`: how map cells become boxes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BBoxCoderCfg {
    #[serde(rename = "type")]
    pub kind: String,
    pub pc_range: [f64; 2],
    pub post_center_range: [f64; 6],
    pub max_num: usize,
    pub score_threshold: f64,
    pub out_size_factor: usize,
    pub voxel_size: [f64; 2],
    pub code_size: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SeparateHeadCfg {
    #[serde(rename = "type")]
    pub kind: String,
    pub init_bias: f64,
    pub final_kernel: usize,
}

/// `loss_cls` / `loss_bbox`: mmdet's `GaussianFocalLoss` and `L1Loss` with mean reduction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetLossCfg {
    #[serde(rename = "type")]
    pub kind: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reduction: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss_weight: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CenterHeadCfg {
    #[serde(rename = "type")]
    pub kind: String,
    pub in_channels: usize,
    pub tasks: Vec<TaskCfg>,
    pub common_heads: CommonHeadsCfg,
    #[serde(default = "default_share")]
    pub share_conv_channel: usize,
    pub bbox_coder: BBoxCoderCfg,
    pub separate_head: SeparateHeadCfg,
    pub loss_cls: DetLossCfg,
    pub loss_bbox: DetLossCfg,
    /// Log-encoded sizes: must be true.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub norm_bbox: Option<bool>,
    #[serde(default)]
    pub with_bn: bool,
}

/// CenterPoint's `train_cfg.pts`: the target maps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetTrainPts {
    pub point_cloud_range: [f64; 6],
    pub grid_size: [usize; 3],
    pub voxel_size: [f64; 3],
    pub out_size_factor: usize,
    pub dense_reg: usize,
    pub gaussian_overlap: f64,
    pub max_objs: usize,
    pub min_radius: usize,
    pub code_weights: Vec<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetTrainCfg {
    pub pts: DetTrainPts,
}

/// CenterPoint's `test_cfg.pts`: decoding and BEVDet's scale-NMS.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetTestPts {
    pub pc_range: [f64; 2],
    pub post_center_limit_range: [f64; 6],
    pub max_per_img: usize,
    pub max_pool_nms: bool,
    /// Circle-NMS radii per task (read only by circle NMS).
    pub min_radius: Vec<f64>,
    pub score_threshold: f64,
    pub out_size_factor: usize,
    pub voxel_size: [f64; 2],
    pub pre_max_size: usize,
    pub post_max_size: usize,
    /// Per task: `rotate` (rotated-box IoU NMS, BEVDet's) or `circle`.
    pub nms_type: Vec<String>,
    pub nms_thr: Vec<f64>,
    /// Per task, per class: sizes are scaled by it before NMS and back after (scale-NMS).
    pub nms_rescale_factor: Vec<Vec<f64>>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetTestCfg {
    pub pts: DetTestPts,
}
