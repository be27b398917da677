//! BEVDet-Occ in the engine (paper Table 1's 3D-convolution baseline; FlashOcc's
//! `configs/bevdet_occ/bevdet-occ-r50.py`, docs/bdc-det-spec.md §5; the training graph's
//! `bdc_nn::net::bevdet_occ3d`): the image encoder and view transformer of the other networks,
//! then the uncollapsed voxel feature through `CustomResNet3D`, `LSSFPN3D` and `BEVOCCHead3D`.
//!
//! A voxel feature `(C, Dz, Dy, Dx)` is held as `Dz` NHWC slices, `Tensor { n: Dz, h: Dy, w: Dx,
//! c: C }` (batch 1: the view transform's cell rows are exactly this layout), so that a
//! `k × k × k` convolution is `k` two-dimensional `k × k` convolutions, one per depth tap, each
//! over the batch of input slices that tap reads, summed through the GEMM's residual epilogue:
//! the engine's float convs (and their Winograd path) run the 3-D network unchanged. The sums
//! run in another order than the training graph's one 27-tap dot, so the values differ by
//! rounding (tested against it).
use crate::fconv::{Affine, Epilogue, FloatConv};
use crate::isa::Isa;
use crate::kernels::table::Kernels;
use crate::net::{pool_cells, ImgNeck, PoolPlan, ResNet, ViewTransformer};
use crate::ops;
use crate::tensor::Tensor;
use rayon::prelude::*;

/// `nn.Conv3d` (cubic kernel `k`, padding `k / 2`, one stride on all three axes) with its BN
/// folded: one 2-D conv per depth tap.
#[derive(Debug, Clone, PartialEq)]
pub struct Conv3d {
    /// `taps[kz]`: the `(co, ci, ky, kx)` slice of the weights at depth `kz`, BN scale folded;
    /// the bias (and BN shift) only in the centre tap's, which every output slice reads.
    pub taps: Vec<FloatConv>,
    pub stride: usize,
}

impl Conv3d {
    /// From PyTorch `(co, ci, kz, ky, kx)` weights, an optional bias and an optional BN.
    pub fn from_oidhw(weight: &[f32], bias: Option<&[f32]>, bn: Option<&Affine>, co: usize, ci: usize, k: usize, stride: usize) -> Self {
        assert_eq!(weight.len(), co * ci * k * k * k, "conv3d weight does not match its shape");
        let centre = k / 2;
        let taps = (0..k)
            .map(|kz| {
                let mut w = vec![0.0f32; co * ci * k * k];
                for o in 0..co {
                    let s = bn.map_or(1.0, |a| a.scale[o]);
                    for i in 0..ci {
                        for t in 0..k * k {
                            w[(o * ci + i) * k * k + t] = weight[((o * ci + i) * k + kz) * k * k + t] * s;
                        }
                    }
                }
                let b: Vec<f32> = if kz == centre {
                    (0..co)
                        .map(|o| {
                            let b = bias.map_or(0.0, |b| b[o]);
                            bn.map_or(b, |a| b * a.scale[o] + a.shift[o])
                        })
                        .collect()
                } else {
                    vec![0.0; co]
                };
                FloatConv::from_oihw(&w, Some(&b), None, co, ci, k, stride, k / 2)
            })
            .collect();
        Self { taps, stride }
    }

    pub fn k(&self) -> usize {
        self.taps.len()
    }
    pub fn ci(&self) -> usize {
        self.taps[0].ci
    }
    pub fn co(&self) -> usize {
        self.taps[0].co
    }

    /// Output slices for `dz` input slices.
    pub fn out_depth(&self, dz: usize) -> usize {
        (dz + 2 * (self.k() / 2)).saturating_sub(self.k()) / self.stride + 1
    }

