//! The 4D-stereo cost volume (`DepthNet.calculate_cost_volumn` and `gen_grid`; fixtures-4d
//! README §2): the previous frame's stereo feature is warped into the current camera at every
//! depth bin and compared with the current feature by a group-wise L1 distance.
//!
//! It runs under `no_grad` in the authors' code and depends on the images only through the two
//! features, so one plain implementation serves both graphs (like `geometry`): the sampling
//! positions depend only on the calibration, so they are computed once per calibration in f64
//! ([`StereoPlan`]; the README checks that f32 and f64 grids give the same `invalid` mask, with
//! a 15× margin), and [`cost_volume`] then only gathers and sums.
//!
//! Quirks kept exactly:
//! - `grid_sample(bilinear, zeros, align_corners=True)` weights and tap order (nw, ne, sw, se);
//! - `invalid` is the warped value of channel `4·(C/4 − 1)` (the first of the last group)
//!   being **exactly zero**, not an out-of-bounds test: such samples get `+bias` (5) before the
//!   softmax;
//! - a point behind the adjacent camera (`z < 1e-3`) samples at grid `(−2, −2)`, off the map;
//! - channels past `4·(C/4)` are ignored.
use crate::geometry::{invert3, mat3_mul, mat3_vec, Mat3, Mat4};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("stereo cost volume: {0}")]
pub struct StereoError(pub String);

type Result<T> = std::result::Result<T, StereoError>;

/// Channels per group of the L1 cost.
pub const GROUP: usize = 4;

/// The bilinear taps of every sample of one frame's cost volume.
#[derive(Debug, Clone, PartialEq)]
pub struct StereoPlan {
    /// Cameras (`B·N`, batch-major).
    pub cameras: usize,
    /// Depth bins and the stereo map size.
    pub depth: usize,
    pub h: usize,
    pub w: usize,
    /// `grid[cam][d·h + y][x]` in `grid_sample`'s normalised coordinates (f32, as the reference).
    pub grid: Vec<[f32; 2]>,
    /// Per sample, the four taps `(pixel of the h × w map, weight)`; a tap outside the map has
    /// weight 0 (and pixel 0), as `grid_sample`'s zero padding.
    pub taps: Vec<[(u32, f32); 4]>,
}

/// The calibration of one frame against its adjacent one, per sample `b` and camera `n`.
pub struct StereoCalibration<'a> {
    /// `curr2adjsensor`: current camera → the same camera of the adjacent frame.
    pub k2s: &'a [Vec<Mat4>],
    pub intrins: &'a [Vec<Mat3>],
    pub post_rots: &'a [Vec<Mat3>],
    pub post_trans: &'a [Vec<[f64; 3]>],
}

/// The view transformer's `cv_frustum`: `(u, v, d)` for `d` in `depths`, `v` in
/// `linspace(0, H_in − 1, h)`, `u` in `linspace(0, W_in − 1, w)` (row-major `[d][v][u]`).
pub fn frustum(depths: &[f64], input_size: [usize; 2], h: usize, w: usize) -> Vec<[f64; 3]> {
    let lin = |n: usize, end: f64| -> Vec<f64> {
        if n <= 1 {
            vec![0.0]
        } else {
            // torch.linspace in f32.
            (0..n).map(|i| (end as f32 * (i as f32 / (n - 1) as f32)) as f64).collect()
        }
    };
    let us = lin(w, (input_size[1] - 1) as f64);
    let vs = lin(h, (input_size[0] - 1) as f64);
    let mut out = Vec::with_capacity(depths.len() * h * w);
    for &d in depths {
        for &v in &vs {
            for &u in &us {
                out.push([u, v, d as f32 as f64]);
            }
        }
    }
    out
}

