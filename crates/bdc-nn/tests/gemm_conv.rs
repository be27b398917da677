//! `conv2d_train` (im2col GEMMs forward and back, `layers/gemm_conv.rs`) against burn's own
//! `conv2d` on random shapes: the output, the input and weight gradients (and the bias's)
//! within float rounding, for odd sizes, strides 1–3, paddings 0–3 and kernels larger than
//! the padded input's border; im2col and col2im as each other's adjoint; inference is
//! burn's conv bit for bit.
use bdc_nn::burn::tensor::module::conv2d;
use bdc_nn::burn::tensor::ops::ConvOptions;
use bdc_nn::burn::tensor::{Device, Tensor, TensorData};
use bdc_nn::layers::gemm_conv::conv2d_train;
use bdc_nn::layers::gemm_conv::kernels::{col2im_add, im2col, ConvGeometry};

#[path = "../../../test-support/rng.rs"]
mod rng;
use rng::Rng;

/// A tensor of `shape` with values uniform in [−1, 1).
fn random_tensor<const D: usize>(rng: &mut Rng, shape: [usize; D], device: &Device) -> Tensor<D> {
    let n = shape.iter().product();
    let data: Vec<f32> = (0..n).map(|_| rng.uniform()).collect();
    Tensor::from_data(TensorData::new(data, shape), device)
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().unwrap()
}

/// Largest |a − b| relative to the largest |b| (gradients are sums of many products).
fn relative_difference(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
    a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale
}

struct Case {
    n: usize,
    ci: usize,
    co: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    padding: usize,
    bias: bool,
}

/// Output, input gradient, weight gradient and bias gradient of `sum(conv(x, w) · upstream)`.
fn run(case: &Case, seed: u64, ours: bool) -> [Vec<f32>; 4] {
    let device = Device::flex().autodiff();
    let mut rng = Rng(seed);
    let x = random_tensor(&mut rng, [case.n, case.ci, case.h, case.w], &device).require_grad();
    let weight = random_tensor(&mut rng, [case.co, case.ci, case.k, case.k], &device).require_grad();
    let bias = case.bias.then(|| random_tensor(&mut rng, [case.co], &device).require_grad());
    let options = ConvOptions::new([case.stride; 2], [case.padding; 2], [1, 1], 1);
    let y = if ours {
        conv2d_train(x.clone(), weight.clone(), bias.clone(), options)
    } else {
        conv2d(x.clone(), weight.clone(), bias.clone(), options)
    };
    let upstream = random_tensor(&mut rng, y.dims(), &device);
    let grads = (y.clone() * upstream).sum().backward();
    [
        values(y),
        values(x.grad(&grads).unwrap()),
        values(weight.grad(&grads).unwrap()),
        bias.map(|b| values(b.grad(&grads).unwrap())).unwrap_or_default(),
    ]
}

#[test]
fn the_gemm_weight_gradient_equals_burns_on_random_shapes() {
    let mut rng = Rng(0x5eed_c0ff_ee12_3457);
    let mut cases = vec![
        // The demo's shapes: the image stem (7 × 7, stride 2), a 3 × 3 block, a 1 × 1 lateral.
        Case { n: 3, ci: 3, co: 8, h: 16, w: 44, k: 7, stride: 2, padding: 3, bias: false },
        Case { n: 2, ci: 16, co: 16, h: 9, w: 11, k: 3, stride: 1, padding: 1, bias: false },
        Case { n: 2, ci: 5, co: 7, h: 6, w: 6, k: 1, stride: 1, padding: 0, bias: true },
        // The kernel covers the whole padded input: one output position.
        Case { n: 1, ci: 2, co: 3, h: 3, w: 4, k: 5, stride: 1, padding: 1, bias: false },
    ];
    for _ in 0..16 {
        let k = [1, 2, 3, 5][rng.below(4)];
        let padding = rng.below(4).min(k);
        let stride = 1 + rng.below(3);
        let h = k.saturating_sub(2 * padding).max(1) + rng.below(9);
        let w = k.saturating_sub(2 * padding).max(1) + rng.below(9);
        cases.push(Case {
            n: 1 + rng.below(3),
            ci: 1 + rng.below(7),
            co: 1 + rng.below(9),
            h,
            w,
            k,
            stride,
            padding,
            bias: rng.below(2) == 1,
        });
    }
    for (i, case) in cases.iter().enumerate() {
        let seed = 1000 + i as u64;
        let ours = run(case, seed, true);
        let burns = run(case, seed, false);
        let what = format!(
            "case {i} (n {} ci {} co {} {}×{} k {} stride {} padding {})",
            case.n, case.ci, case.co, case.h, case.w, case.k, case.stride, case.padding
        );
        let dy = relative_difference(&ours[0], &burns[0]);
        assert!(dy < 1e-5, "{what}: output differs by {dy:e} of its largest entry");
        let dx = relative_difference(&ours[1], &burns[1]);
        assert!(dx < 1e-5, "{what}: input gradient differs by {dx:e} of its largest entry");
        let dw = relative_difference(&ours[2], &burns[2]);
        assert!(dw < 1e-5, "{what}: weight gradient differs by {dw:e} of its largest entry");
        if case.bias {
            assert!(relative_difference(&ours[3], &burns[3]) < 1e-5, "{what}: bias gradient");
        }
    }
}

#[test]
fn without_autodiff_it_is_burns_conv() {
    let device = Device::flex();
    let mut rng = Rng(77);
    let x = random_tensor(&mut rng, [2, 3, 7, 9], &device);
    let weight = random_tensor(&mut rng, [4, 3, 3, 3], &device);
    let options = ConvOptions::new([2, 2], [1, 1], [1, 1], 1);
    assert_eq!(values(conv2d_train(x.clone(), weight.clone(), None, options.clone())), values(conv2d(x, weight, None, options)));
}

/// `⟨im2col(x), c⟩ = ⟨x, col2im(c)⟩` for random x and c: col2im is exactly im2col's adjoint
/// (what makes the input gradient right), on odd sizes, strides and paddings.
#[test]
fn col2im_is_the_adjoint_of_im2col() {
    let mut rng = Rng(0xad_301e);
    for case in 0..40 {
        let k = [1, 2, 3, 5, 7][rng.below(5)];
        let g = ConvGeometry {
            channels: 1 + rng.below(4),
            height: k + rng.below(9),
            width: k + rng.below(11),
            outputs: 1,
            kernel: [k, k],
            stride: [1 + rng.below(3); 2],
            padding: [rng.below(4).min(k); 2],
        };
        let x: Vec<f32> = (0..g.input_len()).map(|_| rng.uniform()).collect();
        let c: Vec<f32> = (0..g.rows() * g.columns()).map(|_| rng.uniform()).collect();
        let mut cols = vec![f32::NAN; c.len()];
        im2col(&x, &g, &mut cols);
        assert!(cols.iter().all(|v| v.is_finite()), "case {case}: im2col writes every entry");
        let mut back = vec![0f32; x.len()];
        col2im_add(&c, &g, &mut back);
        let lhs: f64 = cols.iter().zip(&c).map(|(a, b)| *a as f64 * *b as f64).sum();
        let rhs: f64 = x.iter().zip(&back).map(|(a, b)| *a as f64 * *b as f64).sum();
        assert!((lhs - rhs).abs() <= 1e-4 * (1.0 + lhs.abs()), "case {case} {g:?}: {lhs} vs {rhs}");
    }
}
