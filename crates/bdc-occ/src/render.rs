//! PNG renders with the paper's class colours (its LaTeX palette), drawn with `plotters`: BEV
//! charts of ground truth beside prediction (axes in metres, titled with the sample and its
//! mIoU, a class legend) over the six camera images; an oblique 3-D view of both; and the
//! training curve (loss, smoothed loss, learning rate on a second axis).
use anyhow::{Context, Result};
use bdc_data::nuscenes::SampleInfo;
use bdc_data::occ3d::{Occ3dLabels, FREE};
use image::{Rgb, RgbImage};
use plotters::coord::Shift;
use plotters::prelude::*;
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

/// The labels' text: DejaVu Sans (Bitstream Vera licence, `assets/DejaVuSans-LICENSE.txt`),
/// embedded so that a render looks the same on a machine without fonts.
const FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
const FAMILY: &str = "sans-serif";

fn register_font() -> Result<()> {
    static DONE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *DONE.get_or_init(|| plotters::style::register_font(FAMILY, plotters::style::FontStyle::Normal, FONT).is_ok());
    if !ok {
        anyhow::bail!("the embedded font cannot be read");
    }
    Ok(())
}

fn plot_err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow::anyhow!("cannot draw the picture: {e:?}")
}

/// Draws on `img` (its pixels kept) through a plotters canvas of the same size.
fn draw_on(img: &mut RgbImage, f: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> Result<()>) -> Result<()> {
    register_font()?;
    let (w, h) = img.dimensions();
    let root = BitMapBackend::with_buffer(img.as_mut(), (w, h)).into_drawing_area();
    f(&root)?;
    root.present().map_err(plot_err)
}

/// The mIoU of one sample (camera-visible voxels, classes present in it or predicted), as the
/// benchmark scores the whole split.
pub fn sample_miou(gt: &Occ3dLabels, pred: &Occ3dLabels) -> Result<f64> {
    let mut c = bdc_data::metric::Confusion::default();
    c.add(&gt.semantics, &pred.semantics, &gt.mask_camera)?;
    Ok(c.miou())
}

/// The classes a render shows (present in either grid, free excluded), in index order.
fn shown_classes(grids: &[&Occ3dLabels]) -> Vec<usize> {
    let mut seen = [false; 17];
    for g in grids {
        for &s in &g.semantics {
            if (s as usize) < seen.len() {
                seen[s as usize] = true;
            }
        }
    }
    (0..17).filter(|&k| seen[k]).collect()
}

/// A legend column: one swatch in the paper's colour and the class name per class.
fn draw_legend(area: &DrawingArea<BitMapBackend<'_>, Shift>, classes: &[usize], x: i32, y: i32) -> Result<()> {
    let font = (FAMILY, 15).into_font();
    area.draw(&Text::new("classes", (x, y), font.clone().style(FontStyle::Bold))).map_err(plot_err)?;
    for (i, &k) in classes.iter().enumerate() {
        let top = y + 24 + i as i32 * 20;
        let c = PALETTE[k];
        area.draw(&Rectangle::new([(x, top), (x + 14, top + 14)], RGBColor(c[0], c[1], c[2]).filled())).map_err(plot_err)?;
        area.draw(&Rectangle::new([(x, top), (x + 14, top + 14)], BLACK.stroke_width(1))).map_err(plot_err)?;
        area.draw(&Text::new(bdc_data::occ3d::CLASS_NAMES[k], (x + 20, top), font.clone())).map_err(plot_err)?;
    }
    Ok(())
}

/// One BEV panel as a chart: the ego frame in metres (x forward drawn upward, y left drawn
/// leftward, Occ3D's ±40 m grid), each column drawn in the colour of its top occupied class;
/// columns outside the camera mask of `mask` dimmed.
fn draw_bev_chart(area: &DrawingArea<BitMapBackend<'_>, Shift>, caption: &str, labels: &Occ3dLabels, mask: &Occ3dLabels) -> Result<()> {
    let [dx, dy, dz] = labels.dims;
    let (cx, cy) = (80.0 / dx.max(1) as f64, 80.0 / dy.max(1) as f64);
    let mut chart = ChartBuilder::on(area)
        .caption(caption, (FAMILY, 18))
        .margin(6)
        .x_label_area_size(36)
        .y_label_area_size(44)
        .build_cartesian_2d(40.0f64..-40.0f64, -40.0f64..40.0f64)
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("y, left (m)")
        .y_desc("x, forward (m)")
        .label_style((FAMILY, 12))
        .axis_desc_style((FAMILY, 13))
        .draw()
        .map_err(plot_err)?;
    let mut cells = Vec::with_capacity(dx * dy);
    for x in 0..dx {
        for y in 0..dy {
            let top = (0..dz).rev().find(|&z| labels.semantics[labels.index(x, y, z)] != FREE);
            let visible = (0..dz).any(|z| mask.mask_camera[mask.index(x, y, z)] != 0);
            let mut c = top.map(|z| PALETTE[labels.semantics[labels.index(x, y, z)] as usize]).unwrap_or([0, 0, 0]);
            if !visible {
                c = c.map(|v| v / 4);
            }
            let (x0, y0) = (-40.0 + x as f64 * cx, -40.0 + y as f64 * cy);
            cells.push(Rectangle::new([(y0, x0), (y0 + cy, x0 + cx)], RGBColor(c[0], c[1], c[2]).filled()));
        }
    }
    chart.draw_series(cells).map_err(plot_err)?;
    Ok(())
}