impl StereoPlan {
    /// `gen_grid` then the bilinear taps: `frustum` is `[d][y][x]` of `depth × h × w` points
    /// (see [`frustum`]), the image the features came from is `4h × 4w`.
    pub fn new(calib: &StereoCalibration, frustum: &[[f64; 3]], depth: usize, h: usize, w: usize) -> Result<Self> {
        if frustum.len() != depth * h * w || depth == 0 || h == 0 || w == 0 {
            return Err(StereoError(format!("frustum of {} points for {depth} × {h} × {w}", frustum.len())));
        }
        let b = calib.k2s.len();
        let n = calib.k2s.first().map_or(0, |r| r.len());
        let rows_ok = |len: usize, rows: &dyn Fn(usize) -> usize| len == b && (0..b).all(|i| rows(i) == n);
        if !rows_ok(calib.intrins.len(), &|i| calib.intrins[i].len())
            || !rows_ok(calib.post_rots.len(), &|i| calib.post_rots[i].len())
            || !rows_ok(calib.post_trans.len(), &|i| calib.post_trans[i].len())
            || !rows_ok(calib.k2s.len(), &|i| calib.k2s[i].len())
        {
            return Err(StereoError("the calibration arrays disagree on samples × cameras".into()));
        }
        let (hi, wi) = ((4 * h) as f64, (4 * w) as f64);
        // Cameras in parallel: each is a few million f64 projections at full size.
        use rayon::prelude::*;
        let per_camera: Vec<Result<Vec<[f32; 2]>>> = (0..b * n)
            .into_par_iter()
            .map(|cam| {
                let (bi, ni) = (cam / n, cam % n);
                let k = &calib.intrins[bi][ni];
                let pr = &calib.post_rots[bi][ni];
                let pt = calib.post_trans[bi][ni];
                let s = &calib.k2s[bi][ni];
                let singular = |what: &str| StereoError(format!("{what} of sample {bi} camera {ni} is singular"));
                let inv_pr = invert3(pr).ok_or_else(|| singular("post_rot"))?;
                let inv_k = invert3(k).ok_or_else(|| singular("the intrinsic matrix"))?;
                let rot: Mat3 = [0, 1, 2].map(|i| [s[i][0], s[i][1], s[i][2]]);
                let combine = mat3_mul(&rot, &inv_k);
                Ok(frustum
                    .iter()
                    .map(|f| {
                        let p = mat3_vec(&inv_pr, [f[0] - pt[0], f[1] - pt[1], f[2] - pt[2]]);
                        let p = [p[0] * p[2], p[1] * p[2], p[2]];
                        let p = mat3_vec(&combine, p);
                        let p = [p[0] + s[0][3], p[1] + s[1][3], p[2] + s[2][3]];
                        let behind = p[2] < 1e-3;
                        let p = mat3_vec(k, p);
                        let uv = [p[0] / p[2], p[1] / p[2]];
                        let uv = [pr[0][0] * uv[0] + pr[0][1] * uv[1] + pt[0], pr[1][0] * uv[0] + pr[1][1] * uv[1] + pt[1]];
                        let g = if behind { [-2.0, -2.0] } else { [uv[0] / (wi - 1.0) * 2.0 - 1.0, uv[1] / (hi - 1.0) * 2.0 - 1.0] };
                        g.map(|v| v as f32)
                    })
                    .collect())
            })
            .collect();
        let mut grid = Vec::with_capacity(b * n * depth * h * w);
        for cam in per_camera {
            grid.extend(cam?);
        }
        let taps = grid.par_iter().map(|g| bilinear_taps(g, h, w)).collect();
        Ok(Self { cameras: b * n, depth, h, w, grid, taps })
    }
}

