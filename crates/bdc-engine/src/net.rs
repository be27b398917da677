//! The whole network in the engine (ARCHITECTURE.md "The one picture"): image backbone, image neck,
//! the LSS view transform, the BEV encoder and the occupancy head, each a plain struct holding
//! lowered weights. Binary parts are BDC units and their module shapes; float parts are
//! `FloatConv`s with BN folded.
use crate::fconv::{Epilogue, FloatConv};
use crate::geometry::{CameraGeometry, GeometryError, LssConfig};
use crate::isa::Isa;
use crate::kernels::table::Kernels;
use crate::ops;
use crate::output::RPRelu;
use crate::tensor::Tensor;
use crate::unit::{BasicUnit, BbcuShape, BdcUnit, BiMattingUnit, ChannelView, UnitSink};
use rayon::prelude::*;
use std::borrow::Cow;

/// `Network::check_shapes`: the parts chained from the input to the logits.
mod check;

/// How a pair of units is wired (spec §1.3; the training graph uses this type too).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PairShape {
    /// `_Down`: C → 2C, H → H/2: avg-pool, both units on the pooled input, concatenated.
    Down,
    /// `_Up`: H → 2H, C → C: bilinear ×2 (align_corners = False), one unit per channel half.
    Up,
    /// `_Fusion_Decrease`: C → C/2: one unit per channel half, averaged.
    FusionDecrease,
    /// `_Fusion_Increase`: C → 2C: both units on the input, concatenated (unused by the configs).
    FusionIncrease,
    /// `_Down_Constant`: C → C, H → H/2: avg-pool, both units, summed (unused by the configs).
    DownConstant,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Pair {
    pub shape: PairShape,
    pub biconv_1: Box<BinModule>,
    pub biconv_2: Box<BinModule>,
}

impl Pair {
    /// As [`forward`](Self::forward), taking the input: the channel-splitting shapes drop it
    /// as soon as their second half is made, so the peak never holds the whole input beside
    /// both halves' results (the `_Fusion_Decrease` at the BEV neck's 200 × 200 stage).
    pub fn forward_owned(&self, isa: Isa, x: Tensor) -> Tensor {
        match self.shape {
            PairShape::Up | PairShape::FusionDecrease => self.halves(isa, Cow::Owned(x)),
            _ => self.forward(isa, &x),
        }
    }

    pub fn forward(&self, isa: Isa, x: &Tensor) -> Tensor {
        match self.shape {
            PairShape::Down => self.both_into_one(isa, &ops::avg_pool2(x), false),
            PairShape::Up | PairShape::FusionDecrease => self.halves(isa, Cow::Borrowed(x)),
            PairShape::FusionIncrease => self.both_into_one(isa, x, false),
            PairShape::DownConstant => self.both_into_one(isa, &ops::avg_pool2(x), true),
        }
    }

    /// The two units, where both are BDC units: they write their results where the pair
    /// wants them ([`UnitSink`]), so no concatenation, split or sum pass runs after them.
    fn bdc_units(&self) -> Option<(&BdcUnit, &BdcUnit)> {
        match (&*self.biconv_1, &*self.biconv_2) {
            (BinModule::Unit(a), BinModule::Unit(b)) => Some((a, b)),
            _ => None,
        }
    }

    /// Both units on `y`, concatenated (`_Down`, `_Fusion_Increase`) or summed (`_Down_Constant`).
    fn both_into_one(&self, isa: Isa, y: &Tensor, sum: bool) -> Tensor {
        let Some((u1, u2)) = self.bdc_units() else {
            let (a, b) = (self.biconv_1.forward(isa, y), self.biconv_2.forward(isa, y));
            return if sum { ops::add_scaled_into(a, &b, 1.0) } else { ops::concat(&a, &b) };
        };
        let view = ChannelView::all(y);
        if sum {
            let mut out = u1.forward_view(isa, view, UnitSink::Own).expect("an owned result");
            u2.forward_view(isa, view, UnitSink::Mean { out: &mut out, scale: 1.0 });
            return out;
        }
        let g = u1.first.weights.geometry(y.h, y.w, u1.stride);
        let mut out = Tensor::zeros(y.n, g.ho, g.wo, u1.co + u2.co);
        u1.forward_view(isa, view, UnitSink::Channels { out: &mut out, c0: 0 });
        u2.forward_view(isa, view, UnitSink::Channels { out: &mut out, c0: u1.co });
        out
    }

