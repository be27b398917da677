//! Every number of a network config checked before anything is built or allocated, each
//! refusal naming the field and its value. The limits are far above any network of the paper
//! (full size: 6 × 256 × 704 images, a 200 × 200 × 16 grid, 88 depth bins, 640 channels) and
//! far below what would exhaust a machine, so that a typo gives an error instead of a panic,
//! a hang or a multi-terabyte allocation.
use super::config::{ModelConfig, Slot};
use crate::error::{NnError, Result};

/// Largest channel count of any layer.
pub const MAX_CHANNELS: usize = 8192;
/// Largest image side.
pub const MAX_IMAGE_SIDE: usize = 8192;
/// Largest number of BEV cells along x or y.
pub const MAX_CELLS: usize = 2048;
/// Largest number of depth bins.
pub const MAX_DEPTH_BINS: usize = 1024;
/// Largest number of z cells of the output (`Dz`).
pub const MAX_DZ: usize = 256;
/// Largest element count of one activation (BEV features, frustum): 2^31.
pub const MAX_ELEMENTS: u128 = 1 << 31;
/// Occ3D's classes: 17 semantic + free (spec §4); the loss and the metric need exactly these.
pub const OCC3D_CLASSES: usize = 18;

fn bad<T>(field: &str, msg: impl std::fmt::Display) -> Result<T> {
    Err(NnError::Config(format!("{field}: {msg}")))
}

fn channels(field: &str, v: usize) -> Result<usize> {
    if v == 0 || v > MAX_CHANNELS {
        return bad(field, format!("{v} channels; expected 1 to {MAX_CHANNELS}"));
    }
    Ok(v)
}

/// Cells of one axis `[min, max, step]`: finite, `min < max`, `step > 0`, and a sane count.
fn axis(field: &str, a: [f64; 3], max_cells: usize) -> Result<usize> {
    let [lo, hi, step] = a;
    if !(lo.is_finite() && hi.is_finite() && step.is_finite()) {
        return bad(field, format!("{a:?} is not finite"));
    }
    if lo >= hi {
        return bad(field, format!("{a:?}: the lower bound must be below the upper one"));
    }
    if step <= 0.0 {
        return bad(field, format!("{a:?}: the step must be positive"));
    }
    let n = ((hi - lo) / step).round();
    if n < 1.0 || n > max_cells as f64 {
        return bad(field, format!("{a:?} gives {n} cells; expected 1 to {max_cells}"));
    }
    Ok(n as usize)
}

fn flag(field: &str, v: Option<bool>, expected: bool, why: &str) -> Result<()> {
    match v {
        Some(x) if x != expected => bad(field, format!("{x} is not supported ({why}); use {expected} or leave it out")),
        _ => Ok(()),
    }
}

