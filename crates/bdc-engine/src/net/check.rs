//! `Network::check_shapes`, apart from the forward it guards: the layers of a loaded network
//! checked against each other (channels and sizes chain from the input to the logits).
use super::*;

/// Shape bookkeeping of [`Network::check_shapes`]: each part's output `(channels, height,
/// width)` from its input's, or what does not fit. The deploy-file reader checks each layer
/// against its own fields; this checks the layers against each other, so that a file whose
/// parts do not chain (a corrupt or hand-edited one that still has a valid checksum) is refused
/// before it runs instead of failing inside a kernel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Shape {
    c: usize,
    h: usize,
    w: usize,
}

type Fit = Result<Shape, String>;

impl Shape {
    fn with_c(self, c: usize) -> Self {
        Shape { c, ..self }
    }
    fn halved(self) -> Self {
        Shape { h: self.h / 2, w: self.w / 2, ..self }
    }
    fn doubled(self) -> Self {
        Shape { h: 2 * self.h, w: 2 * self.w, ..self }
    }
}

fn expect(what: &str, found: usize, wanted: usize) -> Result<(), String> {
    if found == wanted {
        Ok(())
    } else {
        Err(format!("{what}: {found} channels where {wanted} are expected"))
    }
}

fn same(what: &str, a: Shape, b: Shape) -> Result<(), String> {
    if a == b {
        Ok(())
    } else {
        Err(format!("{what}: {}×{}×{} meets {}×{}×{}", a.c, a.h, a.w, b.c, b.h, b.w))
    }
}

/// A binary unit `ci → co` at `stride` (3×3 / 1×1 with same padding): its identity path pools
/// by 2 (floor) when strided, so the input must be even then (`ceil_pool`: BiMatting's
/// ceil-mode pooling takes odd sizes); the identity widens ×2, keeps, or halves channels.
fn unit_shape(what: &str, x: Shape, (ci, co, stride): (usize, usize, usize), ceil_pool: bool) -> Fit {
    expect(what, x.c, ci)?;
    if !(stride == 1 || stride == 2) {
        return Err(format!("{what}: stride {stride}"));
    }
    if stride == 2 && !ceil_pool && (!x.h.is_multiple_of(2) || !x.w.is_multiple_of(2)) {
        return Err(format!("{what}: a stride-2 unit on an odd {}×{} input", x.h, x.w));
    }
    if !(co == ci || co == 2 * ci || 2 * co == ci) {
        return Err(format!("{what}: {ci} → {co} channels (the identity keeps, doubles or halves them)"));
    }
    Ok(Shape { c: co, h: x.h.div_ceil(stride), w: x.w.div_ceil(stride) })
}

impl FloatConv {
    fn chain(&self, what: &str, x: Shape) -> Fit {
        expect(what, x.c, self.ci)?;
        if self.k.is_multiple_of(2) || self.pad != self.k / 2 || !(self.stride == 1 || self.stride == 2) {
            return Err(format!("{what}: a {k}×{k} conv with padding {} and stride {}", self.pad, self.stride, k = self.k));
        }
        let out = |v: usize| (v + 2 * self.pad - self.k) / self.stride + 1;
        if x.h == 0 || x.w == 0 {
            return Err(format!("{what}: an empty input"));
        }
        Ok(Shape { c: self.co, h: out(x.h), w: out(x.w) })
    }
}

impl RPRelu {
    fn check(&self, what: &str, c: usize) -> Result<(), String> {
        for v in [&self.bias0, &self.slope, &self.bias1] {
            if v.len() != c {
                return Err(format!("{what}: an activation of {} channels on {c}", v.len()));
            }
        }
        Ok(())
    }
}