const CAMERA_NAMES: [&str; 6] = ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"];

/// Ground truth | prediction as BEV charts with axes in metres, titled with the sample token
/// and that sample's mIoU, a legend of the classes shown in the paper's colours, and the six
/// camera images below.
pub fn render_sample(info: &SampleInfo, gt: &Occ3dLabels, pred: &Occ3dLabels, out: &Path) -> Result<()> {
    let miou = sample_miou(gt, pred)?;
    let cams: Vec<RgbImage> = info.cameras.iter().map(|c| bdc_data::pipeline::load_image(&c.image)).collect::<Result<_, _>>()?;
    let (panel, legend_w, title_h) = (460u32, 210u32, 40u32);
    let thumb_w = (2 * panel + legend_w) / 3;
    let thumb_h = cams.first().map_or(0, |c| thumb_w * c.height() / c.width().max(1));
    let cam_title = 22u32;
    let rows = cams.len().div_ceil(3) as u32;
    let (w, h) = (2 * panel + legend_w, title_h + panel + rows * (thumb_h + cam_title));
    let mut canvas = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    for (i, c) in cams.iter().enumerate() {
        let t = image::imageops::resize(c, thumb_w, thumb_h, image::imageops::FilterType::Triangle);
        let (x, y) = ((i as u32 % 3) * thumb_w, title_h + panel + (i as u32 / 3) * (thumb_h + cam_title) + cam_title);
        image::imageops::overlay(&mut canvas, &t, x as i64, y as i64);
    }
    let classes = shown_classes(&[gt, pred]);
    draw_on(&mut canvas, |root| {
        let title = format!("sample {} — mIoU {miou:.2}", info.token);
        root.draw(&Text::new(title, (10, 10), (FAMILY, 20).into_font().style(FontStyle::Bold))).map_err(plot_err)?;
        let band = root.margin(title_h as i32, 0, 0, 0);
        let (left, rest) = band.split_horizontally(panel);
        let (right, side) = rest.split_horizontally(panel);
        let left = left.shrink((0, 0), (panel, panel));
        let right = right.shrink((0, 0), (panel, panel));
        draw_bev_chart(&left, "ground truth", gt, gt)?;
        draw_bev_chart(&right, "prediction", pred, gt)?;
        draw_legend(&side, &classes, 12, 8)?;
        side.draw(&Text::new("dim: outside the", (12, panel as i32 - 52), (FAMILY, 12))).map_err(plot_err)?;
        side.draw(&Text::new("camera mask (not scored)", (12, panel as i32 - 36), (FAMILY, 12))).map_err(plot_err)?;
        for (i, _) in cams.iter().enumerate() {
            let name = CAMERA_NAMES.get(i).copied().unwrap_or("camera");
            let (x, y) = ((i as u32 % 3) * thumb_w + 4, title_h + panel + (i as u32 / 3) * (thumb_h + cam_title) + 3);
            root.draw(&Text::new(name, (x as i32, y as i32), (FAMILY, 14))).map_err(plot_err)?;
        }
        Ok(())
    })?;
    if let Some(d) = out.parent() {
        std::fs::create_dir_all(d)?;
    }
    canvas.save(out).with_context(|| format!("cannot write {}", out.display()))
}