impl ModelConfig {
    /// Checks every field; the first problem is returned, naming the field and the value.
    pub fn validate(&self) -> Result<()> {
        let (stereo, detector) = match self.kind.as_deref() {
            None | Some("BEVDetOCC") => (false, false),
            Some("BEVStereo4DOCC") => (true, false),
            Some("BEVDet") => (false, true),
            Some(k) => {
                return bad(
                    "model.type",
                    format!("`{k}`: expected `BEVDetOCC` (single frame), `BEVStereo4DOCC` (4D stereo) or `BEVDet` (the detector)"),
                )
            }
        };
        match (detector, &self.occ_head, &self.pts_bbox_head) {
            (false, Some(_), None) | (true, None, Some(_)) => {}
            (false, None, _) => {
                return bad("model.occ_head", "missing; an occupancy network needs its head (a detector is model.type = \"BEVDet\")")
            }
            (false, Some(_), Some(_)) => return bad("model.pts_bbox_head", "is a detector's head; an occupancy network has occ_head only"),
            (true, Some(_), _) => return bad("model.occ_head", "model.type = \"BEVDet\" is the detector: its head is pts_bbox_head"),
            (true, None, None) => return bad("model.pts_bbox_head", "missing; the detector (model.type = \"BEVDet\") needs its head"),
        }
        if !detector && (self.train_cfg.is_some() || self.test_cfg.is_some()) {
            return bad("model.train_cfg / test_cfg", "are the detector's box settings; an occupancy network has none");
        }
        // Exact class names in every place.
        let b = &self.img_backbone;
        let voxel = self.is_voxel();
        Slot::ImgBackbone.family(&b.kind)?;
        Slot::ImgNeck.family(&self.img_neck.kind)?;
        if voxel {
            // BEVDet-Occ: float 3D parts only (docs/bdc-det-spec.md §5).
            if stereo || detector {
                return bad("img_bev_encoder_backbone.type", "CustomResNet3D is BEVDet-Occ's (model.type = \"BEVDetOCC\")");
            }
            if self.img_bev_encoder_neck.kind != "LSSFPN3D" {
                return bad(
                    "img_bev_encoder_neck.type",
                    format!("`{}`: CustomResNet3D's neck is LSSFPN3D", self.img_bev_encoder_neck.kind),
                );
            }
            if let Some(h) = self.occ_head.as_ref().filter(|h| h.kind != "BEVOCCHead3D") {
                return bad("occ_head.type", format!("`{}`: CustomResNet3D's head is BEVOCCHead3D", h.kind));
            }
        } else {
            Slot::BevBackbone.family(&self.img_bev_encoder_backbone.kind)?;
            Slot::BevNeck.family(&self.img_bev_encoder_neck.kind)?;
            if let Some(h) = &self.occ_head {
                Slot::Head.family(&h.kind)?;
            }
        }
        if let Some(h) = &self.pts_bbox_head {
            Slot::DetHead.family(&h.kind)?;
        }
        let vt_class = if stereo { "LSSViewTransformerBEVStereo" } else { "LSSViewTransformer" };
        if self.img_view_transformer.kind != vt_class {
            return bad(
                "img_view_transformer.type",
                format!(
                    "`{}`: the {} model's view transformer is {vt_class}",
                    self.img_view_transformer.kind,
                    if stereo { "4D" } else { "single-frame" }
                ),
            );
        }
        self.validate_bookkeeping(stereo)?;

        // Image backbone: ResNet-18/34/50 in the pytorch style with four stages.
        if ![18, 34, 50].contains(&b.depth) {
            return bad("img_backbone.depth", format!("{}; expected 18, 34 or 50", b.depth));
        }
        if b.base_channels == 0 || b.base_channels > 1024 {
            return bad("img_backbone.base_channels", format!("{}; expected 1 to 1024", b.base_channels));
        }
        if b.num_stages.is_some_and(|n| n != 4) {
            return bad("img_backbone.num_stages", format!("{}; only 4 stages are supported", b.num_stages.unwrap_or(0)));
        }
        if b.strides.as_ref().is_some_and(|s| s != &[1, 2, 2, 2]) {
            return bad("img_backbone.strides", format!("{:?}; only [1, 2, 2, 2] is supported", b.strides.as_deref().unwrap_or(&[])));
        }
        if b.style.as_deref().is_some_and(|s| s != "pytorch") {
            return bad("img_backbone.style", format!("`{}`; only `pytorch` is supported", b.style.as_deref().unwrap_or("")));
        }
        let all_oi = &b.out_indices;
        if all_oi.is_empty() || all_oi.iter().any(|&i| i > 3) || all_oi.windows(2).any(|w| w[0] >= w[1]) {
            return bad("img_backbone.out_indices", format!("{all_oi:?}; expected increasing stage indices 0 to 3"));
        }
        // The 4D model takes its stereo feature from stage 0 (`layer1`), the neck the rest.
        if stereo && (all_oi.len() < 2 || all_oi[0] != 0) {
            return bad(
                "img_backbone.out_indices",
                format!("{all_oi:?}: the 4D model needs stage 0 (the stereo feature) first, then the neck's stages"),
            );
        }
        let oi = if stereo { &all_oi[1..] } else { &all_oi[..] };
        let expansion = if b.depth >= 50 { 4 } else { 1 };
        let stage_channels: Vec<usize> = oi.iter().map(|&i| (b.base_channels * expansion) << i).collect();
        if stereo && b.base_channels * expansion < crate::net::depthnet::STEREO_GROUP {
            return bad("img_backbone.base_channels", format!("{}: the stereo feature needs at least 4 channels", b.base_channels));
        }

        // Image neck: one output at the first level, fed by the backbone's chosen stages.
        let n = &self.img_neck;
        if n.in_channels != stage_channels {
            return bad("img_neck.in_channels", format!("{:?}, but the backbone's stages {oi:?} give {stage_channels:?}", n.in_channels));
        }
        channels("img_neck.out_channels", n.out_channels)?;
        if n.num_outs.is_some_and(|v| v != 1) || n.start_level.is_some_and(|v| v != 0) || n.out_ids.as_ref().is_some_and(|v| v != &[0]) {
            return bad("img_neck", "only num_outs = 1, start_level = 0, out_ids = [0] are supported");
        }

        // View transformer: the image grid, the depth bins, the BEV grid.
        let v = &self.img_view_transformer;
        if !stereo {
            flag("img_view_transformer.sid", v.sid, false, "spacing-increasing depth is a 4D-stereo option")?;
        }
        if voxel {
            flag("img_view_transformer.collapse_z", v.collapse_z.or(Some(true)), false, "BEVDet-Occ keeps z (a voxel feature)")?;
        } else {
            flag("img_view_transformer.collapse_z", v.collapse_z, true, "the single-frame model collapses z")?;
        }
        let [h, w] = v.input_size;
        if h == 0 || w == 0 || h > MAX_IMAGE_SIDE || w > MAX_IMAGE_SIDE {
            return bad("img_view_transformer.input_size", format!("{:?}; each side must be 1 to {MAX_IMAGE_SIDE}", v.input_size));
        }
        let stride = 1usize << (2 + oi[0]);
        if v.downsample != stride {
            return bad(
                "img_view_transformer.downsample",
                format!("{}, but the image neck's output (backbone stage {}) is at stride {stride}", v.downsample, oi[0]),
            );
        }
        if h % v.downsample != 0 || w % v.downsample != 0 {
            return bad("img_view_transformer.input_size", format!("{:?} is not divisible by downsample = {}", v.input_size, v.downsample));
        }
        // The cost volume is at 1/4 of the image and two stride-2 convs must bring it to the
        // depth net's 1/16.
        if stereo && v.downsample != 16 {
            return bad(
                "img_view_transformer.downsample",
                format!("{}: the 4D model's cost volume needs the neck at stride 16", v.downsample),
            );
        }
        if v.in_channels != n.out_channels {
            return bad("img_view_transformer.in_channels", format!("{}, but the image neck gives {}", v.in_channels, n.out_channels));
        }
        channels("img_view_transformer.out_channels", v.out_channels)?;
        let g = &v.grid_config;
        let nx = axis("grid_config.x", g.x, MAX_CELLS)?;
        let ny = axis("grid_config.y", g.y, MAX_CELLS)?;
        let nz = axis("grid_config.z", g.z, MAX_CELLS)?;
        if nz != 1 && !voxel {
            return bad("grid_config.z", format!("{:?} gives {nz} z cells; the single-frame LSS pools into one BEV plane", g.z));
        }
        let [d0, d1, ds] = g.depth;
        if !(d0.is_finite() && d1.is_finite() && ds.is_finite()) || d0 < 0.0 || d0 >= d1 || ds <= 0.0 {
            return bad("grid_config.depth", format!("{:?}: expected [min ≥ 0, max > min, step > 0]", g.depth));
        }
        let bins = ((d1 - d0) / ds).ceil();
        if !(1.0..=MAX_DEPTH_BINS as f64).contains(&bins) {
            return bad("grid_config.depth", format!("{:?} gives {bins} depth bins; expected 1 to {MAX_DEPTH_BINS}", g.depth));
        }
        // SID spans log((d1 − 1)/d0) over D − 1 steps.
        if v.sid == Some(true) && (d0 <= 0.0 || d1 - 1.0 <= d0 || bins < 2.0) {
            return bad("grid_config.depth", format!("{:?}: SID depth needs min > 0, max − 1 > min and at least 2 bins", g.depth));
        }
        let frustum = 6 * bins as u128 * (h / v.downsample) as u128 * (w / v.downsample) as u128;
        if frustum * (v.out_channels as u128).max(1) > MAX_ELEMENTS * 8 {
            return bad("img_view_transformer", format!("{frustum} frustum points × {} channels is too large", v.out_channels));
        }

        if voxel {
            self.validate_voxel(v.out_channels, [nx, ny, nz])?;
            self.img_backbone_recipe()?;
            self.img_neck_recipe()?;
            return Ok(());
        }
        // BEV encoder: three stride-2 stages, so that the neck's ×4 upsample meets the first.
        let bb = &self.img_bev_encoder_backbone;
        // The 4D model concatenates two frames' pre-processed BEVs.
        let bev_in = if stereo { 2 * self.validate_pre_process(v.out_channels)? } else { v.out_channels };
        if bb.num_c_input != bev_in {
            return bad(
                "img_bev_encoder_backbone.numC_input",
                format!("{}, but the view transformer{} gives {bev_in}", bb.num_c_input, if stereo { " (two frames)" } else { "" }),
            );
        }
        if bb.num_channels.len() != 3 {
            return bad("img_bev_encoder_backbone.num_channels", format!("{:?}; three stages are supported", bb.num_channels));
        }
        for &c in &bb.num_channels {
            channels("img_bev_encoder_backbone.num_channels", c)?;
        }
        if bb.num_layer.len() != 3 || bb.num_layer.iter().any(|&l| l == 0 || l > 64) {
            return bad("img_bev_encoder_backbone.num_layer", format!("{:?}; three stages of 1 to 64 blocks", bb.num_layer));
        }
        if bb.stride != [2, 2, 2] {
            return bad("img_bev_encoder_backbone.stride", format!("{:?}; only [2, 2, 2] is supported (the neck upsamples ×4)", bb.stride));
        }
        if nx % 8 != 0 || ny % 8 != 0 {
            return bad("grid_config", format!("{nx} × {ny} BEV cells; both must be divisible by 8 (three stride-2 stages)"));
        }
        let widest = *bb.num_channels.iter().max().unwrap_or(&1).max(&bb.num_c_input);
        if nx as u128 * ny as u128 * widest as u128 > MAX_ELEMENTS {
            return bad("grid_config", format!("{nx} × {ny} cells × {widest} channels is too large"));
        }
        let nk = &self.img_bev_encoder_neck;
        channels("img_bev_encoder_neck.in_channels", nk.in_channels)?;
        // The neck concatenates the first and the deepest stage; the binary `_Up` necks compute
        // their upsampling width as int(0.8·in), which must be the deepest stage (spec §3.3).
        let (first, deepest) = (bb.num_channels[0], bb.num_channels[2]);
        let shapes_neck = self.bev_neck_recipe()?.is_some_and(|r| !r.interpolating_neck());
        if nk.in_channels != first + deepest || (shapes_neck && (nk.in_channels as f64 * 0.8) as usize != deepest) {
            return bad(
                "img_bev_encoder_neck.in_channels",
                format!(
                    "{}: the BEV neck in_channels must be first stage {first} + deepest stage {deepest}{}",
                    nk.in_channels,
                    if shapes_neck { " with int(0.8·in) = deepest" } else { "" }
                ),
            );
        }
        channels("img_bev_encoder_neck.out_channels", nk.out_channels)?;
        if nx as u128 * ny as u128 * (nk.in_channels.max(nk.out_channels) as u128) > MAX_ELEMENTS {
            return bad("img_bev_encoder_neck", format!("{nx} × {ny} cells × {} channels is too large", nk.in_channels));
        }

        if detector {
            self.validate_det_head(nx, ny, nk.out_channels)?;
        }
        // Head: Dz·classes outputs per cell.
        if let Some(hd) = &self.occ_head {
            if hd.in_dim != nk.out_channels {
                return bad("occ_head.in_dim", format!("{}, but the BEV neck gives {}", hd.in_dim, nk.out_channels));
            }
            channels("occ_head.out_dim", hd.out_dim)?;
            if hd.dz == 0 || hd.dz > MAX_DZ {
                return bad("occ_head.Dz", format!("{}; expected 1 to {MAX_DZ}", hd.dz));
            }
            if hd.num_classes != OCC3D_CLASSES {
                return bad(
                    "occ_head.num_classes",
                    format!(
                        "{}; Occ3D has {OCC3D_CLASSES} classes (17 semantic + free), which the loss and the metric need",
                        hd.num_classes
                    ),
                );
            }
            if nx as u128 * ny as u128 * (hd.dz * hd.num_classes).max(hd.out_dim * 2) as u128 > MAX_ELEMENTS {
                return bad("occ_head", format!("{nx} × {ny} cells × {} × {} outputs is too large", hd.dz, hd.num_classes));
            }
            flag("occ_head.use_mask", hd.use_mask, true, "the loss is masked by the camera mask")?;
            flag("occ_head.use_predicter", hd.use_predicter, true, "the head always has its MLP predicter")?;
            flag("occ_head.class_wise", hd.class_wise, false, "class-wise loss weights are not implemented")?;
            if let Some(w) = &hd.class_weights {
                if hd.class_balance == Some(true) {
                    return bad("occ_head.class_weights", "is given with class_balance = true; choose one");
                }
                if w.len() != hd.num_classes {
                    return bad("occ_head.class_weights", format!("{} weights for {} classes", w.len(), hd.num_classes));
                }
                if let Some((i, v)) = w.iter().enumerate().find(|(_, v)| !v.is_finite() || !(0.0..=1e3).contains(*v)) {
                    return bad("occ_head.class_weights", format!("weight {i} is {v}; expected a finite weight from 0 to 1000"));
                }
                if w.iter().all(|&v| v == 0.0) {
                    return bad("occ_head.class_weights", "every weight is 0");
                }
            }
            if let Some(t) = hd.logit_adjustment {
                if !t.is_finite() || !(0.0..=10.0).contains(&t) {
                    return bad("occ_head.logit_adjustment", format!("{t}; expected a finite τ from 0 to 10"));
                }
                match hd.loss_class_weights() {
                    None => return bad("occ_head.logit_adjustment", "needs class_weights or class_balance = true (it undoes their bias)"),
                    Some(w) => {
                        if let Some((i, v)) = w.iter().enumerate().find(|(_, v)| **v <= 0.0) {
                            return bad("occ_head.logit_adjustment", format!("class weight {i} is {v}; ln w needs every weight above 0"));
                        }
                    }
                }
            }
        }

        if let Some(o) = &self.bdc {
            if o.mul_biconv_n.is_some_and(|n| n > 16) {
                return bad("bdc.mul_biconv_n", format!("{}; expected 0 to 16", o.mul_biconv_n.unwrap_or(0)));
            }
        }
        // The recipes (BDC variant and kernel plan) parse.
        self.img_backbone_recipe()?;
        self.img_neck_recipe()?;
        self.bev_backbone_recipe()?;
        self.bev_neck_recipe()?;
        if detector {
            self.det_head_recipe()?;
        } else {
            self.head_recipe()?;
        }
        self.pre_process_recipe()?;
        Ok(())
    }

