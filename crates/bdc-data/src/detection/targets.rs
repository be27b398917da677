//! CenterPoint's training targets (docs/bdc-det-spec.md §3.3; `CenterHead.get_targets_single`
//! and `core/utils/gaussian.py`): per class a heatmap of Gaussian peaks at the box centres'
//! cells, and per box (up to `max_objs`) its cell index and its 10-code regression target
//! `[dx_cell, dy_cell, z, ln dx, ln dy, ln dz, sin yaw, cos yaw, vx, vy]`.
use super::boxes::DetBox;

/// What the targets need of `train_cfg.pts` (and the class count).
#[derive(Debug, Clone, PartialEq)]
pub struct TargetConfig {
    /// `point_cloud_range[0..2]`: the map's lower corner, metres.
    pub origin: [f64; 2],
    /// `voxel_size[0..2]`, metres.
    pub voxel_size: [f64; 2],
    pub out_size_factor: usize,
    /// The map (W = x cells, H = y cells): `grid_size[0..2] / out_size_factor`.
    pub map: [usize; 2],
    pub max_objs: usize,
    pub min_radius: usize,
    pub gaussian_overlap: f64,
    pub classes: usize,
}

/// The regression code's width.
pub const CODE_SIZE: usize = 10;

/// One sample's targets.
#[derive(Debug, Clone, PartialEq)]
pub struct CenterTargets {
    /// The heatmap's `(classes, H, W)`.
    pub dims: [usize; 3],
    /// `(classes, H, W)`, peak 1 at each box's cell.
    pub heatmap: Vec<f32>,
    /// `(max_objs, CODE_SIZE)`.
    pub anno_box: Vec<f32>,
    /// `(max_objs)`: `y · W + x` of each box's cell.
    pub ind: Vec<i64>,
    /// `(max_objs)`: 1 where a box was written.
    pub mask: Vec<f32>,
}

impl CenterTargets {
    /// Cells whose heatmap value is exactly 1 (the focal loss's positives).
    pub fn positives(&self) -> usize {
        self.heatmap.iter().filter(|&&v| v == 1.0).count()
    }

    /// Boxes written.
    pub fn objects(&self) -> usize {
        self.mask.iter().filter(|&&m| m > 0.0).count()
    }
}

/// CornerNet's `gaussian_radius((height, width), min_overlap)`, with its quirk kept (each root
/// is divided by 2, not 2a).
pub fn gaussian_radius(height: f64, width: f64, min_overlap: f64) -> f64 {
    let (a1, b1, c1) = (1.0, height + width, width * height * (1.0 - min_overlap) / (1.0 + min_overlap));
    let r1 = (b1 + (b1 * b1 - 4.0 * a1 * c1).sqrt()) / 2.0;
    let (a2, b2, c2) = (4.0, 2.0 * (height + width), (1.0 - min_overlap) * width * height);
    let r2 = (b2 + (b2 * b2 - 4.0 * a2 * c2).sqrt()) / 2.0;
    let (a3, b3, c3) = (4.0 * min_overlap, -2.0 * min_overlap * (height + width), (min_overlap - 1.0) * width * height);
    let r3 = (b3 + (b3 * b3 - 4.0 * a3 * c3).sqrt()) / 2.0;
    r1.min(r2).min(r3)
}

/// `draw_heatmap_gaussian(heatmap, center, radius)`: the element-wise maximum of the map and a
/// Gaussian of σ = (2r + 1) / 6 (values below `f64::EPSILON · max` dropped), clipped at the
/// borders. `heatmap` is one class's `(H, W)`.
pub fn draw_heatmap_gaussian(heatmap: &mut [f32], [w, h]: [usize; 2], [x, y]: [usize; 2], radius: usize) {
    let r = radius as i64;
    let sigma = (2 * r + 1) as f64 / 6.0;
    let (x, y, w, h) = (x as i64, y as i64, w as i64, h as i64);
    let (left, right) = (x.min(r), (w - x).min(r + 1));
    let (top, bottom) = (y.min(r), (h - y).min(r + 1));
    for dy in -top..bottom {
        for dx in -left..right {
            // `gaussian_2D`: exp(-(x² + y²) / 2σ²), zeroed below eps · max (max = 1 at the centre).
            let g = (-((dx * dx + dy * dy) as f64) / (2.0 * sigma * sigma)).exp();
            let g = if g < f64::EPSILON { 0.0 } else { g };
            let cell = &mut heatmap[((y + dy) * w + (x + dx)) as usize];
            *cell = cell.max(g as f32);
        }
    }
}

/// The targets of one sample's boxes (already augmented and range-filtered), in box order: the
/// first `max_objs` boxes with a positive footprint whose centre cell lies on the map.
pub fn center_targets(boxes: &[DetBox], cfg: &TargetConfig) -> CenterTargets {
    let [mw, mh] = cfg.map;
    let mut t = CenterTargets {
        dims: [cfg.classes, mh, mw],
        heatmap: vec![0.0; cfg.classes * mh * mw],
        anno_box: vec![0.0; cfg.max_objs * CODE_SIZE],
        ind: vec![0; cfg.max_objs],
        mask: vec![0.0; cfg.max_objs],
    };
    let cell = [cfg.voxel_size[0] * cfg.out_size_factor as f64, cfg.voxel_size[1] * cfg.out_size_factor as f64];
    for (k, b) in boxes.iter().enumerate().take(cfg.max_objs) {
        if b.label >= cfg.classes {
            continue;
        }
        let (w, l) = (b.dims[0] / cell[0], b.dims[1] / cell[1]);
        if !(w > 0.0 && l > 0.0) {
            continue;
        }
        let radius = (gaussian_radius(l, w, cfg.gaussian_overlap) as usize).max(cfg.min_radius);
        let (cx, cy) = ((b.center[0] - cfg.origin[0]) / cell[0], (b.center[1] - cfg.origin[1]) / cell[1]);
        // `.to(torch.int32)` truncates toward zero.
        let (ix, iy) = (cx.trunc() as i64, cy.trunc() as i64);
        if !(0..mw as i64).contains(&ix) || !(0..mh as i64).contains(&iy) {
            continue;
        }
        let (ix, iy) = (ix as usize, iy as usize);
        draw_heatmap_gaussian(&mut t.heatmap[b.label * mh * mw..(b.label + 1) * mh * mw], [mw, mh], [ix, iy], radius);
        t.ind[k] = (iy * mw + ix) as i64;
        t.mask[k] = 1.0;
        let (s, c) = b.yaw.sin_cos();
        let code = [
            cx - ix as f64,
            cy - iy as f64,
            b.center[2],
            b.dims[0].ln(),
            b.dims[1].ln(),
            b.dims[2].ln(),
            s,
            c,
            b.velocity[0],
            b.velocity[1],
        ];
        for (d, v) in t.anno_box[k * CODE_SIZE..(k + 1) * CODE_SIZE].iter_mut().zip(code) {
            *d = v as f32;
        }
    }
    t
}