    /// `_Up` (each channel half upsampled ×2, concatenated) and `_Fusion_Decrease` (each half,
    /// averaged). The halves are made (`_Up`) or read (`_Fusion_Decrease`) one at a time; an
    /// owned input is dropped as soon as it is no longer read, so the peak holds one half
    /// input beside the output, not the whole split input beside both halves. BDC units write
    /// into their half of `_Up`'s output and read their half of `_Fusion_Decrease`'s input in
    /// place, the second averaging into the first's result (issue 24, item 3: at the BEV
    /// neck's 200 × 200 stage each of those passes moves 41–82 MiB).
    fn halves(&self, isa: Isa, x: Cow<'_, Tensor>) -> Tensor {
        let up = self.shape == PairShape::Up;
        let (half, c, h2, w2) = if up { (x.c / 2, x.c, 2 * x.h, 2 * x.w) } else { (x.c / 2, x.c, x.h, x.w) };
        if let Some((u1, u2)) = self.bdc_units() {
            if !up {
                let mut out = u1.forward_view(isa, ChannelView { x: &x, c0: 0, c: half }, UnitSink::Own).expect("an owned result");
                u2.forward_view(isa, ChannelView { x: &x, c0: half, c: c - half }, UnitSink::Mean { out: &mut out, scale: 0.5 });
                return out;
            }
            let g = u1.first.weights.geometry(h2, w2, u1.stride);
            let mut out = Tensor::zeros(x.n, g.ho, g.wo, u1.co + u2.co);
            let a = ops::resize_bilinear_channels(&x, 0, half, h2, w2, false);
            u1.forward_view(isa, ChannelView::all(&a), UnitSink::Channels { out: &mut out, c0: 0 });
            drop(a);
            let b = ops::resize_bilinear_channels(&x, half, c, h2, w2, false);
            drop(x);
            u2.forward_view(isa, ChannelView::all(&b), UnitSink::Channels { out: &mut out, c0: u1.co });
            return out;
        }
        let split = |x: &Tensor, c0: usize, c1: usize| {
            if up {
                ops::resize_bilinear_channels(x, c0, c1, h2, w2, false)
            } else {
                ops::channels(x, c0, c1)
            }
        };
        let a = split(&x, 0, half);
        let ya = self.biconv_1.forward(isa, &a);
        drop(a);
        let b = split(&x, half, c);
        drop(x);
        let yb = self.biconv_2.forward(isa, &b);
        drop(b);
        if up {
            ops::concat(&ya, &yb)
        } else {
            ops::add_scaled_into(ya, &yb, 0.5)
        }
    }
}

/// A unit or a shape, of any family the engine runs.
#[derive(Debug, Clone, PartialEq)]
pub enum BinModule {
    Unit(BdcUnit),
    Pair(Pair),
    Basic(BasicUnit),
    BbcuShape(BbcuShape),
    BiMatting(BiMattingUnit),
}

impl BinModule {
    /// As [`forward`](Self::forward), taking the input so that a pair can free it early.
    pub fn forward_owned(&self, isa: Isa, x: Tensor) -> Tensor {
        match self {
            BinModule::Pair(p) => p.forward_owned(isa, x),
            other => other.forward(isa, &x),
        }
    }

    pub fn forward(&self, isa: Isa, x: &Tensor) -> Tensor {
        match self {
            BinModule::Unit(u) => u.forward(isa, x),
            BinModule::Pair(p) => p.forward(isa, x),
            BinModule::Basic(u) => u.forward(isa, x),
            BinModule::BbcuShape(m) => m.forward(isa, x),
            BinModule::BiMatting(u) => u.forward(isa, x),
        }
    }

    /// `(in channels, out channels, stride)` of a unit (pairs and shapes: `None`).
    pub fn unit_shape(&self) -> Option<(usize, usize, usize)> {
        match self {
            BinModule::Unit(u) => Some((u.ci, u.co, u.stride)),
            BinModule::Basic(u) => Some((u.ci, u.co, u.stride)),
            BinModule::BiMatting(u) => Some((u.ci, u.co, u.stride)),
            _ => None,
        }
    }
}

/// `RPReLU(conv2(conv1(x)) + downsample(x))` (spec §1.3).
#[derive(Debug, Clone, PartialEq)]
pub struct BinaryBlock {
    pub conv1: BinModule,
    pub conv2: BinModule,
    pub downsample: Option<BinModule>,
    pub relu: RPRelu,
}

impl BinaryBlock {
    pub fn forward(&self, isa: Isa, x: &Tensor) -> Tensor {
        let identity = self.downsample.as_ref().map(|d| d.forward(isa, x));
        let mut h = self.conv2.forward(isa, &self.conv1.forward(isa, x));
        let id = identity.as_ref().unwrap_or(x);
        let c = h.c;
        h.data.par_chunks_mut(c).zip(id.data.par_chunks(c)).for_each(|(p, i)| {
            for (v, &r) in p.iter_mut().zip(i) {
                *v += r;
            }
            self.relu.apply(p);
        });
        h
    }
}