    /// The mmdet bookkeeping fields and the 4D-only fields: only the values implemented.
    fn validate_bookkeeping(&self, stereo: bool) -> Result<()> {
        let b = &self.img_backbone;
        if b.frozen_stages.is_some_and(|f| f != -1) {
            return bad("img_backbone.frozen_stages", format!("{}; only −1 (nothing frozen) is supported", b.frozen_stages.unwrap_or(0)));
        }
        if let Some(n) = &b.norm_cfg {
            if n.kind != "BN" || n.requires_grad == Some(false) {
                return bad("img_backbone.norm_cfg", format!("{n:?}; only {{type = \"BN\", requires_grad = true}} is supported"));
            }
        }
        flag("img_backbone.norm_eval", b.norm_eval, false, "BN is trained")?;
        if let Some(l) = self.occ_head.as_ref().and_then(|h| h.loss_occ.as_ref()) {
            let ok = l.kind == "CrossEntropyLoss"
                && l.use_sigmoid != Some(true)
                && l.ignore_index.is_none_or(|i| i == 255)
                && l.loss_weight.is_none_or(|w| w == 1.0);
            if !ok {
                return bad(
                    "occ_head.loss_occ",
                    format!("{l:?}; only CrossEntropyLoss, use_sigmoid = false, ignore_index = 255, loss_weight = 1 is supported"),
                );
            }
        }
        let v = &self.img_view_transformer;
        // Single-frame configs may set it too: BEVDepth's explicit depth supervision, which
        // the authors' single-frame BEVDetOCC does not use (the demo does; see `depth_weight`).
        if v.loss_depth_weight.is_some_and(|w| !w.is_finite() || !(0.0..=1e3).contains(&w)) {
            return bad(
                "img_view_transformer.loss_depth_weight",
                format!("{}; expected a finite weight from 0 to 1000", v.loss_depth_weight.unwrap_or(0.0)),
            );
        }
        if !stereo {
            let four_d = [
                ("pre_process", self.pre_process.is_some()),
                ("align_after_view_transfromation", self.align_after_view_transfromation.is_some()),
                ("num_adj", self.num_adj.is_some()),
                ("img_view_transformer.depthnet_cfg", v.depthnet_cfg.is_some()),
            ];
            if let Some((field, _)) = four_d.iter().find(|(_, set)| *set) {
                return bad(field, "is a 4D-stereo field; set model.type = \"BEVStereo4DOCC\" or remove it");
            }
            return Ok(());
        }
        flag("align_after_view_transfromation", self.align_after_view_transfromation, false, "the previous BEV is not warped")?;
        if self.num_adj.is_some_and(|n| n != 1) {
            return bad("num_adj", format!("{}; one adjacent frame is supported", self.num_adj.unwrap_or(0)));
        }
        flag("img_view_transformer.collapse_z", v.collapse_z, true, "the model collapses z")?;
        let Some(d) = &v.depthnet_cfg else {
            return bad("img_view_transformer.depthnet_cfg", "the 4D model needs its depth net config ({aspp_mid_channels, bias, …})");
        };
        flag("img_view_transformer.depthnet_cfg.use_dcn", d.use_dcn, false, "the deformable conv is not implemented")?;
        flag("img_view_transformer.depthnet_cfg.stereo", d.stereo, true, "the 4D model is the stereo one")?;
        channels("img_view_transformer.depthnet_cfg.aspp_mid_channels", d.aspp_mid_channels)?;
        if !d.bias.is_finite() || d.bias < 0.0 || d.bias > 1e6 {
            return bad("img_view_transformer.depthnet_cfg.bias", format!("{}; expected a finite cost ≥ 0", d.bias));
        }
        Ok(())
    }