impl BinModule {
    fn chain(&self, what: &str, x: Shape) -> Fit {
        match self {
            BinModule::Unit(u) => unit_shape(what, x, (u.ci, u.co, u.stride), false),
            BinModule::Basic(u) => unit_shape(what, x, (u.ci, u.co, u.stride), false),
            BinModule::BiMatting(u) => unit_shape(what, x, (u.ci, u.co, u.stride), true),
            BinModule::BbcuShape(m) => {
                let x = match m.resample {
                    crate::unit::Resample::None => x,
                    crate::unit::Resample::AvgPool2 => x.halved(),
                    crate::unit::Resample::Upsample2 => x.doubled(),
                };
                let wt = &m.layer.weights;
                expect(what, x.c, wt.ci)?;
                if m.sign.scale.len() != wt.ci || m.sign.shift.len() != wt.ci {
                    return Err(format!("{what}: a sign step of {} channels on {}", m.sign.scale.len(), wt.ci));
                }
                let s = m.layer.stride;
                if !(s == 1 || s == 2) || wt.k % 2 == 0 {
                    return Err(format!("{what}: a {}×{} binary conv at stride {s}", wt.k, wt.k));
                }
                Ok(Shape { c: wt.co, h: x.h.div_ceil(s), w: x.w.div_ceil(s) })
            }
            BinModule::Pair(p) => {
                let (a, b) = (&p.biconv_1, &p.biconv_2);
                let half = |x: Shape| -> Result<(Shape, Shape), String> {
                    if !x.c.is_multiple_of(2) {
                        return Err(format!("{what}: {} channels cannot be halved", x.c));
                    }
                    Ok((a.chain(what, x.with_c(x.c / 2))?, b.chain(what, x.with_c(x.c / 2))?))
                };
                let (ya, yb) = match p.shape {
                    PairShape::Down | PairShape::DownConstant => (a.chain(what, x.halved())?, b.chain(what, x.halved())?),
                    PairShape::FusionIncrease => (a.chain(what, x)?, b.chain(what, x)?),
                    PairShape::Up => half(x.doubled())?,
                    PairShape::FusionDecrease => half(x)?,
                };
                match p.shape {
                    PairShape::Down | PairShape::FusionIncrease | PairShape::Up => {
                        same(what, ya.with_c(0), yb.with_c(0))?;
                        Ok(ya.with_c(ya.c + yb.c))
                    }
                    PairShape::DownConstant | PairShape::FusionDecrease => {
                        same(what, ya, yb)?;
                        Ok(ya)
                    }
                }
            }
        }
    }
}

impl StageBlock {
    fn chain(&self, what: &str, x: Shape) -> Fit {
        match self {
            StageBlock::Module(m) => m.chain(what, x),
            StageBlock::Binary(b) => {
                let h = b.conv2.chain(what, b.conv1.chain(what, x)?)?;
                let id = match &b.downsample {
                    Some(d) => d.chain(what, x)?,
                    None => x,
                };
                same(&format!("{what} (residual)"), id, h)?;
                b.relu.check(what, h.c)?;
                Ok(h)
            }
            StageBlock::Float(b) => b.chain(what, x),
        }
    }
}

impl FloatBlock {
    fn chain(&self, what: &str, x: Shape) -> Fit {
        if self.convs.is_empty() {
            return Err(format!("{what}: a block without convs"));
        }
        let h = self.convs.iter().try_fold(x, |s, conv| conv.chain(what, s))?;
        let id = match &self.downsample {
            Some(d) => d.chain(what, x)?,
            None => x,
        };
        same(&format!("{what} (residual)"), id, h)?;
        Ok(h)
    }
}

fn chain_neck(what: &str, layers: &[NeckLayer], x: Shape) -> Fit {
    layers.iter().try_fold(x, |s, l| match l {
        NeckLayer::Conv { conv, .. } => conv.chain(what, s),
        NeckLayer::Module(m) => m.chain(what, s),
        NeckLayer::Upsample2 => Ok(s.doubled()),
    })
}

