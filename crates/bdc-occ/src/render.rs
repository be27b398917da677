//! PNG renders with the paper's class colours (its LaTeX palette): a BEV map (top occupied class
//! of each column) of ground truth beside prediction, over the six camera images; and the
//! training-loss curve.
use anyhow::{Context, Result};
use bdc_data::nuscenes::SampleInfo;
use bdc_data::occ3d::{Occ3dLabels, FREE};
use image::{Rgb, RgbImage};
use std::path::Path;

/// The paper's colours (appendix `\definecolor{n…}`), class order 0..16; free is drawn black.
pub const PALETTE: [[u8; 3]; 17] = [
    [0, 191, 255],
    [255, 120, 50],
    [255, 192, 203],
    [255, 255, 0],
    [0, 150, 245],
    [0, 255, 255],
    [200, 180, 0],
    [255, 0, 0],
    [255, 240, 150],
    [135, 60, 0],
    [160, 32, 240],
    [255, 0, 255],
    [139, 137, 137],
    [75, 0, 75],
    [150, 240, 80],
    [230, 230, 250],
    [0, 175, 0],
];

/// BEV map: x forward drawn upward, y left drawn leftward; voxels outside the camera mask of
/// `mask` are dimmed.
pub fn bev_map(labels: &Occ3dLabels, mask: Option<&Occ3dLabels>, scale: u32) -> RgbImage {
    let [dx, dy, dz] = labels.dims;
    let mut img = RgbImage::new(dy as u32 * scale, dx as u32 * scale);
    for x in 0..dx {
        for y in 0..dy {
            let top = (0..dz).rev().find(|&z| labels.semantics[labels.index(x, y, z)] != FREE);
            let visible = mask.is_none_or(|m| (0..dz).any(|z| m.mask_camera[m.index(x, y, z)] != 0));
            let mut c = top.map(|z| PALETTE[labels.semantics[labels.index(x, y, z)] as usize]).unwrap_or([0, 0, 0]);
            if !visible {
                c = c.map(|v| v / 4);
            }
            for i in 0..scale {
                for j in 0..scale {
                    img.put_pixel((dy - 1 - y) as u32 * scale + i, (dx - 1 - x) as u32 * scale + j, Rgb(c));
                }
            }
        }
    }
    img
}

pub fn render_sample(info: &SampleInfo, pred: &Occ3dLabels, out: &Path) -> Result<()> {
    let gt = Occ3dLabels::load(&info.labels, None)?;
    let scale = (480 / gt.dims[0].max(1)) as u32;
    let (g, p) = (bev_map(&gt, Some(&gt), scale.max(1)), bev_map(pred, Some(&gt), scale.max(1)));
    let thumb_w = (g.width() * 2 + 8) / 3;
    let cams: Vec<RgbImage> = info
        .cameras
        .iter()
        .map(|c| {
            let img = bdc_data::pipeline::load_image(&c.image)?;
            let h = thumb_w * img.height() / img.width();
            Ok(image::imageops::resize(&img, thumb_w, h, image::imageops::FilterType::Triangle))
        })
        .collect::<Result<_>>()?;
    let th = cams[0].height();
    let mut canvas = RgbImage::from_pixel(g.width() * 2 + 8, g.height() + 2 * th + 8, Rgb([255, 255, 255]));
    image::imageops::overlay(&mut canvas, &g, 0, 0);
    image::imageops::overlay(&mut canvas, &p, (g.width() + 8) as i64, 0);
    for (i, c) in cams.iter().enumerate() {
        image::imageops::overlay(&mut canvas, c, ((i % 3) as u32 * thumb_w) as i64, (g.height() + 8 + (i / 3) as u32 * th) as i64);
    }
    if let Some(d) = out.parent() {
        std::fs::create_dir_all(d)?;
    }
    canvas.save(out).with_context(|| format!("cannot write {}", out.display()))
}