/// A float residual block: ResNet's bottleneck (three convs) or basic block (two), mmdet's
/// `CustomResNet` basic block; BN folded, ReLU and the residual fused into the last conv.
#[derive(Debug, Clone, PartialEq)]
pub struct FloatBlock {
    pub convs: Vec<FloatConv>,
    pub downsample: Option<FloatConv>,
}

impl FloatBlock {
    pub fn forward(&self, isa: Isa, x: &Tensor) -> Tensor {
        let k = isa.kernels();
        let identity = self.downsample.as_ref().map(|d| d.forward(k, x, Epilogue::default()));
        let id = identity.as_ref().unwrap_or(x);
        let last = self.convs.len() - 1;
        let mut h: Option<Tensor> = None;
        for (i, c) in self.convs.iter().enumerate() {
            let input = h.as_ref().unwrap_or(x);
            let epi = if i == last { Epilogue { residual: Some(&id.data), relu: true } } else { Epilogue { residual: None, relu: true } };
            h = Some(c.forward(k, input, epi));
        }
        h.expect("a block has convs")
    }
}

/// The first ResNet stage that [`ResNet::forward_images`] runs on all images at once (the
/// stride-16 stage).
pub const BATCHED_FROM: usize = 2;

#[derive(Debug, Clone, PartialEq)]
pub struct ResNet {
    /// 7×7 stride-2 stem with BN folded (ReLU and the 3×3 max pool follow).
    pub stem: FloatConv,
    pub stages: Vec<Vec<FloatBlock>>,
    pub out_indices: Vec<usize>,
}

impl ResNet {
    pub fn forward(&self, isa: Isa, x: &Tensor) -> Vec<Tensor> {
        self.forward_stages(isa, x, &self.out_indices)
    }

    /// [`forward`](Self::forward) of `images` images (`image(i)`: `(1, H, W, 3)` NHWC), the
    /// outputs batched along `n`: the stem and the stages before [`BATCHED_FROM`] one image
    /// at a time (at 256 × 704 their activations are 11 MiB a camera and several are alive
    /// at once), the later ones on all images at once. Those stages are where batching pays:
    /// one camera is only 704 (stride 16) and 176 (stride 32) rows of GEMM, a handful of
    /// tiles for two threads, and their weights (88 of ResNet-50's 94 MB) would otherwise
    /// stream from memory once per camera. Per-pixel convs, so the same values either way.
    pub fn forward_images(&self, isa: Isa, images: usize, image: &dyn Fn(usize) -> Tensor) -> Vec<Tensor> {
        self.stages_of(isa, images, &|i| Cow::Owned(image(i)), &self.out_indices)
    }

    /// The outputs of the stages `indices`, running no stage past the last of them.
    pub fn forward_stages(&self, isa: Isa, x: &Tensor, indices: &[usize]) -> Vec<Tensor> {
        self.stages_of(isa, 1, &|_| Cow::Borrowed(x), indices)
    }

    /// The outputs of the stages `indices` (in stage order, each once) for `images` images,
    /// batched along `n`: stages before [`BATCHED_FROM`] one image at a time, the rest on all
    /// of them; no stage past the last index runs.
    fn stages_of<'a>(&self, isa: Isa, images: usize, image: &dyn Fn(usize) -> Cow<'a, Tensor>, indices: &[usize]) -> Vec<Tensor> {
        let Some(&last) = indices.iter().max() else { return Vec::new() };
        // Indices past the last stage give no output, as they never did.
        let (split, top) = (BATCHED_FROM.min(last + 1), self.stages.len());
        let stage = |k: usize, h: Tensor| self.stages[k].iter().fold(h, |h, b| b.forward(isa, &h));
        let early_outs = (0..split.min(top)).filter(|k| indices.contains(k)).count();
        let mut early: Vec<Option<Tensor>> = vec![None; early_outs];
        let mut carry: Option<Tensor> = None;
        for i in 0..images {
            let img = image(i);
            let mut h = ops::max_pool3s2(&self.stem.forward(isa.kernels(), &img, Epilogue { residual: None, relu: true }));
            drop(img);
            let mut j = 0;
            for k in 0..split.min(top) {
                h = stage(k, h);
                if indices.contains(&k) {
                    append(&mut early[j], h.clone(), images);
                    j += 1;
                }
            }
            if split <= last {
                append(&mut carry, h, images);
            }
        }
        let mut outs: Vec<Tensor> = early.into_iter().map(|t| t.expect("at least one image")).collect();
        if let Some(mut h) = carry {
            for k in split..=last.min(top.saturating_sub(1)) {
                h = stage(k, h);
                if k == last {
                    outs.push(h);
                    break;
                }
                if indices.contains(&k) {
                    outs.push(h.clone());
                }
            }
        }
        outs
    }
}