impl Network {
    /// Checks that the parts chain from the input size to the logits: every layer's input is
    /// its predecessor's output (channels and size), residuals and concatenations meet equal
    /// shapes, the image neck gets the two feature levels it merges at the feature size the
    /// pooling plan assumes, and the head gives `Dz × classes` on every BEV cell.
    pub fn check_shapes(&self) -> Result<(), String> {
        let [ih, iw] = self.input_size;
        if ih == 0 || iw == 0 || ih > 8192 || iw > 8192 {
            return Err(format!("input size {ih}×{iw}"));
        }
        let r = &self.img_backbone;
        let stem = r.stem.chain("image backbone stem", Shape { c: 3, h: ih, w: iw })?;
        let mut x = Shape { h: (stem.h + 2 - 3) / 2 + 1, w: (stem.w + 2 - 3) / 2 + 1, ..stem };
        if r.out_indices.len() != 2 || r.out_indices[0] >= r.out_indices[1] || r.out_indices[1] >= r.stages.len() {
            return Err(format!("image backbone: out_indices {:?} for {} stages (two levels are merged)", r.out_indices, r.stages.len()));
        }
        let mut levels = Vec::new();
        for (k, stage) in r.stages.iter().enumerate().take(r.out_indices[1] + 1) {
            for b in stage {
                x = b.chain(&format!("image backbone stage {k}"), x)?;
            }
            if r.out_indices.contains(&k) {
                levels.push(x);
            }
        }
        let (fine, coarse) = match &self.img_neck {
            ImgNeck::Float { laterals, .. } if laterals.len() == 2 => {
                (laterals[0].chain("image neck lateral 0", levels[0])?, laterals[1].chain("image neck lateral 1", levels[1])?)
            }
            ImgNeck::Binary { laterals, .. } if laterals.len() == 2 => {
                let run = |i: usize| laterals[i].iter().try_fold(levels[i], |s, m| m.chain(&format!("image neck lateral {i}"), s));
                (run(0)?, run(1)?)
            }
            _ => return Err("image neck: two laterals expected".into()),
        };
        expect("image neck merge", coarse.c, fine.c)?;
        let neck = match &self.img_neck {
            ImgNeck::Float { fpn, .. } => fpn.chain("image neck output", fine)?,
            ImgNeck::Binary { fpn, .. } => fpn.chain("image neck output", fine)?,
        };
        let vt = &self.view_transformer;
        let [fh, fw] = vt.lss.feature_size();
        if [neck.h, neck.w] != [fh, fw] {
            return Err(format!("image features are {}×{}, the view transformer pools {fh}×{fw}", neck.h, neck.w));
        }
        let d = vt.depth_net.chain("depth net", neck)?;
        expect("depth net output (depth bins + context)", d.c, vt.depth_bins + vt.out_channels)?;
        if vt.depth_bins == 0 || vt.depth_bins > u16::MAX as usize || vt.grid.contains(&0) || vt.grid != vt.lss.grid.size() {
            return Err(format!("view transformer: {} depth bins, grid {:?}", vt.depth_bins, vt.grid));
        }
        let [dx, dy, dz] = vt.grid;
        let mut x = Shape { c: dz * vt.out_channels, h: dy, w: dx };
        if self.bev_backbone.is_empty() {
            return Err("the BEV backbone has no stages".into());
        }
        let mut stage_out = Vec::new();
        for (k, stage) in self.bev_backbone.iter().enumerate() {
            for b in stage {
                x = b.chain(&format!("BEV backbone stage {k}"), x)?;
            }
            stage_out.push(x);
        }
        let n = &self.bev_neck;
        let deepest = stage_out[stage_out.len() - 1];
        let up = if n.up.is_empty() {
            Shape { h: 4 * deepest.h, w: 4 * deepest.w, ..deepest }
        } else {
            n.up.iter().try_fold(deepest, |s, m| m.chain("BEV neck upsampling", s))?
        };
        same("BEV neck concatenation (sizes)", up.with_c(0), stage_out[0].with_c(0))?;
        let x = chain_neck("BEV neck", &n.conv, up.with_c(up.c + stage_out[0].c))?;
        let x = chain_neck("BEV neck output", &n.up2, x)?;
        let h = &self.head;
        let f = match &h.final_conv {
            FinalConv::Float(conv) => conv.chain("head final conv", x)?,
            FinalConv::Binary(m) => m.chain("head final conv", x)?,
        };
        if h.hidden.k != 1 || h.out.k != 1 || h.hidden.stride != 1 || h.out.stride != 1 {
            return Err("head MLP: its layers must be 1×1 at stride 1".into());
        }
        let out = h.out.chain("head MLP output", h.hidden.chain("head MLP", f)?)?;
        expect("head output (Dz × classes)", out.c, h.dz * h.num_classes)?;
        if [out.h, out.w] != [dy, dx] {
            return Err(format!("the head gives {}×{} cells, the grid has {dy}×{dx}", out.h, out.w));
        }
        Ok(())
    }
}
