//! The image pipeline of `PrepareImageInputs` (spec §3.2): resize (PIL bicubic), crop, optional
//! horizontal flip, rotation about the image centre, then mmcv normalisation in the **BGR**
//! channel order the reference network sees; with the `post_rot` / `post_tran` that map source
//! pixels to network-input pixels (`input_px = post_rot · src_px + post_tran`). Also the BEV
//! augmentation (x/y flips of points and labels).
use crate::error::{DataError, Result};
use crate::geometry::Mat3;
use crate::occ3d::Occ3dLabels;
use image::imageops::FilterType;
use image::RgbImage;
use std::path::Path;

pub const MEAN: [f32; 3] = [123.675, 116.28, 103.53];
pub const STD: [f32; 3] = [58.395, 57.12, 57.375];

/// One camera's augmentation (BEVDet's `sample_augmentation`).
#[derive(Debug, Clone, PartialEq)]
pub struct ImageAug {
    pub resize: f64,
    /// (W, H) after resizing.
    pub resize_dims: (u32, u32),
    /// (x0, y0, x1, y1) in the resized image.
    pub crop: (i64, i64, i64, i64),
    pub flip: bool,
    /// Degrees, counter-clockwise as PIL's `rotate`.
    pub rotate: f64,
}

/// Training-time jitter ranges (spec §3.2).
#[derive(Debug, Clone, PartialEq)]
pub struct AugConfig {
    /// (H, W) of the network input.
    pub input_size: (u32, u32),
    pub resize_range: (f64, f64),
    pub rot_range: (f64, f64),
    pub flip: bool,
    pub crop_h: (f64, f64),
}

impl AugConfig {
    pub fn nuscenes(input_size: (u32, u32)) -> Self {
        Self { input_size, resize_range: (-0.06, 0.11), rot_range: (-5.4, 5.4), flip: true, crop_h: (0.0, 0.0) }
    }

    /// Test mode: resize to the input width, bottom crop, centred in width, no flip or rotation.
    pub fn test_aug(&self, src_w: u32, src_h: u32) -> ImageAug {
        let resize = self.input_size.1 as f64 / src_w as f64;
        self.aug_with(src_w, src_h, resize, 1.0 - (self.crop_h.0 + self.crop_h.1) / 2.0, None, false, 0.0)
    }

    /// Train mode, from uniform samples `u` in [0, 1): resize jitter, crop height, crop x,
    /// flip coin, rotation.
    pub fn train_aug(&self, src_w: u32, src_h: u32, u: [f64; 5]) -> ImageAug {
        let resize = self.input_size.1 as f64 / src_w as f64 + self.resize_range.0 + u[0] * (self.resize_range.1 - self.resize_range.0);
        let crop_frac = 1.0 - (self.crop_h.0 + u[1] * (self.crop_h.1 - self.crop_h.0));
        let flip = self.flip && u[3] < 0.5;
        let rotate = self.rot_range.0 + u[4] * (self.rot_range.1 - self.rot_range.0);
        self.aug_with(src_w, src_h, resize, crop_frac, Some(u[2]), flip, rotate)
    }

    #[allow(clippy::too_many_arguments)]
    fn aug_with(&self, src_w: u32, src_h: u32, resize: f64, crop_frac: f64, crop_u: Option<f64>, flip: bool, rotate: f64) -> ImageAug {
        let (fh, fw) = self.input_size;
        let (nw, nh) = ((src_w as f64 * resize) as i64, (src_h as f64 * resize) as i64);
        let crop_h = (crop_frac * nh as f64) as i64 - fh as i64;
        let crop_w = match crop_u {
            Some(u) => (u * (nw - fw as i64).max(0) as f64) as i64,
            None => (nw - fw as i64).max(0) / 2,
        };
        ImageAug {
            resize,
            resize_dims: (nw as u32, nh as u32),
            crop: (crop_w, crop_h, crop_w + fw as i64, crop_h + fh as i64),
            flip,
            rotate,
        }
    }
}