/// `CustomFPN` (float) or `Binary_CustomFPN_BDC`: laterals, the coarse level nearest-resized
/// onto the fine one and added, one output module.
#[derive(Debug, Clone, PartialEq)]
pub enum ImgNeck {
    Float { laterals: Vec<FloatConv>, fpn: FloatConv },
    Binary { laterals: Vec<Vec<BinModule>>, fpn: BinModule },
}

impl ImgNeck {
    pub fn forward(&self, isa: Isa, feats: &[Tensor]) -> Tensor {
        let lat: Vec<Tensor> = match self {
            ImgNeck::Float { laterals, .. } => {
                laterals.iter().zip(feats).map(|(l, f)| l.forward(isa.kernels(), f, Epilogue::default())).collect()
            }
            ImgNeck::Binary { laterals, .. } => {
                laterals.iter().zip(feats).map(|(chain, f)| chain.iter().fold(f.clone(), |h, m| m.forward(isa, &h))).collect()
            }
        };
        let (fine, coarse) = (&lat[0], &lat[1]);
        let merged = ops::add_scaled(fine, &ops::resize_nearest(coarse, fine.h, fine.w), 1.0);
        match self {
            ImgNeck::Float { fpn, .. } => fpn.forward(isa.kernels(), &merged, Epilogue::default()),
            ImgNeck::Binary { fpn, .. } => fpn.forward(isa, &merged),
        }
    }
}

/// The frustum → BEV-cell assignment of one camera calibration, precomputed once: for every
/// BEV cell the kept frustum points that fall in it, as `(camera pixel row, depth bin)` pairs
/// (BEVPoolv2's intervals), so that pooling is a parallel gather per cell.
#[derive(Debug, Clone, PartialEq)]
pub struct PoolPlan {
    pub cells: usize,
    /// `cell_start[c]..cell_start[c+1]` index `points`.
    pub cell_start: Vec<usize>,
    /// `(pixel, depth_bin)`: pixel = `(b·N + n)·fH·fW + y·fW + x`.
    pub points: Vec<(u32, u16)>,
}

impl PoolPlan {
    /// The plan of one batch's calibration (the f64 geometry of `geometry.rs`).
    pub fn from_calibration(lss: &LssConfig, geometry: &CameraGeometry) -> Result<Self, GeometryError> {
        let lifted = lss.lift(geometry)?;
        let [dx, dy, dz] = lss.grid.size();
        let [fh, fw] = lss.feature_size();
        let cells = geometry.sensor2egos.len() * dz * dy * dx;
        Ok(Self::from_indices(cells, lss.depth_channels(), fh * fw, &lifted.point_index, &lifted.cell_index))
    }

    /// From per-point flattened indices as the training graph's `Lifted` holds them.
    pub fn from_indices(cells: usize, depth_bins: usize, fhw: usize, point_index: &[i64], cell_index: &[i64]) -> Self {
        let mut order: Vec<usize> = (0..cell_index.len()).collect();
        order.sort_by_key(|&k| (cell_index[k], k));
        let mut cell_start = vec![0usize; cells + 1];
        for &c in cell_index {
            cell_start[c as usize + 1] += 1;
        }
        for c in 0..cells {
            cell_start[c + 1] += cell_start[c];
        }
        let points = order
            .iter()
            .map(|&k| {
                // point_index = ((bn·D + d)·fH·fW + pixel-in-image)
                let p = point_index[k] as usize;
                let (bn_d, pix) = (p / fhw, p % fhw);
                let (bn, d) = (bn_d / depth_bins, bn_d % depth_bins);
                ((bn * fhw + pix) as u32, d as u16)
            })
            .collect();
        Self { cells, cell_start, points }
    }
}

/// LSS view transform (spec §3.2): depth net, softmax over depth bins, outer product with the
/// context, sum-pooling into the BEV grid.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewTransformer {
    pub depth_net: FloatConv,
    pub depth_bins: usize,
    pub out_channels: usize,
    /// `[dx, dy, dz]`.
    pub grid: [usize; 3],
    /// The geometry the pooling plan is computed from.
    pub lss: LssConfig,
}

impl ViewTransformer {
    /// `feat`: `(B·N, fH, fW, C_in)`; returns the BEV map `(B, Dy, Dx, Dz·C)`.
    pub fn forward(&self, isa: Isa, feat: &Tensor, plan: &PoolPlan, batch: usize) -> Tensor {
        self.pool(&self.depth_and_context(isa, feat), plan, batch)
    }

    /// The depth net with the softmax over its first `D` channels (the rest is the context).
    pub fn depth_and_context(&self, isa: Isa, feat: &Tensor) -> Tensor {
        let mut x = self.depth_net.forward(isa.kernels(), feat, Epilogue::default());
        softmax_depth(&mut x, self.depth_bins, self.out_channels);
        x
    }