    /// `relu(conv(x) + identity)`: each depth tap's 2-D conv over the input slices it reads,
    /// added into the output slices it feeds (zero padding along depth: a tap past either end
    /// reads nothing).
    pub fn forward(&self, k: &Kernels, x: &Tensor, identity: Option<&Tensor>, relu: bool) -> Tensor {
        assert_eq!(x.c, self.ci(), "conv3d: input has {} channels, weights expect {}", x.c, self.ci());
        let (kd, pad, s) = (self.k(), self.k() / 2, self.stride);
        let dz_out = self.out_depth(x.n);
        let (ho, wo) = self.taps[0].out_size(x.h, x.w);
        let plane_in = x.h * x.w * x.c;
        let plane_out = ho * wo * self.co();
        let mut acc = match identity {
            Some(id) => {
                assert_eq!(id.shape(), [dz_out, ho, wo, self.co()], "conv3d: identity shape");
                id.clone()
            }
            None => Tensor::zeros(dz_out, ho, wo, self.co()),
        };
        // The centre tap first (it covers every output slice), then the others.
        let order = std::iter::once(pad).chain((0..kd).filter(|&t| t != pad));
        for kz in order {
            // Output slice `zo` reads input slice `zo·s + kz − pad`, where that exists.
            let reads = |zo: usize| (zo * s + kz).checked_sub(pad).filter(|&zi| zi < x.n);
            let Some(first) = (0..dz_out).find(|&zo| reads(zo).is_some()) else { continue };
            let last = (0..dz_out).rev().find(|&zo| reads(zo).is_some()).expect("a first one exists");
            let outs = last + 1 - first;
            let mut input = Vec::with_capacity(outs * plane_in);
            for zo in first..=last {
                let zi = reads(zo).expect("inside the range");
                input.extend_from_slice(&x.data[zi * plane_in..(zi + 1) * plane_in]);
            }
            let input = Tensor::from_vec(outs, x.h, x.w, x.c, input);
            let range = first * plane_out..(last + 1) * plane_out;
            let y = self.taps[kz].forward(k, &input, Epilogue { residual: Some(&acc.data[range.clone()]), relu: false });
            acc.data[range].copy_from_slice(&y.data);
        }
        if relu {
            acc.data.par_chunks_mut(4096).for_each(|c| c.iter_mut().for_each(|v| *v = v.max(0.0)));
        }
        acc
    }
}

/// `BasicBlock3D`: `relu(conv2(relu(conv1(x))) + downsample(x) or x)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Block3d {
    pub conv1: Conv3d,
    pub conv2: Conv3d,
    pub downsample: Option<Conv3d>,
}

impl Block3d {
    pub fn forward(&self, k: &Kernels, x: &Tensor) -> Tensor {
        let identity = self.downsample.as_ref().map(|d| d.forward(k, x, None, false));
        let h = self.conv1.forward(k, x, None, true);
        self.conv2.forward(k, &h, Some(identity.as_ref().unwrap_or(x)), true)
    }
}

/// `nn.Upsample(scale_factor = s, mode = 'trilinear', align_corners = True)` on a voxel
/// feature: bilinear within each slice, then linear between slices, with PyTorch's taps.
pub fn trilinear_align_corners(x: &Tensor, s: usize) -> Tensor {
    let xy = ops::resize_bilinear(x, x.h * s, x.w * s, true);
    let dz = x.n * s;
    let plane = xy.h * xy.w * xy.c;
    let mut out = Tensor::zeros(dz, xy.h, xy.w, xy.c);
    out.data.par_chunks_mut(plane).enumerate().for_each(|(zo, dst)| {
        let (z0, z1, t) = ops::bilinear_taps(zo, dz, x.n, true);
        let (a, b) = (&xy.data[z0 * plane..][..plane], &xy.data[z1 * plane..][..plane]);
        for ((o, &a), &b) in dst.iter_mut().zip(a).zip(b) {
            *o = a * (1.0 - t) + b * t;
        }
    });
    out
}

