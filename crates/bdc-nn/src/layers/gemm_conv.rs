//! A 2-D convolution for CPU training as three GEMMs over one im2col: the forward, the
//! weight gradient and the input gradient.
//!
//! Why: burn differentiates a convolution's weight as another convolution, of the input with
//! the output gradient as the kernel (`burn-backend`, `conv2d_weight_grad_no_groups`), and its
//! input as a transposed convolution; burn-flex runs each through an NHWC copy of its input
//! (a scalar four-deep loop), tiled im2col and nested rayon tasks. In a profile of the demo's
//! step the weight gradient alone was 29 % of the time (BENCHMARKS.md, "Training
//! throughput"), and after it was a GEMM the forward's NHWC copy, the transposed convolution
//! and the copies around them were another quarter ("The demo now"). Here, per sample, with
//! `cols = im2col(x)` of shape `(C·KH·KW, OH·OW)` taken straight from NCHW:
//!
//! - `Y = W · cols` (the output in NCHW, no copy back),
//! - `dW = Σₙ dYₙ · colsₙᵀ` (the transpose is a stride, not a copy),
//! - `dx = col2im(Wᵀ · dY)` (a scatter-add, the adjoint of im2col).
//!
//! A 1×1 convolution of stride 1 without padding uses `x` itself as `cols`; the others
//! write theirs into one scratch buffer per thread, reused. The im2col is recomputed in the
//! backward rather than kept: at the paper's size (six 256×704 images,
//! batch 2) the kept columns would add gigabytes to a step.
//!
//! The values equal burn's `conv2d` up to the order of the sums (tests/gemm_conv.rs compares
//! output and both gradients on random shapes, strides, paddings and odd sizes); inference
//! and every non-flex backend still call burn's `conv2d`, so evaluation outputs are
//! unchanged. Inside a CPU replica group each replica already has a core, so the GEMMs run
//! on the calling thread; alone they use rayon's pool.
//!
//! Only burn-flex under autodiff takes this path, for `groups = 1`, dilation 1 and symmetric
//! padding (every convolution of the networks but the depth net's dilated ASPP); everything
//! else calls `conv2d` as before.
use super::channel_ops::{f32_data, flex_tensor};
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::Autodiff;
use burn::backend::ops::ModuleOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Backend, Dispatch, Flex, TensorMetadata};
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Shape, Tensor};
use burn_flex::FlexTensor;
use std::sync::OnceLock;

