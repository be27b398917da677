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
    [0, 191, 255], [255, 120, 50], [255, 192, 203], [255, 255, 0], [0, 150, 245], [0, 255, 255], [200, 180, 0],
    [255, 0, 0], [255, 240, 150], [135, 60, 0], [160, 32, 240], [255, 0, 255], [139, 137, 137], [75, 0, 75],
    [150, 240, 80], [230, 230, 250], [0, 175, 0],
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