/// `LSSFPN3D`: `relu(conv(cat[x8, up×2(x16), up×4(x32)]))`, a 1 × 1 × 1 ConvModule.
#[derive(Debug, Clone, PartialEq)]
pub struct Fpn3d {
    pub conv: Conv3d,
}

impl Fpn3d {
    pub fn forward(&self, k: &Kernels, stages: &[Tensor]) -> Tensor {
        let [x8, x16, x32] = stages else { panic!("LSSFPN3D reads three stages, got {}", stages.len()) };
        let x = ops::concat(&ops::concat(x8, &trilinear_align_corners(x16, 2)), &trilinear_align_corners(x32, 4));
        self.conv.forward(k, &x, None, true)
    }
}

/// `BEVOCCHead3D`: a 3 × 3 × 3 conv with bias and ReLU, then `Linear → Softplus → Linear` per voxel.
#[derive(Debug, Clone, PartialEq)]
pub struct OccHead3d {
    pub final_conv: Conv3d,
    pub hidden: FloatConv,
    pub out: FloatConv,
    pub num_classes: usize,
}

impl OccHead3d {
    /// Logits `(Dx, Dy, Dz, classes)`, flattened (the training graph's `permute(0, 4, 3, 2, 1)`).
    pub fn forward(&self, k: &Kernels, x: &Tensor) -> Vec<f32> {
        let f = self.final_conv.forward(k, x, None, true);
        let h = self.hidden.forward_then(k, &f, Epilogue::default(), &|_, rows| ops::softplus_slice(rows));
        drop(f);
        let o = self.out.forward(k, &h, Epilogue::default());
        let (dz, dy, dx, n) = (o.n, o.h, o.w, self.num_classes);
        let mut logits = vec![0.0f32; o.data.len()];
        logits.par_chunks_mut(dy * dz * n).enumerate().for_each(|(xx, dst)| {
            for y in 0..dy {
                for z in 0..dz {
                    dst[(y * dz + z) * n..][..n].copy_from_slice(&o.data[((z * dy + y) * dx + xx) * n..][..n]);
                }
            }
        });
        logits
    }
}

/// BEVDet-Occ: image backbone and neck, the LSS view transformer keeping `Dz`, the 3-D BEV
/// encoder and head.
#[derive(Debug, Clone, PartialEq)]
pub struct VoxelNetwork {
    pub img_backbone: ResNet,
    pub img_neck: ImgNeck,
    pub view_transformer: ViewTransformer,
    pub bev_backbone: Vec<Vec<Block3d>>,
    pub bev_neck: Fpn3d,
    pub head: OccHead3d,
    /// `[H, W]` of the network's input images.
    pub input_size: [usize; 2],
}

impl VoxelNetwork {
    /// The logits `(Dx, Dy, Dz, classes)` of one sample's `images` images (`image(i)`: image
    /// `i` as a `(1, H, W, 3)` NHWC tensor).
    pub fn logits(&self, isa: Isa, images: usize, image: &dyn Fn(usize) -> Tensor, plan: &PoolPlan) -> Vec<f32> {
        let k = isa.kernels();
        let voxels = self.voxels(isa, images, image, plan);
        let mut stages = Vec::new();
        let mut h = voxels;
        for stage in &self.bev_backbone {
            for b in stage {
                h = b.forward(k, &h);
            }
            stages.push(h.clone());
        }
        drop(h);
        let neck = self.bev_neck.forward(k, &stages);
        drop(stages);
        self.head.forward(k, &neck)
    }

