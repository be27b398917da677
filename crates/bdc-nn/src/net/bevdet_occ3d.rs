//! BEVDet-Occ (paper Table 1's 3D-convolution baseline; FlashOcc's
//! `configs/bevdet_occ/bevdet-occ-r50.py`, docs/bdc-det-spec.md §5): the occupancy networks'
//! image encoder and LSS view transformer without the z collapse (`collapse_z = False`, a
//! `(B, C, Dz, Dy, Dx)` voxel feature), `CustomResNet3D` (`BasicBlock3D`s of 3×3×3 convs, every
//! stage's first block with a 3×3×3 downsample), `LSSFPN3D` (the ×2 and ×4 trilinear upsamples,
//! `align_corners = True`, concatenated with the first stage, a 1×1×1 ConvModule) and
//! `BEVOCCHead3D` (a 3×3×3 conv with bias and ReLU, then `Linear → Softplus → Linear` per voxel).
//! Keys as the authors' modules name them (`conv1.conv.weight`, `conv1.bn.*`, `downsample.conv.*`).
use super::bevdet_occ::{check_images, image_encoder, ImgNeck};
use super::config::ModelConfig;
use super::head::{Linear, MlpLayer};
use super::lss::{CameraGeometry, LssConfig, LssViewTransformer};
use super::resnet::ImgBackbone;
use crate::error::{NnError, Result};
use crate::layers::conv3d::{batch_norm_3d, Conv3d};
use crate::layers::BatchNorm2d;
use burn::module::Module;
use burn::tensor::activation::{relu, softplus};
use burn::tensor::{Device, Tensor, TensorData};

/// mmcv's `ConvModule(Conv3d, BN3d)` without bias (the activation is applied by the caller).
#[derive(Module, Debug)]
pub struct Conv3dBn {
    pub conv: Conv3d,
    pub bn: BatchNorm2d,
}

impl Conv3dBn {
    pub fn new(ci: usize, co: usize, k: usize, stride: usize, device: &Device) -> Self {
        Self { conv: Conv3d::new(ci, co, k, stride, k / 2, false, device), bn: BatchNorm2d::new(co, device) }
    }

    pub fn forward(&self, x: Tensor<5>) -> Tensor<5> {
        batch_norm_3d(&self.bn, self.conv.forward(x))
    }
}

/// `BasicBlock3D`: `relu(conv2(relu(conv1(x))) + downsample(x) or x)`.
#[derive(Module, Debug)]
pub struct BasicBlock3D {
    pub conv1: Conv3dBn,
    pub conv2: Conv3dBn,
    pub downsample: Option<Conv3dBn>,
}

impl BasicBlock3D {
    pub fn forward(&self, x: Tensor<5>) -> Tensor<5> {
        let identity = match &self.downsample {
            Some(d) => d.forward(x.clone()),
            None => x.clone(),
        };
        relu(self.conv2.forward(relu(self.conv1.forward(x))) + identity)
    }
}

/// `CustomResNet3D`: `layers.S.B`; every stage's output is returned (`backbone_output_ids`).
#[derive(Module, Debug)]
pub struct CustomResNet3D {
    pub layers: Vec<Vec<BasicBlock3D>>,
}

impl CustomResNet3D {
    pub fn new(c_in: usize, num_layer: &[usize], num_channels: &[usize], stride: &[usize], device: &Device) -> Self {
        let mut layers = Vec::new();
        let mut ci = c_in;
        for ((&n, &co), &s) in num_layer.iter().zip(num_channels).zip(stride) {
            let mut stage = vec![BasicBlock3D {
                conv1: Conv3dBn::new(ci, co, 3, s, device),
                conv2: Conv3dBn::new(co, co, 3, 1, device),
                // Also in stage 0, where ci = co and s = 1 (the authors' code always builds it).
                downsample: Some(Conv3dBn::new(ci, co, 3, s, device)),
            }];
            for _ in 1..n {
                stage.push(BasicBlock3D {
                    conv1: Conv3dBn::new(co, co, 3, 1, device),
                    conv2: Conv3dBn::new(co, co, 3, 1, device),
                    downsample: None,
                });
            }
            layers.push(stage);
            ci = co;
        }
        Self { layers }
    }

    pub fn forward(&self, x: Tensor<5>) -> Vec<Tensor<5>> {
        let mut h = x;
        let mut out = Vec::new();
        for stage in &self.layers {
            for b in stage {
                h = b.forward(h);
            }
            out.push(h.clone());
        }
        out
    }
}

/// `LSSFPN3D`: `conv(cat[x8, up×2(x16), up×4(x32)])` with a 1×1×1 ConvModule + ReLU.
#[derive(Module, Debug)]
pub struct LssFpn3D {
    pub conv: Conv3dBn,
}

impl LssFpn3D {
    pub fn new(ci: usize, co: usize, device: &Device) -> Self {
        Self { conv: Conv3dBn::new(ci, co, 1, 1, device) }
    }

    pub fn forward(&self, feats: &[Tensor<5>]) -> Tensor<5> {
        let [x8, x16, x32] = [feats[0].clone(), feats[1].clone(), feats[2].clone()];
        let x = Tensor::cat(vec![x8, trilinear_align_corners(x16, 2), trilinear_align_corners(x32, 4)], 1);
        relu(self.conv.forward(x))
    }
}