/// A plain line plot of `loss` per iteration from a run's `metrics.jsonl`.
pub fn plot_losses(metrics: &Path, out: &Path) -> Result<()> {
    let text = std::fs::read_to_string(metrics).with_context(|| format!("cannot read {}", metrics.display()))?;
    let losses: Vec<f64> = text.lines().filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()?.get("loss")?.as_f64()).collect();
    let (w, h) = (640u32, 320u32);
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    if losses.len() >= 2 {
        let (lo, hi) = losses.iter().fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
        let span = (hi - lo).max(1e-9);
        for (i, pair) in losses.windows(2).enumerate() {
            let x0 = 20 + (i as f64 / (losses.len() - 1) as f64 * (w - 40) as f64) as i64;
            let x1 = 20 + ((i + 1) as f64 / (losses.len() - 1) as f64 * (w - 40) as f64) as i64;
            let y = |v: f64| 20 + ((hi - v) / span * (h - 40) as f64) as i64;
            let (y0, y1) = (y(pair[0]), y(pair[1]));
            let steps = (x1 - x0).abs().max((y1 - y0).abs()).max(1);
            for s in 0..=steps {
                let (px, py) = (x0 + (x1 - x0) * s / steps, y0 + (y1 - y0) * s / steps);
                if px >= 0 && py >= 0 && (px as u32) < w && (py as u32) < h {
                    img.put_pixel(px as u32, py as u32, Rgb([20, 60, 200]));
                }
            }
        }
    }
    if let Some(d) = out.parent() {
        std::fs::create_dir_all(d)?;
    }
    img.save(out).with_context(|| format!("cannot write {}", out.display()))
}

/// An oblique 3-D view of the occupied voxels (painter's algorithm: far voxels first, each cube
/// drawn by its top and its two near sides, shaded), in the paper's class colours.
pub fn oblique_view(labels: &Occ3dLabels, voxel_px: f64) -> RgbImage {
    let [dx, dy, dz] = labels.dims;
    let (a, b, c) = (voxel_px * 0.87, voxel_px * 0.5, voxel_px * 0.9);
    // Screen position of the lattice corner (x, y, z).
    let project = |x: f64, y: f64, z: f64| -> (f64, f64) { ((x - y) * a, (x + y) * b - z * c) };
    let (min_x, max_x) = (project(0.0, dy as f64, 0.0).0, project(dx as f64, 0.0, 0.0).0);
    let (min_y, max_y) = (project(0.0, 0.0, dz as f64).1, project(dx as f64, dy as f64, 0.0).1);
    let (w, h) = ((max_x - min_x).ceil() as u32 + 4, (max_y - min_y).ceil() as u32 + 4);
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let to_px = |p: (f64, f64)| (p.0 - min_x + 2.0, p.1 - min_y + 2.0);
    let fill = |img: &mut RgbImage, quad: [(f64, f64); 4], color: [u8; 3]| {
        let (x0, x1) = quad.iter().fold((f64::MAX, f64::MIN), |(lo, hi), p| (lo.min(p.0), hi.max(p.0)));
        let (y0, y1) = quad.iter().fold((f64::MAX, f64::MIN), |(lo, hi), p| (lo.min(p.1), hi.max(p.1)));
        for py in y0.floor().max(0.0) as u32..(y1.ceil() as u32).min(h) {
            for px in x0.floor().max(0.0) as u32..(x1.ceil() as u32).min(w) {
                let (fx, fy) = (px as f64 + 0.5, py as f64 + 0.5);
                // Convex quad: the point is inside when it is on one side of every edge.
                let side = |i: usize| {
                    let (p, q) = (quad[i], quad[(i + 1) % 4]);
                    (q.0 - p.0) * (fy - p.1) - (q.1 - p.1) * (fx - p.0)
                };
                let s: Vec<f64> = (0..4).map(side).collect();
                if s.iter().all(|&v| v >= 0.0) || s.iter().all(|&v| v <= 0.0) {
                    img.put_pixel(px, py, Rgb(color));
                }
            }
        }
    };
    let shade = |c: [u8; 3], f: f64| c.map(|v| (v as f64 * f).min(255.0) as u8);
    // Far to near: increasing x + y, then bottom to top.
    let mut order: Vec<(usize, usize)> = (0..dx).flat_map(|x| (0..dy).map(move |y| (x, y))).collect();
    order.sort_by_key(|&(x, y)| x + y);
    for (x, y) in order {
        for z in 0..dz {
            let cls = labels.semantics[labels.index(x, y, z)];
            if cls == FREE {
                continue;
            }
            let col = PALETTE[cls as usize];
            let (xf, yf, zf) = (x as f64, y as f64, z as f64);
            let p = |x: f64, y: f64, z: f64| to_px(project(x, y, z));
            // +x face, +y face, top face.
            fill(
                &mut img,
                [p(xf + 1.0, yf, zf), p(xf + 1.0, yf + 1.0, zf), p(xf + 1.0, yf + 1.0, zf + 1.0), p(xf + 1.0, yf, zf + 1.0)],
                shade(col, 0.75),
            );
            fill(
                &mut img,
                [p(xf, yf + 1.0, zf), p(xf + 1.0, yf + 1.0, zf), p(xf + 1.0, yf + 1.0, zf + 1.0), p(xf, yf + 1.0, zf + 1.0)],
                shade(col, 0.6),
            );
            fill(
                &mut img,
                [p(xf, yf, zf + 1.0), p(xf + 1.0, yf, zf + 1.0), p(xf + 1.0, yf + 1.0, zf + 1.0), p(xf, yf + 1.0, zf + 1.0)],
                col,
            );
        }
    }
    img
}

