//! The detector's boxes (docs/bdc-det-spec.md §3.1–3.2): a sample's annotations moved into the
//! ego frame of its CAM_FRONT pose as BEVDet's `create_data_bevdet.get_gt` writes them
//! (gravity centre, `dx = l`, `dy = w`, `dz = h`, yaw, ego-frame velocity, the label as the
//! config's class index), the BEV augmentation of boxes (`BEVAug`: rotation, scale and flips
//! about the ego, the same matrix the view transformer gets as `bda`), and the range filter
//! (`ObjectRangeFilter` + `limit_yaw`).
use super::category_to_detection_name;
use super::DETECTION_NAMES;
use crate::error::{DataError, Result};
use crate::geometry::{invert4, mat3_mul, mat3_vec, quat_to_mat, Mat3};
use crate::nuscenes::{AnnotationTables, CameraInfo, NuScenes, SampleInfo};
use crate::synth::world::Rng;

/// One box in the ego frame (metres, radians), as BEVDet's 9-code `[x, y, z, dx, dy, dz, yaw,
/// vx, vy]` with `z` at the gravity centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetBox {
    pub center: [f64; 3],
    /// Along the box's heading (`l`), across it (`w`), height.
    pub dims: [f64; 3],
    pub yaw: f64,
    pub velocity: [f64; 2],
    /// Index into the config's `class_names`.
    pub label: usize,
    /// The detector's confidence (1 for ground truth).
    pub score: f64,
}

/// The camera whose ego pose the ground truth and the results are expressed in (BEVDet's
/// `ego_cam`).
pub const EGO_CAM: &str = "CAM_FRONT";

/// A sample's [`EGO_CAM`] camera, whose ego pose the ground truth and the results are in.
pub fn ego_camera(info: &SampleInfo) -> Result<&CameraInfo> {
    info.cameras
        .iter()
        .find(|c| c.channel == EGO_CAM)
        .ok_or_else(|| DataError::Invalid(format!("sample {}: no {EGO_CAM} camera, whose ego pose the boxes are in", info.token)))
}

/// The boxes of a sample as `get_gt` keeps them: the config's classes only (through the
/// devkit's category map, by name), with at least one lidar or radar point, in the ego frame of
/// [`EGO_CAM`]'s pose; a velocity the devkit cannot compute (a lone annotation) is 0.
pub fn gt_boxes(nusc: &NuScenes, anns: &AnnotationTables, info: &SampleInfo, class_names: &[String]) -> Result<Vec<DetBox>> {
    let cam = ego_camera(info)?;
    let global2ego =
        invert4(&cam.ego2global).ok_or_else(|| DataError::Invalid(format!("sample {}: {EGO_CAM}'s ego pose is singular", info.token)))?;
    let rot: Mat3 = std::array::from_fn(|i| std::array::from_fn(|j| global2ego[i][j]));
    let mut out = Vec::new();
    for ann in anns.of_sample(&info.token) {
        let Some(class) = category_to_detection_name(anns.category(ann)) else { continue };
        let Some(label) = class_names.iter().position(|n| n == DETECTION_NAMES[class]) else { continue };
        if ann.num_lidar_pts + ann.num_radar_pts <= 0 {
            continue;
        }
        let center = crate::geometry::apply(&global2ego, ann.translation);
        let r = mat3_mul(&rot, &quat_to_mat(ann.rotation));
        let yaw = r[1][0].atan2(r[0][0]);
        let v = anns.box_velocity(nusc, &ann.token)?;
        let v = if v.iter().any(|x| x.is_nan()) { [0.0; 3] } else { mat3_vec(&rot, v) };
        // nuScenes sizes are (w, l, h); BEVDet's dx is the length.
        out.push(DetBox { center, dims: [ann.size[1], ann.size[0], ann.size[2]], yaw, velocity: [v[0], v[1]], label, score: 1.0 });
    }
    Ok(out)
}