    /// The view transform's voxel feature as `Dz` slices `(Dz, Dy, Dx, C)` (batch 1).
    pub fn voxels(&self, isa: Isa, images: usize, image: &dyn Fn(usize) -> Tensor, plan: &PoolPlan) -> Tensor {
        let feats = self.img_backbone.forward_images(isa, images, image);
        let neck = self.img_neck.forward(isa, &feats);
        drop(feats);
        let lifted = self.view_transformer.depth_and_context(isa, &neck);
        drop(neck);
        let vt = &self.view_transformer;
        let [dx, dy, dz] = vt.grid;
        assert_eq!(plan.cells, dz * dy * dx, "the pool plan is not one sample's grid");
        let rows = pool_cells(&lifted, plan, vt.depth_bins, vt.out_channels);
        Tensor::from_vec(dz, dy, dx, vt.out_channels, rows)
    }

    /// Whether the parts chain: each layer's input channels are what the one before makes, and
    /// the neck's three stages and strides are what `LSSFPN3D` reads. A file that passes runs
    /// without a shape panic.
    pub fn check_shapes(&self) -> Result<(), String> {
        let vt = &self.view_transformer;
        if self.bev_backbone.len() != 3 || self.bev_backbone.iter().any(|s| s.is_empty()) {
            return Err(format!("the 3-D BEV backbone has {} stages; LSSFPN3D reads three", self.bev_backbone.len()));
        }
        let mut c = vt.out_channels;
        let mut strides = Vec::new();
        let mut stage_channels = Vec::new();
        for (s, stage) in self.bev_backbone.iter().enumerate() {
            let mut stride = 1;
            for (j, b) in stage.iter().enumerate() {
                let name = format!("layers.{s}.{j}");
                let convs = [Some(&b.conv1), Some(&b.conv2), b.downsample.as_ref()];
                for cv in convs.iter().flatten() {
                    if cv.taps.is_empty()
                        || cv.taps.iter().any(|t| t.k != cv.k() || t.ci != cv.ci() || t.co != cv.co() || t.stride != cv.stride)
                    {
                        return Err(format!("{name}: a 3-D conv whose depth taps differ"));
                    }
                }
                if b.conv1.ci() != c || b.conv2.ci() != b.conv1.co() || b.conv2.stride != 1 {
                    return Err(format!("{name}: {} → {} → {} channels after {c}", b.conv1.ci(), b.conv1.co(), b.conv2.co()));
                }
                match &b.downsample {
                    Some(d) if d.ci() != c || d.co() != b.conv2.co() || d.stride != b.conv1.stride || d.k() != b.conv1.k() => {
                        return Err(format!("{name}: its downsample does not match the block"));
                    }
                    None if b.conv1.stride != 1 || c != b.conv2.co() => return Err(format!("{name}: a strided block without downsample")),
                    _ => {}
                }
                stride *= b.conv1.stride;
                c = b.conv2.co();
            }
            strides.push(stride);
            stage_channels.push(c);
        }
        if strides[1] != 2 || strides[2] != 2 {
            return Err(format!("the BEV backbone's stage strides {strides:?}; LSSFPN3D upsamples its stages ×2 and ×4"));
        }
        let [dx, dy, dz] = vt.grid;
        let s0 = strides[0];
        if dx % (4 * s0) != 0 || dy % (4 * s0) != 0 || dz % (4 * s0) != 0 {
            return Err(format!("the voxel grid {:?} is not divisible by the BEV backbone's stride {}", vt.grid, 4 * s0));
        }
        let neck = &self.bev_neck.conv;
        if neck.ci() != stage_channels.iter().sum::<usize>() || neck.k() != 1 || neck.stride != 1 {
            return Err(format!("the neck reads {} channels, the stages make {:?}", neck.ci(), stage_channels));
        }
        let h = &self.head;
        if h.final_conv.ci() != neck.co() || h.final_conv.stride != 1 || h.hidden.ci != h.final_conv.co() || h.out.ci != h.hidden.co {
            return Err("the head's layers do not chain".into());
        }
        if h.out.co != h.num_classes || h.hidden.k != 1 || h.out.k != 1 {
            return Err(format!("the head's output conv makes {} values, the head has {} classes", h.out.co, h.num_classes));
        }
        Ok(())
    }
}