/// Ground truth beside prediction in the oblique view (GT voxels outside the camera mask are
/// left out, as the metric ignores them).
pub fn render_oblique(gt: &Occ3dLabels, pred: &Occ3dLabels, out: &Path) -> Result<()> {
    let masked = |l: &Occ3dLabels| {
        let mut m = l.clone();
        for (s, &v) in m.semantics.iter_mut().zip(&gt.mask_camera) {
            if v == 0 {
                *s = FREE;
            }
        }
        m
    };
    let px = (400.0 / gt.dims[0].max(gt.dims[1]) as f64).max(2.0);
    let (a, b) = (oblique_view(&masked(gt), px), oblique_view(&masked(pred), px));
    let mut canvas = RgbImage::from_pixel(a.width() + b.width() + 8, a.height().max(b.height()), Rgb([255, 255, 255]));
    image::imageops::overlay(&mut canvas, &a, 0, 0);
    image::imageops::overlay(&mut canvas, &b, (a.width() + 8) as i64, 0);
    if let Some(d) = out.parent() {
        std::fs::create_dir_all(d)?;
    }
    canvas.save(out).with_context(|| format!("cannot write {}", out.display()))
}

/// Renders every sample of a split that has a saved prediction: BEV + cameras, and the
/// oblique 3-D view; plus the loss curve of a run when given.
pub fn viz(data: &Path, predictions: &Path, split: &str, run: Option<&Path>, out: &Path, limit: usize) -> Result<usize> {
    let ns = bdc_data::nuscenes::NuScenes::open(data, &bdc_data::nuscenes::NuScenes::detect_version(data)?)?;
    let mut n = 0;
    for token in ns.split_samples(split, None)? {
        let pred_path = predictions.join(&token).join("pred.npz");
        if !pred_path.is_file() || n >= limit {
            continue;
        }
        let info = ns.sample_info(&token)?;
        let pred = Occ3dLabels::load(&pred_path, None)?;
        let gt = Occ3dLabels::load(&info.labels, None)?;
        if gt.dims != pred.dims {
            anyhow::bail!("{}: prediction shape {:?}, labels {:?}", pred_path.display(), pred.dims, gt.dims);
        }
        render_sample(&info, &pred, &out.join(format!("{token}_bev.png")))?;
        render_oblique(&gt, &pred, &out.join(format!("{token}_3d.png")))?;
        n += 1;
    }
    if let Some(run) = run {
        plot_losses(&run.join("metrics.jsonl"), &out.join("training_curve.png"))?;
    }
    Ok(n)
}