/// The plain kernels: im2col, its adjoint, and the three GEMMs of a convolution, on
/// contiguous NCHW f32 data.
pub mod kernels {
    /// One convolution's shapes: input `(C, H, W)` per sample, weight `(O, C, KH, KW)`.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub struct ConvGeometry {
        pub channels: usize,
        pub height: usize,
        pub width: usize,
        pub outputs: usize,
        pub kernel: [usize; 2],
        pub stride: [usize; 2],
        pub padding: [usize; 2],
    }

    impl ConvGeometry {
        /// `None` when the kernel does not fit the padded input or a stride is 0.
        pub fn out_size(&self) -> Option<[usize; 2]> {
            let axis =
                |size: usize, k: usize, s: usize, p: usize| (s > 0 && k > 0 && size + 2 * p >= k).then(|| (size + 2 * p - k) / s + 1);
            Some([
                axis(self.height, self.kernel[0], self.stride[0], self.padding[0])?,
                axis(self.width, self.kernel[1], self.stride[1], self.padding[1])?,
            ])
        }

        /// Rows of the im2col matrix, `C·KH·KW`.
        pub fn rows(&self) -> usize {
            self.channels * self.kernel[0] * self.kernel[1]
        }

        /// Columns of the im2col matrix, `OH·OW`.
        pub fn columns(&self) -> usize {
            self.out_size().map_or(0, |[h, w]| h * w)
        }

        pub fn input_len(&self) -> usize {
            self.channels * self.height * self.width
        }

        /// A 1×1 of stride 1 without padding: `x` is its own im2col.
        pub fn is_pointwise(&self) -> bool {
            self.kernel == [1, 1] && self.stride == [1, 1] && self.padding == [0, 0]
        }
    }

    /// The range of output columns `o` whose input column `o·s + j − p` lies in `[0, size)`.
    fn valid(out: usize, size: usize, j: usize, s: usize, p: usize) -> std::ops::Range<usize> {
        // o·s + j ≥ p  ⇔  o ≥ ⌈(p − j)/s⌉;  o·s + j < size + p  ⇔  o < ⌈(size + p − j)/s⌉.
        let lo = p.saturating_sub(j).div_ceil(s).min(out);
        let hi = (size + p).saturating_sub(j).div_ceil(s).min(out).max(lo);
        lo..hi
    }

    /// `cols[(c, i, j), (oh, ow)] = x[c, oh·sh + i − ph, ow·sw + j − pw]`, 0 outside.
    pub fn im2col(x: &[f32], g: &ConvGeometry, cols: &mut [f32]) {
        let [oh, ow] = g.out_size().expect("a valid geometry");
        let [kh, kw] = g.kernel;
        let [sh, sw] = g.stride;
        let [ph, pw] = g.padding;
        let l = oh * ow;
        assert!(x.len() >= g.input_len() && cols.len() >= g.rows() * l, "im2col: buffers too small");
        for c in 0..g.channels {
            let plane = &x[c * g.height * g.width..(c + 1) * g.height * g.width];
            for i in 0..kh {
                let rows = valid(oh, g.height, i, sh, ph);
                for j in 0..kw {
                    let row = &mut cols[((c * kh + i) * kw + j) * l..][..l];
                    let span = valid(ow, g.width, j, sw, pw);
                    for (r, dst) in row.chunks_exact_mut(ow).enumerate() {
                        if !rows.contains(&r) {
                            dst.fill(0.0);
                            continue;
                        }
                        let src = &plane[(r * sh + i - ph) * g.width..][..g.width];
                        dst[..span.start].fill(0.0);
                        dst[span.end..].fill(0.0);
                        let first = span.start * sw + j - pw;
                        if sw == 1 {
                            dst[span.clone()].copy_from_slice(&src[first..first + span.len()]);
                        } else {
                            for (d, v) in dst[span.clone()].iter_mut().zip(src[first..].iter().step_by(sw)) {
                                *d = *v;
                            }
                        }
                    }
                }
            }
        }
    }

    /// The adjoint of [`im2col`]: `dx[c, ih, iw] += cols[(c, i, j), (oh, ow)]` for every tap
    /// that read `x[c, ih, iw]`.
    pub fn col2im_add(cols: &[f32], g: &ConvGeometry, dx: &mut [f32]) {
        let [oh, ow] = g.out_size().expect("a valid geometry");
        let [kh, kw] = g.kernel;
        let [sh, sw] = g.stride;
        let [ph, pw] = g.padding;
        let l = oh * ow;
        assert!(dx.len() >= g.input_len() && cols.len() >= g.rows() * l, "col2im: buffers too small");
        for c in 0..g.channels {
            let plane = &mut dx[c * g.height * g.width..(c + 1) * g.height * g.width];
            for i in 0..kh {
                let rows = valid(oh, g.height, i, sh, ph);
                for j in 0..kw {
                    let row = &cols[((c * kh + i) * kw + j) * l..][..l];
                    let span = valid(ow, g.width, j, sw, pw);
                    for r in rows.clone() {
                        let src = &row[r * ow..(r + 1) * ow];
                        let dst = &mut plane[(r * sh + i - ph) * g.width..][..g.width];
                        let first = span.start * sw + j - pw;
                        if sw == 1 {
                            for (d, v) in dst[first..first + span.len()].iter_mut().zip(&src[span.clone()]) {
                                *d += v;
                            }
                        } else {
                            for (d, v) in dst[first..].iter_mut().step_by(sw).zip(&src[span.clone()]) {
                                *d += v;
                            }
                        }
                    }
                }
            }
        }
    }

    /// A dense matrix operand: its elements and the strides of a row step and a column step.
    #[derive(Clone, Copy)]
    pub struct Operand<'a> {
        pub data: &'a [f32],
        pub row_stride: usize,
        pub col_stride: usize,
    }

    impl Operand<'_> {
        fn fits(&self, rows: usize, cols: usize) -> bool {
            rows == 0 || cols == 0 || (rows - 1) * self.row_stride + (cols - 1) * self.col_stride < self.data.len()
        }
    }

    /// `dst (m × n, row-major) = lhs (m × k) · rhs (k × n)`, plus `dst` when `accumulate`.
    ///
    /// # Panics
    /// When an operand's strides reach past its slice (checked before the unsafe call).
    pub fn matmul(m: usize, n: usize, k: usize, dst: &mut [f32], accumulate: bool, lhs: Operand, rhs: Operand, threaded: bool) {
        assert!(dst.len() >= m * n && lhs.fits(m, k) && rhs.fits(k, n), "matmul: an operand is smaller than its shape");
        if m == 0 || n == 0 {
            return;
        }
        if k == 0 {
            if !accumulate {
                dst[..m * n].fill(0.0);
            }
            return;
        }
        let parallelism = if threaded && m * n * k >= 1 << 18 { gemm::Parallelism::Rayon(0) } else { gemm::Parallelism::None };
        // SAFETY: every index the gemm reads or writes, `(r − 1)·rs + (c − 1)·cs` at most, lies
        // inside its slice (asserted above); `dst` is borrowed mutably and overlaps neither
        // operand.
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                dst.as_mut_ptr(),
                1,
                n as isize,
                accumulate,
                lhs.data.as_ptr(),
                lhs.col_stride as isize,
                lhs.row_stride as isize,
                rhs.data.as_ptr(),
                rhs.col_stride as isize,
                rhs.row_stride as isize,
                1.0,
                1.0,
                false,
                false,
                false,
                parallelism,
            );
        }
    }

    thread_local! {
        /// The im2col buffer of this thread's convolutions, kept between calls: it is
        /// overwritten in full by every im2col, and a fresh one per call cost the step its
        /// allocation and the kernel's zeroing of new pages.
        static COLUMNS: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    }

    /// Runs `f` with a scratch buffer of at least `len` elements (contents unspecified).
    fn with_columns<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
        COLUMNS.with(|cell| match cell.try_borrow_mut() {
            Ok(mut buffer) => {
                if buffer.len() < len {
                    buffer.resize(len, 0.0);
                }
                f(&mut buffer[..len])
            }
            // Re-entered (not done by these kernels): a buffer of its own.
            Err(_) => f(&mut vec![0f32; len]),
        })
    }

    /// The im2col matrix of one sample `xs`: `xs` itself for a pointwise conv, else written
    /// into `scratch`.
    fn columns<'a>(xs: &'a [f32], g: &ConvGeometry, scratch: &'a mut [f32]) -> &'a [f32] {
        if g.is_pointwise() {
            return xs;
        }
        im2col(xs, g, scratch);
        scratch
    }

    fn row_major(data: &[f32], cols: usize) -> Operand<'_> {
        Operand { data, row_stride: cols, col_stride: 1 }
    }

    /// `y[n] = W · im2col(x[n])`: `(N, O, OH, OW)` from `(N, C, H, W)` and `(O, C·KH·KW)`.
    pub fn forward(x: &[f32], batch: usize, weight: &[f32], g: &ConvGeometry, threaded: bool) -> Vec<f32> {
        let (k, l, o) = (g.rows(), g.columns(), g.outputs);
        let mut y = vec![0f32; batch * o * l];
        with_columns(if g.is_pointwise() { 0 } else { k * l }, |scratch| {
            for (xs, ys) in x.chunks_exact(g.input_len()).zip(y.chunks_exact_mut(o * l)).take(batch) {
                let cols = columns(xs, g, scratch);
                matmul(o, l, k, ys, false, row_major(weight, k), row_major(cols, l), threaded);
            }
        });
        y
    }

    /// `dW = Σₙ dy[n] · im2col(x[n])ᵀ`, `(O, C·KH·KW)`.
    pub fn weight_gradient(x: &[f32], batch: usize, dy: &[f32], g: &ConvGeometry, threaded: bool) -> Vec<f32> {
        let (k, l, o) = (g.rows(), g.columns(), g.outputs);
        let mut dw = vec![0f32; o * k];
        with_columns(if g.is_pointwise() { 0 } else { k * l }, |scratch| {
            for (n, (xs, gs)) in x.chunks_exact(g.input_len()).zip(dy.chunks_exact(o * l)).take(batch).enumerate() {
                let cols = columns(xs, g, scratch);
                let transposed = Operand { data: cols, row_stride: 1, col_stride: l };
                matmul(o, k, l, &mut dw, n > 0, row_major(gs, l), transposed, threaded);
            }
        });
        dw
    }

    /// `dx[n] = col2im(Wᵀ · dy[n])`, `(N, C, H, W)`.
    pub fn input_gradient(weight: &[f32], batch: usize, dy: &[f32], g: &ConvGeometry, threaded: bool) -> Vec<f32> {
        let (k, l, o) = (g.rows(), g.columns(), g.outputs);
        let mut dx = vec![0f32; batch * g.input_len()];
        let transposed = Operand { data: weight, row_stride: 1, col_stride: k };
        with_columns(if g.is_pointwise() { 0 } else { k * l }, |scratch| {
            for (gs, dxs) in dy.chunks_exact(o * l).zip(dx.chunks_exact_mut(g.input_len())).take(batch) {
                if g.is_pointwise() {
                    matmul(k, l, o, dxs, false, transposed, row_major(gs, l), threaded);
                } else {
                    matmul(k, l, o, scratch, false, transposed, row_major(gs, l), threaded);
                    col2im_add(scratch, g, dxs);
                }
            }
        });
        dx
    }
}