/// `nn.Upsample(scale_factor = s, mode = 'trilinear', align_corners = True)`, as one linear
/// interpolation per axis (separable), each a matmul with PyTorch's interpolation matrix, so
/// that it has a backward on every backend.
pub fn trilinear_align_corners(x: Tensor<5>, s: usize) -> Tensor<5> {
    let resize_last = |x: Tensor<5>| -> Tensor<5> {
        let [a, b, c, d, n] = x.dims();
        let m = crate::layers::ops::resize_matrix(n, n * s, true);
        let mt = Tensor::<2>::from_data(TensorData::new(m, [n * s, n]), &x.device()).transpose();
        x.reshape([a * b * c * d, n]).matmul(mt).reshape([a, b, c, d, n * s])
    };
    let x = resize_last(x);
    let x = resize_last(x.swap_dims(3, 4)).swap_dims(3, 4);
    resize_last(x.swap_dims(2, 4)).swap_dims(2, 4)
}

/// `BEVOCCHead3D`'s `final_conv`: a 3×3×3 conv with bias and no norm (ReLU after).
#[derive(Module, Debug)]
pub struct Conv3dModule {
    pub conv: Conv3d,
}

#[derive(Module, Debug)]
pub struct OccHead3D {
    pub final_conv: Conv3dModule,
    pub predicter: Vec<MlpLayer>,
    #[module(skip)]
    pub num_classes: usize,
}

impl OccHead3D {
    pub fn new(in_dim: usize, out_dim: usize, num_classes: usize, device: &Device) -> Self {
        Self {
            final_conv: Conv3dModule { conv: Conv3d::new(in_dim, out_dim, 3, 1, 1, true, device) },
            predicter: vec![
                MlpLayer::Linear(Linear::new(out_dim, 2 * out_dim, device)),
                MlpLayer::Softplus(super::bev_neck::Step { kind: super::bev_neck::StepKind::Softplus }),
                MlpLayer::Linear(Linear::new(2 * out_dim, num_classes, device)),
            ],
            num_classes,
        }
    }

    /// `(B, C, Dz, Dy, Dx)` → logits `(B, Dx, Dy, Dz, classes)` (`permute(0, 4, 3, 2, 1)`).
    pub fn forward(&self, x: Tensor<5>) -> Tensor<5> {
        let f = relu(self.final_conv.conv.forward(x));
        let [b, c, dz, dy, dx] = f.dims();
        let mut h = f.permute([0, 4, 3, 2, 1]).reshape([b * dx * dy * dz, c]);
        for layer in &self.predicter {
            h = match layer {
                MlpLayer::Linear(l) => l.forward(h),
                MlpLayer::Softplus(_) => softplus(h, 1.0),
            };
        }
        h.reshape([b, dx, dy, dz, self.num_classes])
    }
}

#[derive(Module, Debug)]
pub struct BevDetOcc3D {
    pub img_backbone: ImgBackbone,
    pub img_neck: ImgNeck,
    pub img_view_transformer: LssViewTransformer,
    pub img_bev_encoder_backbone: CustomResNet3D,
    pub img_bev_encoder_neck: LssFpn3D,
    pub occ_head: OccHead3D,
    #[module(skip)]
    pub lss: LssConfig,
}

pub struct Voxel3DOutput {
    pub logits: Tensor<5>,
    pub depth: Tensor<4>,
}

impl BevDetOcc3D {
    pub fn new(cfg: &ModelConfig, device: &Device) -> Result<Self> {
        cfg.validate()?;
        if !cfg.is_voxel() {
            return Err(NnError::Config("BevDetOcc3D needs the 3D BEV encoder (CustomResNet3D, LSSFPN3D, BEVOCCHead3D)".into()));
        }
        let (img_backbone, img_neck) = image_encoder(cfg, device)?;
        let bb = &cfg.img_bev_encoder_backbone;
        let nk = &cfg.img_bev_encoder_neck;
        let h = cfg.occ_head()?;
        let lss = cfg.lss();
        Ok(Self {
            img_backbone,
            img_neck,
            img_view_transformer: LssViewTransformer::new(&lss, device),
            img_bev_encoder_backbone: CustomResNet3D::new(bb.num_c_input, &bb.num_layer, &bb.num_channels, &bb.stride, device),
            img_bev_encoder_neck: LssFpn3D::new(nk.in_channels, nk.out_channels, device),
            occ_head: OccHead3D::new(h.in_dim, h.out_dim, h.num_classes, device),
            lss,
        })
    }

    /// `imgs`: `(B, N, 3, H, W)`, normalised, BGR (spec §3.2).
    pub fn forward(&self, imgs: Tensor<5>, geometry: &CameraGeometry) -> Result<Voxel3DOutput> {
        let [b, n, c, h, w] = check_images(imgs.dims(), &self.lss, geometry)?;
        let lifted = self.lss.lift(geometry)?;
        let neck = self.img_neck.forward(self.img_backbone.forward(imgs.reshape([b * n, c, h, w])));
        let lss = self.img_view_transformer.forward(neck, &lifted, b);
        // (B, Dz·C, Dy, Dx), z-major channel blocks → (B, C, Dz, Dy, Dx).
        let [dx, dy, dz] = self.img_view_transformer.grid_size;
        let ch = self.img_view_transformer.out_channels;
        let voxels = lss.bev.reshape([b, dz, ch, dy, dx]).swap_dims(1, 2);
        let stages = self.img_bev_encoder_backbone.forward(voxels);
        let feat = self.img_bev_encoder_neck.forward(&stages);
        Ok(Voxel3DOutput { logits: self.occ_head.forward(feat), depth: lss.depth })
    }
}