impl ImageAug {
    /// `(post_rot, post_tran)` as BEVDet's `img_transform` accumulates them.
    pub fn post_transform(&self) -> (Mat3, [f64; 3]) {
        let mut rot = [[self.resize, 0.0], [0.0, self.resize]];
        let mut tran = [-(self.crop.0 as f64), -(self.crop.1 as f64)];
        let apply = |a: [[f64; 2]; 2], rot: [[f64; 2]; 2], tran: [f64; 2], b: [f64; 2]| {
            let r = [
                [a[0][0] * rot[0][0] + a[0][1] * rot[1][0], a[0][0] * rot[0][1] + a[0][1] * rot[1][1]],
                [a[1][0] * rot[0][0] + a[1][1] * rot[1][0], a[1][0] * rot[0][1] + a[1][1] * rot[1][1]],
            ];
            let t = [a[0][0] * tran[0] + a[0][1] * tran[1] + b[0], a[1][0] * tran[0] + a[1][1] * tran[1] + b[1]];
            (r, t)
        };
        let (cw, ch) = ((self.crop.2 - self.crop.0) as f64, (self.crop.3 - self.crop.1) as f64);
        if self.flip {
            (rot, tran) = apply([[-1.0, 0.0], [0.0, 1.0]], rot, tran, [cw, 0.0]);
        }
        let h = self.rotate.to_radians();
        let a = [[h.cos(), h.sin()], [-h.sin(), h.cos()]];
        let c = [cw / 2.0, ch / 2.0];
        let b = [-(a[0][0] * c[0] + a[0][1] * c[1]) + c[0], -(a[1][0] * c[0] + a[1][1] * c[1]) + c[1]];
        (rot, tran) = apply(a, rot, tran, b);
        ([[rot[0][0], rot[0][1], 0.0], [rot[1][0], rot[1][1], 0.0], [0.0, 0.0, 1.0]], [tran[0], tran[1], 0.0])
    }

    /// Applies the augmentation to a source image: the network-input image (W×H of the crop).
    pub fn apply(&self, src: &RgbImage) -> RgbImage {
        let resized = image::imageops::resize(src, self.resize_dims.0, self.resize_dims.1, FilterType::CatmullRom);
        let (x0, y0, x1, y1) = self.crop;
        let (w, h) = ((x1 - x0) as u32, (y1 - y0) as u32);
        // Forward map crop→flip→rotate, sampled by its inverse with nearest neighbour (PIL's
        // rotate default) and zeros outside, as PIL's crop and rotate fill.
        let hrad = self.rotate.to_radians();
        let a = [[hrad.cos(), hrad.sin()], [-hrad.sin(), hrad.cos()]];
        let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
        let mut out = RgbImage::new(w, h);
        for (ox, oy, px) in out.enumerate_pixels_mut() {
            // Undo the rotation about the centre (A is orthonormal: A⁻¹ = Aᵀ).
            let (dx, dy) = (ox as f64 + 0.5 - cx, oy as f64 + 0.5 - cy);
            let (mut ux, uy) = (a[0][0] * dx + a[1][0] * dy + cx, a[0][1] * dx + a[1][1] * dy + cy);
            if self.flip {
                ux = w as f64 - ux;
            }
            let (sx, sy) = ((ux.floor() as i64) + x0, (uy.floor() as i64) + y0);
            if sx >= 0 && sy >= 0 && (sx as u32) < resized.width() && (sy as u32) < resized.height() {
                *px = *resized.get_pixel(sx as u32, sy as u32);
            }
        }
        out
    }
}

/// mmcv `imnormalize(to_rgb=True)` on an RGB image: CHW f32 in B, G, R order, each channel
/// normalised with MEAN/STD in that order (the quirk of spec §3.2).
pub fn normalize_bgr(img: &RgbImage) -> Vec<f32> {
    let (w, h) = img.dimensions();
    let n = (w * h) as usize;
    let mut out = vec![0.0f32; 3 * n];
    for (i, px) in img.pixels().enumerate() {
        for c in 0..3 {
            // Channel c of the output is RGB channel 2 − c.
            out[c * n + i] = (px.0[2 - c] as f32 - MEAN[c]) / STD[c];
        }
    }
    out
}