/// BEVDet's `bda_aug_conf` for detection (`bevdet-r50-cbgs.py`): rotation ±22.5°, scale
/// 0.95–1.05, x and y flips with probability 0.5 each.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BdaAugConf {
    pub rot_lim: [f64; 2],
    pub scale_lim: [f64; 2],
    pub flip_dx_ratio: f64,
    pub flip_dy_ratio: f64,
}

impl BdaAugConf {
    pub const BEVDET: Self = Self { rot_lim: [-22.5, 22.5], scale_lim: [0.95, 1.05], flip_dx_ratio: 0.5, flip_dy_ratio: 0.5 };

    /// One training draw (`BEVAug.sample_bda_augmentation`); the test pipeline's is
    /// [`BoxAug::IDENTITY`].
    pub fn sample(&self, rng: &mut Rng) -> BoxAug {
        let u = |rng: &mut Rng, [a, b]: [f64; 2]| a + rng.f() * (b - a);
        BoxAug {
            rotate_deg: u(rng, self.rot_lim),
            scale: u(rng, self.scale_lim),
            flip_dx: rng.f() < self.flip_dx_ratio,
            flip_dy: rng.f() < self.flip_dy_ratio,
        }
    }
}

/// One BEV augmentation of a sample's boxes and of its view transform.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxAug {
    pub rotate_deg: f64,
    pub scale: f64,
    pub flip_dx: bool,
    pub flip_dy: bool,
}

impl BoxAug {
    pub const IDENTITY: Self = Self { rotate_deg: 0.0, scale: 1.0, flip_dx: false, flip_dy: false };

    /// `bda_rot = F · (S · R)` (`BEVAug.bev_transform`), the matrix the view transformer
    /// applies to its frustum points.
    pub fn matrix(&self) -> Mat3 {
        let (s, c) = self.rotate_deg.to_radians().sin_cos();
        let r = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
        let k = self.scale;
        let sr = r.map(|row| row.map(|v| v * k));
        let fx = if self.flip_dx { -1.0 } else { 1.0 };
        let fy = if self.flip_dy { -1.0 } else { 1.0 };
        mat3_mul(&[[fx, 0.0, 0.0], [0.0, fy, 0.0], [0.0, 0.0, 1.0]], &sr)
    }

    /// The boxes under the augmentation: centres and velocities through the matrix, sizes
    /// scaled, the yaw rotated and then mirrored by each flip, as `bev_transform` does.
    pub fn apply(&self, boxes: &mut [DetBox]) {
        let m = self.matrix();
        for b in boxes {
            b.center = mat3_vec(&m, b.center);
            b.dims = b.dims.map(|d| d * self.scale);
            b.yaw += self.rotate_deg.to_radians();
            if self.flip_dx {
                b.yaw = std::f64::consts::PI - b.yaw;
            }
            if self.flip_dy {
                b.yaw = -b.yaw;
            }
            let v = mat3_vec(&m, [b.velocity[0], b.velocity[1], 0.0]);
            b.velocity = [v[0], v[1]];
        }
    }
}

/// mmdet3d's `limit_period(val, offset, period)`.
pub fn limit_period(val: f64, offset: f64, period: f64) -> f64 {
    val - (val / period + offset).floor() * period
}

/// `ObjectRangeFilter`: the boxes whose centre lies strictly inside the BEV range
/// `[x_min, y_min, x_max, y_max]`, their yaw then wrapped into [−π, π).
pub fn range_filter(boxes: Vec<DetBox>, [x0, y0, x1, y1]: [f64; 4]) -> Vec<DetBox> {
    boxes
        .into_iter()
        .filter(|b| b.center[0] > x0 && b.center[0] < x1 && b.center[1] > y0 && b.center[1] < y1)
        .map(|mut b| {
            b.yaw = limit_period(b.yaw, 0.5, 2.0 * std::f64::consts::PI);
            b
        })
        .collect()
}
