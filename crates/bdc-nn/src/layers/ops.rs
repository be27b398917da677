//! Parameter-free tensor operations shared by the units: pooling, upsampling, the residual
//! paths and channel splits.
use burn::tensor::module::{avg_pool2d, interpolate};
use burn::tensor::ops::{AvgPoolOptions, InterpolateMode, InterpolateOptions};
use burn::tensor::{Tensor, TensorData};

/// `nn.AvgPool2d(2, 2)`: floor mode, an odd last row/column is dropped.
pub fn avg_pool2(x: Tensor<4>) -> Tensor<4> {
    avg_pool2d(x, AvgPoolOptions::new([2, 2]))
}

/// `nn.AvgPool2d(2, 2, ceil_mode=True)` (BiMatting): windows hanging over the last row/column
/// average only their valid elements (divisor 2 on an edge, 1 in the corner).
pub fn avg_pool2_ceil(x: Tensor<4>) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    if h % 2 == 0 && w % 2 == 0 {
        return avg_pool2(x);
    }
    let (ho, wo) = (h.div_ceil(2), w.div_ceil(2));
    let device = x.device();
    let padded = x.pad([(0, 0), (0, 0), (0, 2 * ho - h), (0, 2 * wo - w)], 0.0);
    let sums = avg_pool2(padded) * 4.0;
    let mut counts = Vec::with_capacity(ho * wo);
    for i in 0..ho {
        for j in 0..wo {
            let rows = (h - 2 * i).min(2);
            let cols = (w - 2 * j).min(2);
            counts.push((rows * cols) as f32);
        }
    }
    let counts = Tensor::<4>::from_data(TensorData::new(counts, [1, 1, ho, wo]), &device);
    let _ = (b, c);
    sums / counts
}

/// `F.interpolate(x, scale_factor=2, mode='bilinear')`, align_corners = False (PyTorch's
/// default; the binary `_Up` modules use it, spec §7 pitfall 3).
pub fn upsample_bilinear2(x: Tensor<4>) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    resize_bilinear(x, [2 * h, 2 * w], false)
}

/// Bilinear resize to `size` as PyTorch computes it. burn's own kernel serves flex and every
/// inference; under autodiff on the other backends (wgpu, CUDA) it is two matmuls with the
/// interpolation matrices, because burn's JIT backends have no bilinear backward ("Bilinear
/// interpolation backward is not supported by JIT backend", burn-cubecl 0.22), and a matmul's
/// backward is the transposed resize. The same weights, so the same values to rounding.
pub fn resize_bilinear(x: Tensor<4>, size: [usize; 2], align_corners: bool) -> Tensor<4> {
    let device = x.device();
    if !device.is_autodiff() || device.clone().inner() == burn::tensor::Device::flex() {
        return interpolate(x, bilinear(align_corners, size));
    }
    resize_bilinear_by_matmul(x, size, align_corners)
}

/// [`resize_bilinear`]'s portable path, on any backend.
pub fn resize_bilinear_by_matmul(x: Tensor<4>, size: [usize; 2], align_corners: bool) -> Tensor<4> {
    let device = x.device();
    let [b, c, h, w] = x.dims();
    let [ho, wo] = size;
    let wx = Tensor::<2>::from_data(TensorData::new(resize_matrix(w, wo, align_corners), [wo, w]), &device);
    let wy = Tensor::<2>::from_data(TensorData::new(resize_matrix(h, ho, align_corners), [ho, h]), &device);
    let t = x.reshape([b * c * h, w]).matmul(wx.transpose()); // (B·C·H, Wo)
    let t = t.reshape([b * c, h, wo]).swap_dims(1, 2).reshape([b * c * wo, h]).matmul(wy.transpose()); // (B·C·Wo, Ho)
    t.reshape([b * c, wo, ho]).swap_dims(1, 2).reshape([b, c, ho, wo])
}

/// The `(out, in)` matrix of a 1-D bilinear resize, row `i` holding the two taps of output `i`
/// (the engine's [`bdc_engine::ops::bilinear_taps`], PyTorch's source indices).
pub fn resize_matrix(n_in: usize, n_out: usize, align_corners: bool) -> Vec<f32> {
    let mut m = vec![0.0f32; n_out * n_in];
    for i in 0..n_out {
        let (i0, i1, l) = bdc_engine::ops::bilinear_taps(i, n_out, n_in, align_corners);
        m[i * n_in + i0] += 1.0 - l;
        m[i * n_in + i1] += l;
    }
    m
}

/// Bilinear resize to `size` with the given corner convention.
pub fn bilinear(align_corners: bool, size: [usize; 2]) -> InterpolateOptions {
    let mut options = InterpolateOptions::new(InterpolateMode::Bilinear);
    options.align_corners = align_corners;
    options.output_size = Some(size);
    options
}

/// `AdaptiveAvgPool2d(1)`.
pub fn global_avg_pool(x: Tensor<4>) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    x.reshape([b, c, h * w]).mean_dim(2).reshape([b, c, 1, 1])
}

/// Channels `[from, to)`.
pub fn channels(x: Tensor<4>, from: usize, to: usize) -> Tensor<4> {
    let [b, _, h, w] = x.dims();
    x.slice([0..b, from..to, 0..h, 0..w])
}

/// The two channel halves.
pub fn halves(x: Tensor<4>) -> (Tensor<4>, Tensor<4>) {
    let c = x.dims()[1];
    (channels(x.clone(), 0, c / 2), channels(x, c / 2, c))
}

/// The identity path of a stride-s unit with `co` outputs from `ci` inputs: 2×2 average pooling
/// for stride 2; duplication along channels for `co = 2·ci` (spec §1.2); for `co = ci/2` the
/// mean of the two channel halves (BiMatting's rule, which we also use to make ReActNet's
/// halving units work, spec §2 "known bug").
pub fn residual(x: Tensor<4>, ci: usize, co: usize, stride: usize) -> Tensor<4> {
    let x = if stride == 2 { avg_pool2(x) } else { x };
    if co == ci {
        x
    } else if co == 2 * ci {
        Tensor::cat(vec![x.clone(), x], 1)
    } else {
        let (a, b) = halves(x);
        (a + b) / 2.0
    }
}