/// A run's `metrics.jsonl` as the training curve: loss per iteration (the raw values and a
/// smoothed line over them, an exponential moving average with the weight of TensorBoard's
/// default 0.6 scaled to the run's length) on the left axis, the learning rate on a second
/// axis on the right.
pub fn plot_losses(metrics: &Path, out: &Path) -> Result<()> {
    let text = std::fs::read_to_string(metrics).with_context(|| format!("cannot read {}", metrics.display()))?;
    let mut points = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let v: serde_json::Value = serde_json::from_str(line).with_context(|| format!("{} line {}: not JSON", metrics.display(), n + 1))?;
        let field = |k: &str| v.get(k).and_then(|x| x.as_f64());
        match (field("iter"), field("loss"), field("lr")) {
            (Some(i), Some(l), Some(r)) if l.is_finite() && r.is_finite() => points.push((i, l, r)),
            _ => anyhow::bail!("{} line {}: no finite iter, loss and lr", metrics.display(), n + 1),
        }
    }
    if points.is_empty() {
        anyhow::bail!("{} holds no iteration to plot", metrics.display());
    }
    let smooth = smoothed(&points.iter().map(|p| p.1).collect::<Vec<_>>());
    let (x0, x1) = (points[0].0, points[points.len() - 1].0.max(points[0].0 + 1.0));
    let (lo, hi) = points.iter().fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
    let pad = ((hi - lo) * 0.05).max(1e-6);
    let lr_hi = points.iter().fold(0f64, |a, p| a.max(p.2)).max(1e-12) * 1.1;
    let (w, h) = (900u32, 480u32);
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let run = metrics.parent().and_then(|p| p.file_name()).map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    draw_on(&mut img, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(format!("training curve of {run}"), (FAMILY, 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .right_y_label_area_size(70)
            .build_cartesian_2d(x0..x1, (lo - pad)..(hi + pad))
            .map_err(plot_err)?
            .set_secondary_coord(x0..x1, 0.0..lr_hi);
        chart
            .configure_mesh()
            .x_desc("iteration")
            .y_desc("loss")
            .x_label_formatter(&|v| format!("{v:.0}"))
            .label_style((FAMILY, 13))
            .axis_desc_style((FAMILY, 15))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(plot_err)?;
        chart
            .configure_secondary_axes()
            .y_desc("learning rate")
            .label_style((FAMILY, 13))
            .axis_desc_style((FAMILY, 15))
            .y_label_formatter(&|v| format!("{v:.1e}"))
            .draw()
            .map_err(plot_err)?;
        let raw = RGBColor(150, 180, 235);
        let blue = RGBColor(20, 60, 200);
        let orange = RGBColor(230, 120, 20);
        chart
            .draw_series(LineSeries::new(points.iter().map(|p| (p.0, p.1)), raw.stroke_width(1)))
            .map_err(plot_err)?
            .label("loss")
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], raw.stroke_width(2)));
        chart
            .draw_series(LineSeries::new(points.iter().zip(&smooth).map(|(p, &s)| (p.0, s)), blue.stroke_width(3)))
            .map_err(plot_err)?
            .label("loss, smoothed")
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], blue.stroke_width(3)));
        chart
            .draw_secondary_series(LineSeries::new(points.iter().map(|p| (p.0, p.2)), orange.stroke_width(2)))
            .map_err(plot_err)?
            .label("learning rate (right axis)")
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], orange.stroke_width(2)));
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font((FAMILY, 14))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(plot_err)?;
        Ok(())
    })?;
    if let Some(d) = out.parent() {
        std::fs::create_dir_all(d)?;
    }
    img.save(out).with_context(|| format!("cannot write {}", out.display()))
}

/// An exponential moving average, debiased at the start as TensorBoard smooths, with a weight
/// that keeps about 1/20 of the run in its window.
pub fn smoothed(v: &[f64]) -> Vec<f64> {
    let weight = (1.0 - 20.0 / v.len().max(1) as f64).clamp(0.0, 0.98);
    let (mut avg, mut norm) = (0.0, 0.0);
    v.iter()
        .map(|&x| {
            avg = avg * weight + x * (1.0 - weight);
            norm = norm * weight + (1.0 - weight);
            if norm > 0.0 {
                avg / norm
            } else {
                x
            }
        })
        .collect()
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
/// left out, as the metric ignores them), titled (`title`: the sample) with the sample's mIoU,
/// and a legend of the classes shown.
pub fn render_oblique(gt: &Occ3dLabels, pred: &Occ3dLabels, title: &str, out: &Path) -> Result<()> {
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
    let (gt_shown, pred_shown) = (masked(gt), masked(pred));
    let (a, b) = (oblique_view(&gt_shown, px), oblique_view(&pred_shown, px));
    let (title_h, legend_w) = (64u32, 210u32);
    let classes = shown_classes(&[&gt_shown, &pred_shown]);
    let legend_h = 40 + 20 * classes.len() as u32;
    let body_h = a.height().max(b.height()).max(legend_h);
    let mut canvas = RgbImage::from_pixel(a.width() + b.width() + 8 + legend_w, title_h + body_h, Rgb([255, 255, 255]));
    image::imageops::overlay(&mut canvas, &a, 0, title_h as i64);
    image::imageops::overlay(&mut canvas, &b, (a.width() + 8) as i64, title_h as i64);
    let miou = sample_miou(gt, pred)?;
    draw_on(&mut canvas, |root| {
        let bold = (FAMILY, 20).into_font().style(FontStyle::Bold);
        root.draw(&Text::new(format!("{title} — mIoU {miou:.2} (camera-visible voxels)"), (10, 8), bold)).map_err(plot_err)?;
        root.draw(&Text::new("ground truth", (10, 38), (FAMILY, 18))).map_err(plot_err)?;
        root.draw(&Text::new("prediction", (a.width() as i32 + 18, 38), (FAMILY, 18))).map_err(plot_err)?;
        draw_legend(root, &classes, (a.width() + b.width() + 16) as i32, title_h as i32)
    })?;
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
        render_sample(&info, &gt, &pred, &out.join(format!("{token}_bev.png")))?;
        render_oblique(&gt, &pred, &format!("sample {token}"), &out.join(format!("{token}_3d.png")))?;
        n += 1;
    }
    if n == 0 {
        anyhow::bail!(
            "{} holds no prediction (<token>/pred.npz) for any sample of the {split} split of {}: predictions of another dataset or split?",
            predictions.display(),
            data.display()
        );
    }
    if let Some(run) = run {
        plot_losses(&run.join("metrics.jsonl"), &out.join("training_curve.png"))?;
    }
    Ok(n)
}