/// The geometry of `conv(x, weight)` with `options` (groups 1, dilation 1, symmetric padding).
fn geometry(x: &Shape, weight: &Shape, options: &ConvOptions<2>) -> (usize, kernels::ConvGeometry) {
    let [n, c, h, w] = x.dims::<4>();
    let [o, _, kh, kw] = weight.dims::<4>();
    let [(ph, _), (pw, _)] = options.padding;
    (n, kernels::ConvGeometry { channels: c, height: h, width: w, outputs: o, kernel: [kh, kw], stride: options.stride, padding: [ph, pw] })
}

/// Whether this thread's GEMMs may use rayon's pool: not inside a CPU replica group, where
/// every replica already runs on its own core.
fn threaded() -> bool {
    super::sync_batch_norm::current().is_none()
}

/// The kernels on a backend's own tensors, for the autodiff op's backward (burn-flex only).
pub trait Im2colConvKernels: Backend {
    fn conv_weight_gradient(
        x: FloatTensor<Self>,
        weight_shape: Shape,
        dy: FloatTensor<Self>,
        options: &ConvOptions<2>,
    ) -> FloatTensor<Self>;
    fn conv_input_gradient(x_shape: Shape, weight: FloatTensor<Self>, dy: FloatTensor<Self>, options: &ConvOptions<2>)
        -> FloatTensor<Self>;
}