    /// Sum-pools `depth ⊗ context` (from `depth_and_context`, all cameras) into the BEV grid.
    pub fn pool(&self, x: &Tensor, plan: &PoolPlan, batch: usize) -> Tensor {
        pool_bev(x, plan, batch, self.depth_bins, self.out_channels, self.grid)
    }
}

/// The softmax over the first `d` channels of every pixel of `x` (`d` depth logits, then `c`
/// context channels), in place.
pub fn softmax_depth(x: &mut Tensor, d: usize, c: usize) {
    {
        let stride = d + c;
        x.data.par_chunks_mut(stride).for_each(|px| {
            let depth = &mut px[..d];
            let max = depth.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
            let mut sum = 0.0f32;
            for v in depth.iter_mut() {
                *v = (*v - max).exp();
                sum += *v;
            }
            for v in depth.iter_mut() {
                *v /= sum;
            }
        });
    }
}

/// The cell rows `(cells, C)` of the pooling (cells in the plan's `(B, Dz, Dy, Dx)` order):
/// each cell's `Σ depth·context` over its points, gathered per cell in parallel, in the points'
/// order. A voxel network keeps them as its `Dz` slices (`voxel_net`).
pub fn pool_cells(x: &Tensor, plan: &PoolPlan, d: usize, c: usize) -> Vec<f32> {
    let stride = d + c;
    let mut rows = vec![0.0f32; plan.cells * c];
    rows.par_chunks_mut(c).enumerate().for_each(|(cell, dst)| {
        for &(pix, bin) in &plan.points[plan.cell_start[cell]..plan.cell_start[cell + 1]] {
            let px = &x.data[pix as usize * stride..][..stride];
            let w = px[bin as usize];
            for (o, &v) in dst.iter_mut().zip(&px[d..]) {
                *o += w * v;
            }
        }
    });
    rows
}

