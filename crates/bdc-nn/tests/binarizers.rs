//! Forward and backward of every binarizer on hand-computed values.
use bdc_nn::burn::module::Param;
use bdc_nn::burn::tensor::{Device, Tensor, TensorData};
use bdc_nn::layers::{ActBinarizer, ActBinarizerKind, BinaryConv2d, WeightBinarizer};

const XS: [f32; 8] = [-2.0, -1.0, -0.75, -0.25, 0.0, 0.25, 0.75, 1.5];

fn dev() -> Device {
    Device::flex().autodiff()
}

fn input(values: &[f32], device: &Device) -> Tensor<4> {
    Tensor::from_data(TensorData::new(values.to_vec(), [1, values.len(), 1, 1]), device)
}

fn vec4(t: Tensor<4>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().unwrap()
}

fn assert_close(got: &[f32], want: &[f32], tol: f32, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((g - w).abs() <= tol, "{what}[{i}]: got {g}, want {w}");
    }
}

/// Forward value and d(sum(y·w))/dx for upstream weights w = 1..n.
fn forward_backward(kind: ActBinarizerKind) -> (Vec<f32>, Vec<f32>, Option<f32>) {
    let device = dev();
    let act = ActBinarizer::new(kind, &device);
    let x = input(&XS, &device).require_grad();
    let y = act.forward(x.clone());
    let upstream: Vec<f32> = (1..=XS.len()).map(|i| i as f32).collect();
    let loss = (y.clone() * input(&upstream, &device)).sum();
    let grads = loss.backward();
    let dx = vec4(x.grad(&grads).unwrap());
    let dbeta =
        act.beta.as_ref().and_then(|b| b.val().grad(&grads)).map(|g| g.into_data().convert::<f32>().try_into_vec::<f32>().unwrap()[0]);
    (vec4(y), dx, dbeta)
}

#[test]
fn sign_forward_is_torch_sign_for_every_binarizer() {
    let want = [-1.0, -1.0, -1.0, -1.0, 0.0, 1.0, 1.0, 1.0];
    for kind in [ActBinarizerKind::TanhSte, ActBinarizerKind::ClipSte, ActBinarizerKind::ApproxSign] {
        let (y, _, _) = forward_backward(kind);
        // The STE arithmetic may move the value by an ulp, never more.
        assert_close(&y, &want, 1e-6, &format!("{kind:?} forward"));
        // Without autodiff the exact sign comes out, sign(0) = 0.
        let plain = ActBinarizer::new(kind, &Device::flex()).forward(input(&XS, &Device::flex()));
        assert_eq!(vec4(plain), want.to_vec(), "{kind:?} exact sign");
    }
}

#[test]
fn tanh_ste_gradient_is_beta_sech2_and_beta_gets_x_sech2() {
    let (_, dx, dbeta) = forward_backward(ActBinarizerKind::TanhSte);
    // β = 1: d/dx = 1 − tanh²(x), times the upstream weight i+1.
    let want: Vec<f32> = XS.iter().enumerate().map(|(i, &x)| (1.0 - x.tanh().powi(2)) * (i + 1) as f32).collect();
    assert_close(&dx, &want, 1e-5, "TanhSte dx");
    let want_beta: f32 = XS.iter().enumerate().map(|(i, &x)| x * (1.0 - x.tanh().powi(2)) * (i + 1) as f32).sum();
    assert!((dbeta.unwrap() - want_beta).abs() < 1e-4, "dβ {dbeta:?} vs {want_beta}");
}

#[test]
fn clip_ste_gradient_is_one_inside_unit_interval() {
    let (_, dx, dbeta) = forward_backward(ActBinarizerKind::ClipSte);
    assert!(dbeta.is_none(), "ClipSte has no parameter");
    // x = -2, 1.5 outside; -1 on the boundary passes (clamp's gradient at the bound is 1).
    let want = [0.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 0.0];
    assert_close(&dx, &want, 1e-6, "ClipSte dx");
}

#[test]
fn approx_sign_gradient_is_bireal_polynomial() {
    let (_, dx, _) = forward_backward(ActBinarizerKind::ApproxSign);
    // 2+2x on [-1,0), 2-2x on [0,1), 0 outside; times the upstream weight.
    let slope = |x: f32| {
        if (-1.0..0.0).contains(&x) {
            2.0 + 2.0 * x
        } else if (0.0..1.0).contains(&x) {
            2.0 - 2.0 * x
        } else {
            0.0
        }
    };
    let want: Vec<f32> = XS.iter().enumerate().map(|(i, &x)| slope(x) * (i + 1) as f32).collect();
    assert_close(&dx, &want, 1e-5, "ApproxSign dx");
    assert_eq!(want[3], 1.5 * 4.0); // x = -0.25 → 1.5
}

fn conv_with_weight(w: [f32; 4], binarizer: WeightBinarizer, device: &Device) -> BinaryConv2d {
    let mut conv = BinaryConv2d::new(4, 1, 1, 1, 0, 1, binarizer, device);
    conv.weight = Param::from_tensor(Tensor::from_data(TensorData::new(w.to_vec(), [1, 4, 1, 1]), device).require_grad());
    conv
}

#[test]
fn scaled_sign_weights_are_alpha_sign_with_clamp_ste() {
    let device = dev();
    let w = [0.5, -2.0, 0.25, -0.25];
    let conv = conv_with_weight(w, WeightBinarizer::ScaledSign, &device);
    let alpha = (0.5 + 2.0 + 0.25 + 0.25) / 4.0;
    let bw = vec4(conv.binarized_weight());
    assert_close(&bw, &[alpha, -alpha, alpha, -alpha], 1e-6, "α·sign(W)");
    // y = Σ bw·x with x = (1,2,3,4): dL/dW = x·1[|W| ≤ 1] (α detached).
    let x = Tensor::<4>::from_data(TensorData::new(vec![1.0f32, 2.0, 3.0, 4.0], [1, 4, 1, 1]), &device);
    let grads = conv.forward(x).sum().backward();
    let g = vec4(conv.weight.val().grad(&grads).unwrap());
    assert_close(&g, &[1.0, 0.0, 3.0, 4.0], 1e-6, "clamp STE");
}

#[test]
fn centered_scaled_sign_centres_before_the_sign_and_differentiates_through_it() {
    let device = dev();
    let w = [1.0, 0.0, 0.0, 0.2]; // mean 0.3 → centred (0.7, -0.3, -0.3, -0.1)
    let conv = conv_with_weight(w, WeightBinarizer::CenteredScaledSign, &device);
    let alpha = (0.7 + 0.3 + 0.3 + 0.1) / 4.0;
    assert_close(&vec4(conv.binarized_weight()), &[alpha, -alpha, -alpha, -alpha], 1e-6, "centred α·sign");
    // All centred weights are inside the clamp: dL/dW = (I − 1/4)·x, x = (1,2,3,4), mean 2.5.
    let x = Tensor::<4>::from_data(TensorData::new(vec![1.0f32, 2.0, 3.0, 4.0], [1, 4, 1, 1]), &device);
    let grads = conv.forward(x).sum().backward();
    let g = vec4(conv.weight.val().grad(&grads).unwrap());
    assert_close(&g, &[-1.5, -0.5, 0.5, 1.5], 1e-6, "gradient through the centring");
}