/// `grid_sample`'s source position and four weighted taps, in f32 as PyTorch computes them
/// (`align_corners=True`: `((g + 1) / 2)·(size − 1)`).
fn bilinear_taps(g: &[f32; 2], h: usize, w: usize) -> [(u32, f32); 4] {
    let ix = ((g[0] + 1.0) / 2.0) * (w as f32 - 1.0);
    let iy = ((g[1] + 1.0) / 2.0) * (h as f32 - 1.0);
    if !(ix.is_finite() && iy.is_finite()) {
        return [(0, 0.0); 4];
    }
    let (x0, y0) = (ix.floor(), iy.floor());
    let (x1, y1) = (x0 + 1.0, y0 + 1.0);
    let weights = [(x1 - ix) * (y1 - iy), (ix - x0) * (y1 - iy), (x1 - ix) * (iy - y0), (ix - x0) * (iy - y0)];
    let corners = [(x0, y0), (x1, y0), (x0, y1), (x1, y1)];
    let mut taps = [(0u32, 0.0f32); 4];
    for (t, (&(x, y), &wt)) in taps.iter_mut().zip(corners.iter().zip(&weights)) {
        if x >= 0.0 && y >= 0.0 && x < w as f32 && y < h as f32 {
            *t = ((y as usize * w + x as usize) as u32, wt);
        }
    }
    taps
}

/// What [`cost_volume`] computes; the intermediates are kept on request (the unit fixture).
#[derive(Debug, Clone, Default)]
pub struct CostVolume {
    /// `softmax(−(cost + bias·invalid))` over depth, `(B·N, D, h, w)`.
    pub cost_volume: Vec<f32>,
    /// The L1 cost before the bias.
    pub cost_l1: Vec<f32>,
    pub invalid: Vec<bool>,
    /// The warped previous feature `(B·N, C, D·h, w)` (only with `keep_warped`).
    pub warped_prev: Vec<f32>,
}

/// The cost volume of `curr` against the adjacent frame's `prev`, both `(B·N, C, h, w)` f32
/// (NCHW, batch-major cameras), along `plan`. Cameras run in parallel.
pub fn cost_volume(plan: &StereoPlan, prev: &[f32], curr: &[f32], channels: usize, bias: f32, keep_warped: bool) -> Result<CostVolume> {
    cost_volume_in::<false>(plan, prev, curr, channels, bias, keep_warped)
}

/// [`cost_volume`] on NHWC features `(B·N, h, w, C)` (the engine's layout), returning the
/// cost volume NHWC too, `(B·N, h, w, D)`: the same sums in the same order.
pub fn cost_volume_nhwc(plan: &StereoPlan, prev: &[f32], curr: &[f32], channels: usize, bias: f32) -> Result<Vec<f32>> {
    let cv = cost_volume_in::<true>(plan, prev, curr, channels, bias, false)?;
    let (d, plane) = (plan.depth, plan.h * plan.w);
    let mut out = vec![0.0f32; cv.cost_volume.len()];
    for (cam, src) in cv.cost_volume.chunks(d * plane).enumerate() {
        let dst = &mut out[cam * d * plane..(cam + 1) * d * plane];
        for k in 0..d {
            for p in 0..plane {
                dst[p * d + k] = src[k * plane + p];
            }
        }
    }
    Ok(out)
}