/// Decodes a camera image, naming the file on failure. With `expected` (width, height, from
/// `sample_data`), the header is checked first, so that an image of another size (whose
/// intrinsics would not apply) or a header claiming a huge size is refused before decoding.
pub fn load_image_sized(path: &Path, expected: Option<(u32, u32)>) -> Result<RgbImage> {
    let bad = |reason: String| DataError::Image { path: path.to_path_buf(), reason };
    if !path.is_file() {
        return Err(bad("file not found".into()));
    }
    if let Some((w, h)) = expected {
        let found = image::image_dimensions(path).map_err(|source| DataError::ImageCodec { path: path.to_path_buf(), source })?;
        if found != (w, h) {
            return Err(bad(format!("the image is {}×{}, sample_data records {w}×{h}", found.0, found.1)));
        }
    }
    let bytes = std::fs::read(path).map_err(|e| bad(format!("cannot read: {e}")))?;
    check_jpeg_complete(&bytes).map_err(bad)?;
    let format = image::guess_format(&bytes).map_err(|source| DataError::ImageCodec { path: path.to_path_buf(), source })?;
    image::load_from_memory_with_format(&bytes, format)
        .map(|i| i.to_rgb8())
        .map_err(|source| DataError::ImageCodec { path: path.to_path_buf(), source })
}

/// A JPEG (starts with SOI, `FF D8`) must end with its end-of-image marker (`FF D9`, trailing
/// zero padding allowed): the decoder fills a truncated file's missing rows with grey without
/// a word, and a network would then train or be scored on half a picture.
pub fn check_jpeg_complete(bytes: &[u8]) -> std::result::Result<(), String> {
    if !bytes.starts_with(&[0xFF, 0xD8]) {
        return Ok(());
    }
    let end = bytes.iter().rposition(|&b| b != 0x00).map_or(0, |i| i + 1);
    if end < 4 || !bytes[..end].ends_with(&[0xFF, 0xD9]) {
        return Err(format!("a truncated JPEG ({} bytes, no end-of-image marker)", bytes.len()));
    }
    Ok(())
}

/// Decodes a camera image, naming the file on failure.
pub fn load_image(path: &Path) -> Result<RgbImage> {
    load_image_sized(path, None)
}

/// BEV augmentation: flips of the key-ego x / y axes (spec §3.2), applied to points through
/// `bda` and to the labels along dim 0 / dim 1.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BevAug {
    pub flip_dx: bool,
    pub flip_dy: bool,
}

impl BevAug {
    pub fn matrix(&self) -> Mat3 {
        let sx = if self.flip_dx { -1.0 } else { 1.0 };
        let sy = if self.flip_dy { -1.0 } else { 1.0 };
        [[sx, 0.0, 0.0], [0.0, sy, 0.0], [0.0, 0.0, 1.0]]
    }

    pub fn apply_labels(&self, labels: &Occ3dLabels) -> Occ3dLabels {
        if !self.flip_dx && !self.flip_dy {
            return labels.clone();
        }
        let [dx, dy, dz] = labels.dims;
        let mut out = labels.clone();
        for x in 0..dx {
            for y in 0..dy {
                let sx = if self.flip_dx { dx - 1 - x } else { x };
                let sy = if self.flip_dy { dy - 1 - y } else { y };
                for z in 0..dz {
                    let (d, s) = (labels.index(x, y, z), labels.index(sx, sy, z));
                    out.semantics[d] = labels.semantics[s];
                    out.mask_lidar[d] = labels.mask_lidar[s];
                    out.mask_camera[d] = labels.mask_camera[s];
                }
            }
        }
        out
    }
}