impl Im2colConvKernels for Flex {
    fn conv_weight_gradient(x: FlexTensor, weight_shape: Shape, dy: FlexTensor, options: &ConvOptions<2>) -> FlexTensor {
        let (n, g) = geometry(&x.shape(), &weight_shape, options);
        let dw = kernels::weight_gradient(&f32_data(&x), n, &f32_data(&dy), &g, threaded());
        flex_tensor(dw, weight_shape)
    }

    fn conv_input_gradient(x_shape: Shape, weight: FlexTensor, dy: FlexTensor, options: &ConvOptions<2>) -> FlexTensor {
        let (n, g) = geometry(&x_shape, &weight.shape(), options);
        let dx = kernels::input_gradient(&f32_data(&weight), n, &f32_data(&dy), &g, threaded());
        flex_tensor(dx, x_shape)
    }
}

#[backend_extension(Flex, Autodiff)]
pub trait GemmWeightGradConv: Backend {
    /// `conv2d(x, weight)` without bias, as im2col GEMMs forward and back (module doc).
    fn conv2d_gemm_weight_grad(x: FloatTensor<Self>, weight: FloatTensor<Self>, options: ConvOptions<2>) -> FloatTensor<Self>;
}

impl GemmWeightGradConv for Flex {
    fn conv2d_gemm_weight_grad(x: FlexTensor, weight: FlexTensor, options: ConvOptions<2>) -> FlexTensor {
        let (n, g) = geometry(&x.shape(), &weight.shape(), &options);
        let Some([oh, ow]) = g.out_size() else {
            // A kernel larger than the padded input: burn's own error.
            return Flex::conv2d(x, weight, None, options);
        };
        let y = kernels::forward(&f32_data(&x), n, &f32_data(&weight), &g, threaded());
        flex_tensor(y, Shape::new([n, g.outputs, oh, ow]))
    }
}

