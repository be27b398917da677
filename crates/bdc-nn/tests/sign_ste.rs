//! The fused tanh-STE sign (`layers/sign_ste.rs`) against the authors' expression
//! `sign(x) − tanh(βx).detach() + tanh(βx)` built from burn's ops: the same sign in the
//! forward (exactly; theirs within one ulp), and the same gradients for x and β, on random
//! shapes, signs, exact zeros and β ≠ 1.
use bdc_nn::burn::module::Param;
use bdc_nn::burn::tensor::{Device, Tensor, TensorData};
use bdc_nn::layers::{ActBinarizer, ActBinarizerKind};

#[path = "../../../test-support/rng.rs"]
mod rng;
use rng::Rng;

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().unwrap()
}

#[test]
fn the_fused_tanh_ste_has_the_authors_value_and_gradients() {
    let device = Device::flex().autodiff();
    let mut rng = Rng(0x7a_11_5e);
    for case in 0..12 {
        let shape = [1 + rng.below(2), 1 + rng.below(9), 1 + rng.below(7), 1 + rng.below(8)];
        let n: usize = shape.iter().product();
        // Values of both signs and some exact zeros (sign(0) = 0; the tanh slope there is β).
        let data: Vec<f32> = (0..n).map(|i| if i % 7 == 3 { 0.0 } else { 2.0 * rng.uniform() }).collect();
        let beta = 0.5 + 2.0 * rng.uniform().abs();
        let upstream: Vec<f32> = (0..n).map(|_| rng.uniform()).collect();
        let run = |fused: bool| {
            let mut a = ActBinarizer::new(ActBinarizerKind::TanhSte, &device);
            a.beta = Some(Param::from_tensor(Tensor::from_data(TensorData::new(vec![beta], [1]), &device)));
            let x = Tensor::<4>::from_data(TensorData::new(data.clone(), shape), &device).require_grad();
            let y = if fused { a.forward(x.clone()) } else { a.forward_composed(x.clone()) };
            let up = Tensor::<4>::from_data(TensorData::new(upstream.clone(), shape), &device);
            let grads = (y.clone() * up).sum().backward();
            let b = a.beta.as_ref().unwrap().val();
            (values(y), values(x.grad(&grads).unwrap()), values(b.grad(&grads).unwrap()))
        };
        let (yf, gxf, gbf) = run(true);
        let (yc, gxc, gbc) = run(false);
        let signs: Vec<f32> = data
            .iter()
            .map(|&v| {
                if v > 0.0 {
                    1.0
                } else if v < 0.0 {
                    -1.0
                } else {
                    0.0
                }
            })
            .collect();
        assert_eq!(yf, signs, "case {case}: the fused forward is the exact sign");
        assert!(yc.iter().zip(&signs).all(|(a, b)| (a - b).abs() <= 1e-6), "case {case}: the authors' value is the sign up to an ulp");
        for (a, b) in gxf.iter().zip(&gxc) {
            assert!((a - b).abs() <= 1e-6 * (1.0 + b.abs()), "case {case}: x gradient {a} vs {b}");
        }
        assert!((gbf[0] - gbc[0]).abs() <= 1e-4 * (1.0 + gbc[0].abs()), "case {case}: β gradient {} vs {}", gbf[0], gbc[0]);
        // The gradient does reach x and β (not all zero).
        assert!(gxf.iter().any(|&g| g != 0.0) && gbf[0] != 0.0, "case {case}: no gradient");
    }
}
