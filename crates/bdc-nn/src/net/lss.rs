//! The LSS view transformer (`LSSViewTransformer`, accelerate=False; spec §3.3): a 1×1 depth
//! net gives D depth logits (softmax) and C context channels per image-feature pixel; every
//! frustum point (pixel × depth bin) is lifted into the key-ego frame and its
//! `depth · context` is summed into its BEV cell (`bev_pool_v2` as a scatter-add, which has a
//! backward through depth and context).
//!
//! The geometry depends only on the calibration inputs, so it is computed on the host in f64
//! (ARCHITECTURE.md "Conventions") and only the gather/scatter indices reach the device.
use crate::layers::Conv2d;
pub use bdc_engine::geometry::{invert3, invert4, mat_mul4, AxisRange, CameraGeometry, GridConfig, Lifted, LssConfig, Mat3, Mat4};
use burn::module::Module;
use burn::tensor::activation::softmax;
use burn::tensor::{Device, IndexingUpdateOp, Int, Tensor, TensorData};
/// Outputs of the view transformer that the fixtures check.
pub struct LssOutput {
    /// Raw depth-net output `(B·N, D + C, fH, fW)`.
    pub depth_net: Tensor<4>,
    /// Softmax over the depth bins `(B·N, D, fH, fW)`.
    pub depth: Tensor<4>,
    /// BEV features `(B, C·Dz, Dy, Dx)`, indexed `[c][y][x]`.
    pub bev: Tensor<4>,
}

#[derive(Module, Debug)]
pub struct LssViewTransformer {
    pub depth_net: Conv2d,
    #[module(skip)]
    pub depth_bins: usize,
    #[module(skip)]
    pub out_channels: usize,
    #[module(skip)]
    pub grid_size: [usize; 3],
}

impl LssViewTransformer {
    pub fn new(config: &LssConfig, device: &Device) -> Self {
        let d = config.depth_channels();
        Self {
            depth_net: Conv2d::new(config.in_channels, d + config.out_channels, 1, 1, 0, true, device),
            depth_bins: d,
            out_channels: config.out_channels,
            grid_size: config.grid.size(),
        }
    }

    /// `feat`: image-neck output `(B·N, C_in, fH, fW)`; `lifted`: from [`LssConfig::lift`].
    pub fn forward(&self, feat: Tensor<4>, lifted: &Lifted, batch: usize) -> LssOutput {
        let x = self.depth_net.forward(feat);
        pool(x, lifted, batch, self.depth_bins, self.out_channels, self.grid_size)
    }
}

/// The LSS lift-splat from a depth net's output `x = cat[depth logits (D), context (C)]`:
/// softmax over depth, then every kept frustum point's `depth · context` summed into its BEV
/// cell, z collapsed into channels (shared by the single-frame and the 4D view transformers).
pub fn pool(x: Tensor<4>, lifted: &Lifted, batch: usize, d: usize, c: usize, grid_size: [usize; 3]) -> LssOutput {
    let device = x.device();
    let [bn, _, fh, fw] = x.dims();
    let depth = softmax(x.clone().slice([0..bn, 0..d, 0..fh, 0..fw]), 1);
    let context = x.clone().slice([0..bn, d..d + c, 0..fh, 0..fw]);
    // Context rows per pixel: (B·N·fH·fW, C).
    let context_rows = context.permute([0, 2, 3, 1]).reshape([bn * fh * fw, c]);
    let depth_flat = depth.clone().reshape([bn * d * fh * fw]);
    let [dx, dy, dz] = grid_size;
    let cells = batch * dz * dy * dx;
    let k = lifted.point_index.len();
    let bev_rows = if k == 0 {
        Tensor::<2>::zeros([cells, c], &device)
    } else {
        let idx = |v: &Vec<i64>| Tensor::<1, Int>::from_data(TensorData::new(v.clone(), [k]), &device);
        let w = depth_flat.select(0, idx(&lifted.point_index)).reshape([k, 1]);
        let values = context_rows.select(0, idx(&lifted.pixel_index)) * w;
        Tensor::<2>::zeros([cells, c], &device).select_assign(0, idx(&lifted.cell_index), values, IndexingUpdateOp::Add)
    };
    // (B, Dz, Dy, Dx, C) → (B, C, Dz, Dy, Dx) → collapse z into channels as `cat(unbind(2), 1)`.
    let bev = bev_rows.reshape([batch, dz, dy, dx, c]).permute([0, 1, 4, 2, 3]).reshape([batch, dz * c, dy, dx]);
    LssOutput { depth_net: x, depth, bev }
}