    /// The 4D `pre_process` net: one stride-1 stage `numC → numC` on the view transformer's
    /// output; returns its width.
    fn validate_pre_process(&self, bev_channels: usize) -> Result<usize> {
        let Some(p) = &self.pre_process else {
            return bad("pre_process", "the 4D model needs its pre_process net (CustomResNet or BinaryResNetBDC)");
        };
        let family = Slot::PreProcess.family(&p.kind)?;
        if family.is_some_and(|f| f != crate::net::Family::Bdc) {
            return bad("pre_process.type", format!("`{}`: only CustomResNet and BinaryResNetBDC exist in the authors' 4D code", p.kind));
        }
        if p.num_c_input != bev_channels {
            return bad("pre_process.numC_input", format!("{}, but the view transformer gives {bev_channels}", p.num_c_input));
        }
        if p.num_channels.len() != 1 || p.num_layer.len() != 1 || p.stride != [1] || p.num_layer[0] == 0 || p.num_layer[0] > 64 {
            return bad(
                "pre_process",
                format!(
                    "num_channels {:?}, num_layer {:?}, stride {:?}: one stride-1 stage of 1 to 64 blocks is supported",
                    p.num_channels, p.num_layer, p.stride
                ),
            );
        }
        if p.backbone_output_ids.as_ref().is_some_and(|ids| ids != &[0]) {
            return bad("pre_process.backbone_output_ids", "only [0] is supported");
        }
        let c = channels("pre_process.num_channels", p.num_channels[0])?;
        if c != bev_channels {
            return bad(
                "pre_process.num_channels",
                format!("{c}: the pre_process net keeps the view transformer's {bev_channels} channels"),
            );
        }
        Ok(c)
    }
}