/// Sum-pools `depth ⊗ context` (`x` from [`softmax_depth`], all cameras) into the BEV grid
/// `[dx, dy, dz]` along `plan`: the BEV map `(B, Dy, Dx, Dz·C)`.
pub fn pool_bev(x: &Tensor, plan: &PoolPlan, batch: usize, d: usize, c: usize, grid: [usize; 3]) -> Tensor {
    {
        let [dx, dy, dz] = grid;
        assert_eq!(plan.cells, batch * dz * dy * dx, "pool plan does not match the grid");
        let rows = pool_cells(x, plan, d, c);
        // (B, Dz, Dy, Dx, C) → NHWC (B, Dy, Dx, Dz·C) (`cat(unbind(z), 1)`).
        let mut bev = Tensor::zeros(batch, dy, dx, dz * c);
        for b in 0..batch {
            for z in 0..dz {
                for yx in 0..dy * dx {
                    let src = &rows[((b * dz + z) * dy * dx + yx) * c..][..c];
                    bev.data[(b * dy * dx + yx) * dz * c + z * c..][..c].copy_from_slice(src);
                }
            }
        }
        bev
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum StageBlock {
    Float(FloatBlock),
    Binary(BinaryBlock),
    Module(BinModule),
}

impl StageBlock {
    pub fn forward(&self, isa: Isa, x: &Tensor) -> Tensor {
        match self {
            StageBlock::Float(b) => b.forward(isa, x),
            StageBlock::Binary(b) => b.forward(isa, x),
            StageBlock::Module(m) => m.forward(isa, x),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum NeckLayer {
    /// A float conv (BN folded), with ReLU when `relu`.
    Conv {
        conv: FloatConv,
        relu: bool,
    },
    Module(BinModule),
    /// Bilinear ×2, align_corners = True (the float neck's `nn.Upsample`).
    Upsample2,
}

/// `FPN_LSS` / `Binary_FPN_LSS_BDC_Up`: the deepest stage upsampled ×4 (bilinear with
/// align_corners, or two binary `_Up`s), concatenated with the first stage, then `conv`, then `up2`.
#[derive(Debug, Clone, PartialEq)]
pub struct BevNeck {
    pub up: Vec<BinModule>,
    pub conv: Vec<NeckLayer>,
    pub up2: Vec<NeckLayer>,
}

fn run_neck(isa: Isa, layers: &[NeckLayer], x: Tensor) -> Tensor {
    layers.iter().fold(x, |h, l| run_neck_layer(isa, l, h))
}

/// One layer of a BEV neck (public for per-layer profiles).
pub fn run_neck_layer(isa: Isa, layer: &NeckLayer, h: Tensor) -> Tensor {
    match layer {
        NeckLayer::Conv { conv, relu } => conv.forward(isa.kernels(), &h, Epilogue { residual: None, relu: *relu }),
        NeckLayer::Module(m) => m.forward_owned(isa, h),
        NeckLayer::Upsample2 => ops::resize_bilinear(&h, 2 * h.h, 2 * h.w, true),
    }
}

impl BevNeck {
    pub fn forward(&self, isa: Isa, first: &Tensor, deepest: &Tensor) -> Tensor {
        self.forward_owned(isa, first.clone(), deepest.clone())
    }

    /// As [`forward`](Self::forward), taking its inputs: each is freed once read.
    pub fn forward_owned(&self, isa: Isa, first: Tensor, deepest: Tensor) -> Tensor {
        let up = if self.up.is_empty() {
            ops::resize_bilinear(&deepest, 4 * deepest.h, 4 * deepest.w, true)
        } else {
            self.up.iter().fold(deepest, |h, u| u.forward_owned(isa, h))
        };
        let x = ops::concat(&first, &up);
        drop((first, up));
        run_neck(isa, &self.up2, run_neck(isa, &self.conv, x))
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum FinalConv {
    /// 3×3 conv with bias, then ReLU.
    Float(FloatConv),
    Binary(BinModule),
}

/// `BEVOCCHead2D`: final conv, then per BEV cell `Linear → Softplus → Linear` to Dz × classes.
#[derive(Debug, Clone, PartialEq)]
pub struct OccHead {
    pub final_conv: FinalConv,
    pub hidden: FloatConv,
    pub out: FloatConv,
    pub dz: usize,
    pub num_classes: usize,
}

impl OccHead {
    /// Logits `(B, Dx, Dy, Dz, classes)`, flattened (the training graph's layout). The MLP runs
    /// on blocks of BEV rows, so its wide hidden layer never exists for the whole grid.
    pub fn forward(&self, isa: Isa, x: &Tensor) -> Vec<f32> {
        let f = match &self.final_conv {
            FinalConv::Float(c) => c.forward(isa.kernels(), x, Epilogue { residual: None, relu: true }),
            FinalConv::Binary(m) => m.forward(isa, x),
        };
        let (b, dy, dx, c) = (f.n, f.h, f.w, f.c);
        let k = self.out.co;
        let kern = isa.kernels();
        if self.hidden.runs_f32_pointwise(kern, &f) && self.out.runs_f32_pointwise(kern, &f) {
            return self.mlp_fused(kern, &f);
        }
        let mut logits = vec![0.0f32; b * dy * dx * k];
        const ROWS: usize = 16;
        for bi in 0..b {
            for y0 in (0..dy).step_by(ROWS) {
                let rows = ROWS.min(dy - y0);
                let start = (bi * dy + y0) * dx * c;
                let block = Tensor::from_vec(1, rows, dx, c, f.data[start..start + rows * dx * c].to_vec());
                // Softplus on each finished tile while it is in cache (issue 24, item 3).
                let h = self.hidden.forward_then(isa.kernels(), &block, Epilogue::default(), &|_, rows| ops::softplus_slice(rows));
                let o = self.out.forward(isa.kernels(), &h, Epilogue::default());
                // NHWC (rows, Dx, K) → (B, Dx, Dy, K).
                for y in 0..rows {
                    for xx in 0..dx {
                        let src = &o.data[(y * dx + xx) * k..][..k];
                        logits[((bi * dx + xx) * dy + y0 + y) * k..][..k].copy_from_slice(src);
                    }
                }
            }
        }
        logits
    }

    /// The MLP in f32 on blocks of [`MLP_PIXELS`] output rows at a time, each block through
    /// both layers on one thread: its input rows gathered in the logits' `(B, Dx, Dy)` order,
    /// the hidden layer (twice the channels) and its softplus kept in L2, the output layer
    /// written straight into the logits. The same bits as the two convs run one after the other
    /// (each row's sums do not depend on the blocking); the wide hidden activation of the whole
    /// grid never exists, and no pass transposes the logits.
    fn mlp_fused(&self, k: &Kernels, f: &Tensor) -> Vec<f32> {
        let (b, dy, dx, c) = (f.n, f.h, f.w, f.c);
        let (hid, n) = (self.hidden.co, self.out.co);
        let (hp, op) = (self.hidden.panels(), self.out.panels());
        let mut logits = vec![0.0f32; b * dy * dx * n];
        logits.par_chunks_mut(MLP_PIXELS * n).enumerate().for_each_init(
            || (vec![0.0f32; MLP_PIXELS * c], vec![0.0f32; MLP_PIXELS * hid]),
            |(a, h), (t, dst)| {
                let rows = dst.len() / n;
                for q in 0..rows {
                    // Logits row r = (bi·Dx + x)·Dy + y reads BEV pixel (bi, y, x).
                    let r = t * MLP_PIXELS + q;
                    let (bi, x, y) = (r / (dx * dy), r / dy % dx, r % dy);
                    a[q * c..(q + 1) * c].copy_from_slice(&f.data[((bi * dy + y) * dx + x) * c..][..c]);
                }
                self.hidden.pointwise_rows(k, &hp, a, rows, h);
                ops::softplus_slice(&mut h[..rows * hid]);
                self.out.pointwise_rows(k, &op, h, rows, dst);
            },
        );
        logits
    }
}

/// Output rows per task of [`OccHead::mlp_fused`]: 128 pixels keep a task's input, hidden
/// and output rows (256 + 512 + 288 channels: 528 KiB) within a 1 MiB L2, and give the two
/// threads 625 tasks of a 200 × 200 grid to balance.
const MLP_PIXELS: usize = 128;

/// One layer in front of a `CenterHead` output conv, or of its shared conv: a float
/// `ConvModule` (3×3, BN folded, ReLU) or the binary unit that replaces it.
#[derive(Debug, Clone, PartialEq)]
pub enum HeadConv {
    Float(FloatConv),
    Binary(BinModule),
}

impl HeadConv {
    pub fn forward(&self, isa: Isa, x: &Tensor) -> Tensor {
        match self {
            HeadConv::Float(c) => c.forward(isa.kernels(), x, Epilogue { residual: None, relu: true }),
            HeadConv::Binary(m) => m.forward(isa, x),
        }
    }
}

/// The output maps of BEVDet's head, in the authors' order (docs/bdc-det-spec.md §1.3).
pub const CENTER_HEAD_OUTPUTS: [&str; 6] = ["reg", "height", "dim", "rot", "vel", "heatmap"];

/// BEVDet's `CenterHead` (one task): the shared conv (one float `ConvModule`, or the binarized
/// heads' two halving units), then per output its first layer and a float 3×3 conv with bias
/// (the last layer stays full precision in every variant).
#[derive(Debug, Clone, PartialEq)]
pub struct CenterHead {
    pub shared: Vec<HeadConv>,
    /// [`CENTER_HEAD_OUTPUTS`] in order.
    pub heads: Vec<(HeadConv, FloatConv)>,
}

impl CenterHead {
    /// The six maps `(B, H, W, c)` (NHWC), raw: heatmap logits, log sizes, (sin, cos).
    pub fn forward(&self, isa: Isa, x: &Tensor) -> Vec<Tensor> {
        let mut shared: Option<Tensor> = None;
        for c in &self.shared {
            shared = Some(c.forward(isa, shared.as_ref().unwrap_or(x)));
        }
        let s = shared.as_ref().unwrap_or(x);
        self.heads.iter().map(|(first, out)| out.forward(isa.kernels(), &first.forward(isa, s), Epilogue::default())).collect()
    }
}

/// BEVDetOCC (paper eq. 1): `O = H(E_BEV(T(E_2D(I))))`; with a [`CenterHead`], BEVDet (paper
/// Table 3), the same parts up to the BEV neck.
#[derive(Debug, Clone, PartialEq)]
pub struct Network<H = OccHead> {
    pub img_backbone: ResNet,
    pub img_neck: ImgNeck,
    pub view_transformer: ViewTransformer,
    pub bev_backbone: Vec<Vec<StageBlock>>,
    pub bev_neck: BevNeck,
    pub head: H,
    /// `[H, W]` of the network's input images.
    pub input_size: [usize; 2],
}

/// Every intermediate, for agreement checks.
pub struct NetworkOutput {
    pub neck: Tensor,
    pub bev: Tensor,
    pub bev_backbone: Vec<Tensor>,
    pub bev_neck: Tensor,
    pub logits: Vec<f32>,
}

impl<H> Network<H> {
    /// The BEV neck's output of `images` images (see [`Network::logits`]): the head's input.
    pub fn bev_features(&self, isa: Isa, images: usize, image: &dyn Fn(usize) -> Tensor, plan: &PoolPlan, batch: usize) -> Tensor {
        let (_, lifted) = self.image_branch(isa, images, image, false);
        let bev = self.view_transformer.pool(&lifted, plan, batch);
        drop(lifted);
        // The neck reads the first stage's output and the deepest; the second stage reads the
        // first by reference, so neither is copied (one copy for a one-stage backbone).
        let (first_stage, rest) = self.bev_backbone.split_first().expect("a BEV backbone stage");
        let first = first_stage.iter().fold(bev, |h, b| b.forward(isa, &h));
        let mut deepest: Option<Tensor> = None;
        for stage in rest {
            let x = deepest.take();
            let input = x.as_ref().unwrap_or(&first);
            deepest = Some(match stage.split_first() {
                Some((b0, more)) => more.iter().fold(b0.forward(isa, input), |h, b| b.forward(isa, &h)),
                None => input.clone(),
            });
        }
        let deepest = deepest.unwrap_or_else(|| first.clone());
        self.bev_neck.forward_owned(isa, first, deepest)
    }

    /// The image branch: the ResNet's early stages one camera at a time (their
    /// full-resolution activations then exist for one image, not six, which bounds the
    /// engine's peak memory) and its late ones on all cameras at once
    /// ([`ResNet::forward_images`]); then the image neck and the depth net on all cameras, so that each of their convs runs once per frame with
    /// six times the rows (the neck's 1 × 1s are small GEMMs: 704 rows a camera, and a BDC
    /// unit's bit-plane weights are expanded once, not six times). Per-pixel ops and
    /// per-image pools, so the same values either way. `keep_neck`: also return the neck's
    /// output (the agreement checks).
    fn image_branch(&self, isa: Isa, images: usize, image: &dyn Fn(usize) -> Tensor, keep_neck: bool) -> (Option<Tensor>, Tensor) {
        let feats = self.img_backbone.forward_images(isa, images, image);
        let neck = self.img_neck.forward(isa, &feats);
        drop(feats);
        let lifted = self.view_transformer.depth_and_context(isa, &neck);
        (keep_neck.then_some(neck), lifted)
    }
}

/// BEVDet in the engine.
pub type DetNetwork = Network<CenterHead>;

impl Network<CenterHead> {
    /// The head's six maps (NHWC) of `images` images, as [`Network::logits`] runs the rest.
    pub fn maps(&self, isa: Isa, images: usize, image: &dyn Fn(usize) -> Tensor, plan: &PoolPlan, batch: usize) -> Vec<Tensor> {
        let neck = self.bev_features(isa, images, image, plan, batch);
        self.head.forward(isa, &neck)
    }
}

impl Network {
    /// `imgs`: `(B·N, H, W, 3)` normalised BGR, NHWC. Every intermediate is kept for the
    /// agreement checks; [`logits`](Self::logits) is the deployment path.
    pub fn forward(&self, isa: Isa, imgs: &Tensor, plan: &PoolPlan, batch: usize) -> NetworkOutput {
        let per_image = imgs.h * imgs.w * imgs.c;
        let image = |i: usize| Tensor::from_vec(1, imgs.h, imgs.w, imgs.c, imgs.data[i * per_image..(i + 1) * per_image].to_vec());
        let (neck, lifted) = self.image_branch(isa, imgs.n, &image, true);
        let bev = self.view_transformer.pool(&lifted, plan, batch);
        drop(lifted);
        let (bev_backbone, bev_neck, logits) = self.bev_encoder_and_head(isa, &bev);
        NetworkOutput { neck: neck.expect("kept"), bev, bev_backbone, bev_neck, logits }
    }

    /// The logits only, of `images` images (`image(i)`: image `i` as a `(1, H, W, 3)` NHWC
    /// tensor, made when its turn comes): the same values as [`forward`](Self::forward)'s,
    /// with every intermediate freed as soon as the next part has read it and none copied
    /// (the input, the image neck's outputs, the BEV map and the BEV backbone's inner stages
    /// are not alive at the BEV neck's 200 × 200 peak: issue 24's peak-memory target).
    pub fn logits(&self, isa: Isa, images: usize, image: &dyn Fn(usize) -> Tensor, plan: &PoolPlan, batch: usize) -> Vec<f32> {
        let neck = self.bev_features(isa, images, image, plan, batch);
        self.head.forward(isa, &neck)
    }

    /// From the BEV map: the BEV backbone's stages, the BEV neck's output and the logits.
    pub fn bev_encoder_and_head(&self, isa: Isa, bev: &Tensor) -> (Vec<Tensor>, Tensor, Vec<f32>) {
        let mut h = bev.clone();
        let mut stages = Vec::new();
        for stage in &self.bev_backbone {
            for b in stage {
                h = b.forward(isa, &h);
            }
            stages.push(h.clone());
        }
        let bev_neck = self.bev_neck.forward(isa, &stages[0], &stages[stages.len() - 1]);
        let logits = self.head.forward(isa, &bev_neck);
        (stages, bev_neck, logits)
    }
}

/// Appends `t` to `acc` along the batch axis, `acc` sized for `images` images when it starts.
fn append(acc: &mut Option<Tensor>, mut t: Tensor, images: usize) {
    match acc {
        None => {
            // Room for all `images` at once: growing by doubling copied the batch so far at
            // each step (the stride-16 stage's 35 MB for six cameras, twice over).
            t.data.reserve_exact(t.data.len() * images.saturating_sub(t.n));
            *acc = Some(t)
        }
        Some(a) => {
            assert_eq!([a.h, a.w, a.c], [t.h, t.w, t.c], "per-image outputs differ in shape");
            a.data.extend_from_slice(&t.data);
            a.n += t.n;
        }
    }
}