fn cost_volume_in<const NHWC: bool>(
    plan: &StereoPlan,
    prev: &[f32],
    curr: &[f32],
    channels: usize,
    bias: f32,
    keep_warped: bool,
) -> Result<CostVolume> {
    use rayon::prelude::*;
    let (cams, d, h, w) = (plan.cameras, plan.depth, plan.h, plan.w);
    let plane = h * w;
    if prev.len() != cams * channels * plane || curr.len() != prev.len() {
        return Err(StereoError(format!(
            "features of {} / {} values for {cams} cameras × {channels} channels × {h} × {w}",
            prev.len(),
            curr.len()
        )));
    }
    let groups = channels / GROUP;
    if groups == 0 {
        return Err(StereoError(format!("{channels} stereo channels: at least {GROUP} are needed")));
    }
    let test_channel = GROUP * (groups - 1);
    let per_cam = d * plane;
    let mut out = CostVolume {
        cost_volume: vec![0.0; cams * per_cam],
        cost_l1: vec![0.0; cams * per_cam],
        invalid: vec![false; cams * per_cam],
        warped_prev: if keep_warped { vec![0.0; cams * channels * per_cam] } else { Vec::new() },
    };
    let warped_chunk = if keep_warped { channels * per_cam } else { 0 };
    let mut warped_chunks: Vec<&mut [f32]> =
        if keep_warped { out.warped_prev.chunks_mut(warped_chunk).collect() } else { (0..cams).map(|_| &mut [][..]).collect() };
    out.cost_volume
        .par_chunks_mut(per_cam)
        .zip(out.cost_l1.par_chunks_mut(per_cam))
        .zip(out.invalid.par_chunks_mut(per_cam))
        .zip(warped_chunks.par_iter_mut())
        .enumerate()
        .for_each(|(cam, (((cv, l1), inv), warped))| {
            let prev = &prev[cam * channels * plane..(cam + 1) * channels * plane];
            let curr = &curr[cam * channels * plane..(cam + 1) * channels * plane];
            let taps = &plan.taps[cam * per_cam..(cam + 1) * per_cam];
            // Element (channel c, pixel i) of a camera's feature in either layout.
            let at = |f: &[f32], c: usize, i: usize| if NHWC { f[i * channels + c] } else { f[c * plane + i] };
            let sample = |c: usize, t: &[(u32, f32); 4]| -> f32 {
                // nw, ne, sw, se in grid_sample's order; off-map taps weigh 0.
                t.iter().fold(0.0f32, |acc, &(i, wt)| acc + at(prev, c, i as usize) * wt)
            };
            if NHWC && warped.is_empty() {
                // NHWC: each tap is a contiguous channel row, so the warped feature is four
                // axpys over the channels and the L1 cost a row operation; per channel the
                // same sums in the same order as below, so the same bits.
                let mut wv = vec![0.0f32; channels];
                let mut sums = vec![0.0f32; groups];
                for (s, t) in taps.iter().enumerate() {
                    let (y, x) = ((s / w) % h, s % w);
                    wv.fill(0.0);
                    for &(i, wt) in t {
                        let row = &prev[i as usize * channels..(i as usize + 1) * channels];
                        for (a, &p) in wv.iter_mut().zip(row) {
                            *a += p * wt;
                        }
                    }
                    inv[s] = wv[test_channel] == 0.0;
                    let crow = &curr[(y * w + x) * channels..(y * w + x + 1) * channels];
                    for ((g, c4), w4) in sums.iter_mut().zip(crow.chunks_exact(GROUP)).zip(wv.chunks_exact(GROUP)) {
                        *g = (((c4[0] - w4[0]).abs() + (c4[1] - w4[1]).abs()) + (c4[2] - w4[2]).abs()) + (c4[3] - w4[3]).abs();
                    }
                    l1[s] = sums.iter().fold(0.0f32, |acc, &g| acc + g);
                }
            } else {
                for (s, t) in taps.iter().enumerate() {
                    let (y, x) = ((s / w) % h, s % w);
                    let mut cost = 0.0f32;
                    for g in 0..groups {
                        let mut group = 0.0f32;
                        for c in g * GROUP..(g + 1) * GROUP {
                            let v = sample(c, t);
                            if !warped.is_empty() {
                                warped[c * per_cam + s] = v;
                            }
                            if c == test_channel {
                                inv[s] = v == 0.0;
                            }
                            group += (at(curr, c, y * w + x) - v).abs();
                        }
                        cost += group;
                    }
                    l1[s] = cost;
                }
            }
            // −(cost + bias·invalid), softmax over depth per pixel.
            for p in 0..plane {
                let z = |k: usize| -(l1[k * plane + p] + if inv[k * plane + p] { bias } else { 0.0 });
                let m = (0..d).map(z).fold(f32::NEG_INFINITY, f32::max);
                let mut sum = 0.0f32;
                for k in 0..d {
                    let e = (z(k) - m).exp();
                    cv[k * plane + p] = e;
                    sum += e;
                }
                for k in 0..d {
                    cv[k * plane + p] /= sum;
                }
            }
        });
    Ok(out)
}