/// The detection classes of BEVDet's one task, in the authors' config order (the heatmap's
/// channel order; docs/bdc-det-spec.md §1.2).
pub const DET_CLASSES: [&str; 10] =
    ["car", "truck", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle", "bicycle", "pedestrian", "traffic_cone"];

impl ModelConfig {
    /// `pts_bbox_head`, `train_cfg` and `test_cfg` of the detector: BEVDet's head layout, and
    /// numbers that give a sane target map on the BEV grid (`nx × ny` cells).
    /// BEVDet-Occ's 3D encoder and head (FlashOcc's `bevdet-occ-r50.py`): three stages of
    /// strides 1, 2, 2 (the neck upsamples ×2 and ×4 back to the first), the neck over all
    /// three, the head's final conv to 32 channels (hard-coded in `BEVOCCHead3D`).
    fn validate_voxel(&self, vt_out: usize, [nx, ny, nz]: [usize; 3]) -> Result<()> {
        let bb = &self.img_bev_encoder_backbone;
        if bb.num_c_input != vt_out {
            return bad("img_bev_encoder_backbone.numC_input", format!("{}, but the view transformer gives {vt_out}", bb.num_c_input));
        }
        if bb.num_channels.len() != 3 || bb.num_layer.len() != 3 || bb.stride != [1, 2, 2] {
            return bad(
                "img_bev_encoder_backbone",
                format!(
                    "num_channels {:?}, num_layer {:?}, stride {:?}: CustomResNet3D has three stages of strides [1, 2, 2]",
                    bb.num_channels, bb.num_layer, bb.stride
                ),
            );
        }
        for &c in &bb.num_channels {
            channels("img_bev_encoder_backbone.num_channels", c)?;
        }
        if bb.num_layer.iter().any(|&l| l == 0 || l > 64) {
            return bad("img_bev_encoder_backbone.num_layer", format!("{:?}; 1 to 64 blocks a stage", bb.num_layer));
        }
        if bb.backbone_output_ids.as_ref().is_some_and(|ids| ids != &[0, 1, 2]) {
            return bad("img_bev_encoder_backbone.backbone_output_ids", "only [0, 1, 2] (the neck reads all three stages)");
        }
        if bb.with_bn {
            return bad("img_bev_encoder_backbone.with_bn", "is a binary unit option; CustomResNet3D is float");
        }
        if nx % 4 != 0 || ny % 4 != 0 || nz % 4 != 0 {
            return bad("grid_config", format!("{nx} × {ny} × {nz} voxels; each must be divisible by 4 (two stride-2 stages)"));
        }
        let widest = *bb.num_channels.iter().max().unwrap_or(&1);
        if nx as u128 * ny as u128 * nz as u128 * widest as u128 > MAX_ELEMENTS {
            return bad("grid_config", format!("{nx} × {ny} × {nz} voxels × {widest} channels is too large"));
        }
        let nk = &self.img_bev_encoder_neck;
        let sum: usize = bb.num_channels.iter().sum();
        if nk.in_channels != sum {
            return bad("img_bev_encoder_neck.in_channels", format!("{}, but the three stages give {sum}", nk.in_channels));
        }
        channels("img_bev_encoder_neck.out_channels", nk.out_channels)?;
        if nk.with_bn {
            return bad("img_bev_encoder_neck.with_bn", "is a binary unit option; LSSFPN3D is float");
        }
        let hd = self.occ_head()?;
        if hd.in_dim != nk.out_channels {
            return bad("occ_head.in_dim", format!("{}, but the neck gives {}", hd.in_dim, nk.out_channels));
        }
        if hd.out_dim != 32 {
            return bad("occ_head.out_dim", format!("{}: BEVOCCHead3D hard-codes its final conv's 32 channels", hd.out_dim));
        }
        if hd.dz != nz {
            return bad("occ_head.Dz", format!("{}, but the grid has {nz} z cells (the head predicts every voxel)", hd.dz));
        }
        if hd.num_classes != OCC3D_CLASSES {
            return bad("occ_head.num_classes", format!("{}; Occ3D has {OCC3D_CLASSES} classes", hd.num_classes));
        }
        flag("occ_head.use_mask", hd.use_mask, true, "the loss is masked by the camera mask")?;
        flag("occ_head.use_predicter", hd.use_predicter, true, "the head always has its MLP predicter")?;
        flag("occ_head.class_wise", hd.class_wise, false, "class-wise loss weights are not implemented")?;
        if hd.with_bn || hd.class_weights.is_some() || hd.logit_adjustment.is_some() {
            return bad("occ_head", "with_bn, class_weights and logit_adjustment are not BEVOCCHead3D options");
        }
        Ok(())
    }

    fn validate_det_head(&self, nx: usize, ny: usize, neck_out: usize) -> Result<()> {
        let h = self.det_head()?;
        if h.in_channels != neck_out {
            return bad("pts_bbox_head.in_channels", format!("{}, but the BEV neck gives {neck_out}", h.in_channels));
        }
        channels("pts_bbox_head.share_conv_channel", h.share_conv_channel)?;
        if h.tasks.len() != 1 {
            return bad("pts_bbox_head.tasks", format!("{} tasks; BEVDet's head has one task of all ten classes", h.tasks.len()));
        }
        let t = &h.tasks[0];
        if t.num_class != t.class_names.len() || t.class_names.iter().map(String::as_str).ne(DET_CLASSES) {
            return bad(
                "pts_bbox_head.tasks[0]",
                format!(
                    "{} classes {:?}; expected the ten nuScenes classes in the authors' order {DET_CLASSES:?}",
                    t.num_class, t.class_names
                ),
            );
        }
        let c = &h.common_heads;
        if [c.reg, c.height, c.dim, c.rot, c.vel] != [[2, 2], [1, 2], [3, 2], [2, 2], [2, 2]] {
            return bad(
                "pts_bbox_head.common_heads",
                format!("{c:?}; only BEVDet's reg (2, 2), height (1, 2), dim (3, 2), rot (2, 2), vel (2, 2)"),
            );
        }
        let s = &h.separate_head;
        if s.kind != "SeparateHead" || s.final_kernel != 3 || !s.init_bias.is_finite() {
            return bad("pts_bbox_head.separate_head", format!("{s:?}; only SeparateHead with final_kernel = 3 and a finite init_bias"));
        }
        if h.loss_cls.kind != "GaussianFocalLoss" || h.loss_cls.reduction.as_deref().is_some_and(|r| r != "mean") {
            return bad("pts_bbox_head.loss_cls", format!("{:?}; only GaussianFocalLoss with mean reduction", h.loss_cls));
        }
        if h.loss_bbox.kind != "L1Loss" || h.loss_bbox.reduction.as_deref().is_some_and(|r| r != "mean") {
            return bad("pts_bbox_head.loss_bbox", format!("{:?}; only L1Loss with mean reduction", h.loss_bbox));
        }
        for (f, w) in [("loss_cls", h.loss_cls.loss_weight), ("loss_bbox", h.loss_bbox.loss_weight)] {
            if w.is_some_and(|w| !w.is_finite() || !(0.0..=1e3).contains(&w)) {
                return bad(&format!("pts_bbox_head.{f}.loss_weight"), format!("{w:?}; expected 0 to 1000"));
            }
        }
        flag("pts_bbox_head.norm_bbox", h.norm_bbox, true, "sizes are regressed as logarithms")?;
        let b = &h.bbox_coder;
        if b.kind != "CenterPointBBoxCoder" || b.code_size != 9 {
            return bad(
                "pts_bbox_head.bbox_coder",
                format!("`{}` with code_size {}; only CenterPointBBoxCoder with 9", b.kind, b.code_size),
            );
        }
        if b.max_num == 0 || b.max_num > 10_000 || !(0.0..1.0).contains(&b.score_threshold) {
            return bad(
                "pts_bbox_head.bbox_coder",
                format!("max_num {} (1 to 10000), score_threshold {} (0 to 1)", b.max_num, b.score_threshold),
            );
        }
        // The head's map is the BEV grid: one cell = out_size_factor · voxel_size.
        let g = &self.img_view_transformer.grid_config;
        let cell = [b.out_size_factor as f64 * b.voxel_size[0], b.out_size_factor as f64 * b.voxel_size[1]];
        if (cell[0] - g.x[2]).abs() > 1e-9
            || (cell[1] - g.y[2]).abs() > 1e-9
            || (b.pc_range[0] - g.x[0]).abs() > 1e-9
            || (b.pc_range[1] - g.y[0]).abs() > 1e-9
        {
            return bad(
                "pts_bbox_head.bbox_coder",
                format!(
                    "cells of {cell:?} m from {:?}, but the BEV grid has {} × {} m from ({}, {})",
                    b.pc_range, g.x[2], g.y[2], g.x[0], g.y[0]
                ),
            );
        }
        if let Some(tc) = &self.train_cfg {
            let p = &tc.pts;
            let map = [p.grid_size[0] / p.out_size_factor.max(1), p.grid_size[1] / p.out_size_factor.max(1)];
            if p.out_size_factor != b.out_size_factor || map != [nx, ny] {
                return bad(
                    "train_cfg.pts",
                    format!(
                        "grid_size {:?} / out_size_factor {} gives a {map:?} map; the head's is [{nx}, {ny}]",
                        p.grid_size, p.out_size_factor
                    ),
                );
            }
            // The targets must land on the head's cells: one cell = out_size_factor · voxel_size
            // from the BEV grid's corner, or every box would be drawn somewhere else.
            let tcell = [p.out_size_factor as f64 * p.voxel_size[0], p.out_size_factor as f64 * p.voxel_size[1]];
            if (tcell[0] - g.x[2]).abs() > 1e-9
                || (tcell[1] - g.y[2]).abs() > 1e-9
                || (p.point_cloud_range[0] - g.x[0]).abs() > 1e-9
                || (p.point_cloud_range[1] - g.y[0]).abs() > 1e-9
                || !(p.point_cloud_range[3] > p.point_cloud_range[0] && p.point_cloud_range[4] > p.point_cloud_range[1])
            {
                return bad(
                    "train_cfg.pts",
                    format!(
                        "targets on cells of {tcell:?} m from ({}, {}) (point_cloud_range {:?}), but the BEV grid has {} × {} m from ({}, {})",
                        p.point_cloud_range[0], p.point_cloud_range[1], p.point_cloud_range, g.x[2], g.y[2], g.x[0], g.y[0]
                    ),
                );
            }
            if p.code_weights.len() != 10 || p.code_weights.iter().any(|w| !w.is_finite() || *w < 0.0) {
                return bad("train_cfg.pts.code_weights", format!("{:?}; expected ten finite weights ≥ 0", p.code_weights));
            }
            if p.max_objs == 0 || p.max_objs > 10_000 || p.dense_reg != 1 || !(0.0..1.0).contains(&p.gaussian_overlap) {
                return bad(
                    "train_cfg.pts",
                    format!(
                        "max_objs {} (1 to 10000), dense_reg {} (1), gaussian_overlap {} (0 to 1)",
                        p.max_objs, p.dense_reg, p.gaussian_overlap
                    ),
                );
            }
        }
        if let Some(tc) = &self.test_cfg {
            let p = &tc.pts;
            if p.nms_type.len() != 1 || !matches!(p.nms_type[0].as_str(), "rotate" | "circle") || p.nms_thr.len() != 1 {
                return bad(
                    "test_cfg.pts.nms_type",
                    format!("{:?} / nms_thr {:?}; one task: `rotate` or `circle` and one threshold", p.nms_type, p.nms_thr),
                );
            }
            if p.nms_rescale_factor.len() != 1
                || p.nms_rescale_factor[0].len() != 10
                || p.nms_rescale_factor[0].iter().any(|f| !f.is_finite() || *f <= 0.0)
            {
                return bad("test_cfg.pts.nms_rescale_factor", format!("{:?}; one list of ten positive factors", p.nms_rescale_factor));
            }
            if p.pre_max_size == 0 || p.post_max_size == 0 || p.pre_max_size > 100_000 {
                return bad("test_cfg.pts", format!("pre_max_size {} / post_max_size {}", p.pre_max_size, p.post_max_size));
            }
        }
        Ok(())
    }
}