impl<B: Backend + GemmWeightGradConv + Im2colConvKernels, C: CheckpointStrategy> GemmWeightGradConv for Autodiff<B, C> {
    fn conv2d_gemm_weight_grad(x: FloatTensor<Self>, weight: FloatTensor<Self>, options: ConvOptions<2>) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct ConvBackward;

        impl<B: Backend + Im2colConvKernels> Backward<B, 2> for ConvBackward {
            type State = (FloatTensor<B>, FloatTensor<B>, ConvOptions<2>);

            fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
                let [node_x, node_weight] = ops.parents;
                let grad = grads.consume::<B>(&ops.node);
                let (x, weight, options) = ops.state;
                let x_shape = x.shape();
                if let Some(node) = node_weight {
                    grads.register::<B>(node.id, B::conv_weight_gradient(x, weight.shape(), grad.clone(), &options));
                }
                if let Some(node) = node_x {
                    grads.register::<B>(node.id, B::conv_input_gradient(x_shape, weight, grad, &options));
                }
            }
        }

        match ConvBackward.prepare::<C>([x.node(), weight.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (x, weight) = (x.primitive().clone(), weight.primitive().clone());
                let out = B::conv2d_gemm_weight_grad(x.clone(), weight.clone(), options.clone());
                prep.finish((x, weight, options), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::conv2d_gemm_weight_grad(x.into_primitive(), weight.into_primitive(), options)),
        }
    }
}

/// `BDC_TRAIN_CONV=burn` in the environment: every convolution differentiates through
/// burn's own `conv2d` instead (read once), for the side-by-side timing of
/// `scripts/train_throughput.sh`.
fn gemm_weight_gradient() -> bool {
    static ON: OnceLock<bool> = OnceLock::new();
    *ON.get_or_init(|| std::env::var("BDC_TRAIN_CONV").map_or(true, |v| v != "burn"))
}

/// Whether `options` and the device take the GEMM path.
fn takes_gemm_path(device: &Device, options: &ConvOptions<2>) -> bool {
    gemm_weight_gradient()
        && options.groups == 1
        && options.dilation == [1, 1]
        && options.padding.iter().all(|&(begin, end)| begin == end)
        && super::channel_ops::fused_on(device)
}

/// `burn::tensor::module::conv2d`, as im2col GEMMs where it applies (module doc).
pub fn conv2d_train(x: Tensor<4>, weight: Tensor<4>, bias: Option<Tensor<1>>, options: ConvOptions<2>) -> Tensor<4> {
    if !takes_gemm_path(&x.device(), &options) {
        return conv2d(x, weight, bias, options);
    }
    let out = Tensor::<4>::from_dispatch(<Dispatch as GemmWeightGradConv>::conv2d_gemm_weight_grad(
        x.into_dispatch(),
        weight.into_dispatch(),
        options,
    ));
    match bias {
        Some(b) => {
            let channels = b.dims()[0];
            out + b.reshape([1, channels, 1, 1])
        }
        None => out,
    }
}
