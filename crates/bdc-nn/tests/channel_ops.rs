//! The fused per-channel training ops (`layers/channel_ops.rs`) against the layers built from
//! burn's ops: RPReLU and the redistribution with the same value bit for bit and the same
//! gradients, batch norm against `batch_norm_train` (value, gradients of x, γ, β and the
//! running statistics), a batch norm synchronised across two replica threads against one net
//! on both samples, and the one-pass moments against an f64 reference on channels whose mean
//! is far from 0. Random and odd shapes (planes not a multiple of the eight lanes, 1×1 maps).
use bdc_nn::burn::module::Param;
use bdc_nn::burn::tensor::module::batch_norm_train;
use bdc_nn::burn::tensor::{Device, Tensor, TensorData};
use bdc_nn::layers::channel_ops::{self, kernels};
use bdc_nn::layers::sync_batch_norm::{in_sync_group, SyncGroup};
use bdc_nn::layers::{BatchNorm2d, RPRelu, ReDistribution};

#[path = "../../../test-support/rng.rs"]
mod rng;
use rng::Rng;

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().unwrap()
}

fn tensor<const D: usize>(v: Vec<f32>, shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

fn close(a: &[f32], b: &[f32], tol: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol * (1.0 + y.abs()), "{what}[{i}]: {x} vs {y}");
    }
}

fn random_shape(rng: &mut Rng) -> [usize; 4] {
    let plane = rng.pick(&[(1, 1), (1, 7), (3, 5), (8, 8), (5, 13), (4, 2)]);
    [1 + rng.below(3), 1 + rng.below(9), plane.0, plane.1]
}

#[test]
fn fused_rprelu_has_the_composed_value_and_gradients() {
    let device = Device::flex().autodiff();
    assert!(channel_ops::fused_on(&device), "burn-flex under autodiff takes the fused path");
    let mut rng = Rng(0x5eed_0001);
    for case in 0..16 {
        let shape = random_shape(&mut rng);
        let c = shape[1];
        let n: usize = shape.iter().product();
        let data: Vec<f32> = (0..n).map(|_| 2.0 * rng.uniform()).collect();
        let upstream: Vec<f32> = (0..n).map(|_| rng.uniform()).collect();
        let mut act = RPRelu::new(c, &device);
        act.pr_bias0.bias = Param::from_tensor(tensor((0..c).map(|_| 0.3 * rng.uniform()).collect(), [1, c, 1, 1], &device));
        act.pr_prelu.weight = Param::from_tensor(tensor((0..c).map(|_| 0.25 + 0.5 * rng.uniform()).collect(), [c], &device));
        act.pr_bias1.bias = Param::from_tensor(tensor((0..c).map(|_| 0.3 * rng.uniform()).collect(), [1, c, 1, 1], &device));
        let run = |fused: bool| {
            let x = tensor(data.clone(), shape, &device).require_grad();
            let y = if fused { act.forward(x.clone()) } else { act.forward_composed(x.clone()) };
            let grads = (y.clone() * tensor(upstream.clone(), shape, &device)).sum().backward();
            let g = |t: Tensor<4>| values(t.grad(&grads).unwrap());
            (
                values(y),
                g(x),
                g(act.pr_bias0.bias.val()),
                values(act.pr_prelu.weight.val().grad(&grads).unwrap()),
                g(act.pr_bias1.bias.val()),
            )
        };
        let (yf, dxf, db0f, daf, db1f) = run(true);
        let (yc, dxc, db0c, dac, db1c) = run(false);
        assert_eq!(yf, yc, "case {case}: the fused value is the composed one bit for bit");
        close(&dxf, &dxc, 1e-6, &format!("case {case}: dx"));
        close(&db0f, &db0c, 1e-5, &format!("case {case}: db0"));
        close(&daf, &dac, 1e-5, &format!("case {case}: da"));
        close(&db1f, &db1c, 1e-5, &format!("case {case}: db1"));
        assert!(dxf.iter().any(|&g| g != 0.0) && daf.iter().any(|&g| g != 0.0), "case {case}: gradients reach x and a");
    }
}

#[test]
fn fused_rprelu_takes_torch_prelu_slope_at_zero() {
    // At z = x + b0 = 0 torch.prelu's gradient is a (its rule is z > 0 ? 1 : a).
    let x = [0.0f32, 1.0, -1.0];
    let (dx, _, da, _) = kernels::rprelu_backward(&x, &[1.0, 1.0, 1.0], 1, 3, &[0.0], &[0.25]);
    assert_eq!(dx, vec![0.25, 1.0, 0.25]);
    assert_eq!(da, vec![-1.0]);
}

#[test]
fn fused_redistribution_has_the_composed_value_and_gradients() {
    let device = Device::flex().autodiff();
    let mut rng = Rng(0x5eed_0002);
    for case in 0..16 {
        let shape = random_shape(&mut rng);
        let c = shape[1];
        let n: usize = shape.iter().product();
        let data: Vec<f32> = (0..n).map(|_| 3.0 * rng.uniform()).collect();
        let upstream: Vec<f32> = (0..n).map(|_| rng.uniform()).collect();
        let mut shift = ReDistribution::new(c, &device);
        shift.k = Param::from_tensor(tensor((0..c).map(|_| 1.0 + 0.5 * rng.uniform()).collect(), [1, c, 1, 1], &device));
        shift.b = Param::from_tensor(tensor((0..c).map(|_| 0.5 * rng.uniform()).collect(), [1, c, 1, 1], &device));
        let run = |fused: bool| {
            let x = tensor(data.clone(), shape, &device).require_grad();
            let y = if fused { shift.forward(x.clone()) } else { shift.forward_composed(x.clone()) };
            let grads = (y.clone() * tensor(upstream.clone(), shape, &device)).sum().backward();
            let g = |t: Tensor<4>| values(t.grad(&grads).unwrap());
            (values(y), g(x), g(shift.k.val()), g(shift.b.val()))
        };
        let (yf, dxf, dkf, dbf) = run(true);
        let (yc, dxc, dkc, dbc) = run(false);
        assert_eq!(yf, yc, "case {case}: the fused value is the composed one bit for bit");
        close(&dxf, &dxc, 1e-6, &format!("case {case}: dx"));
        close(&dkf, &dkc, 1e-5, &format!("case {case}: dk"));
        close(&dbf, &dbc, 1e-5, &format!("case {case}: db"));
    }
}

/// burn's own `batch_norm_train` with the given upstream gradient: value, dx, dγ, dβ, the
/// batch mean and biased variance.
#[allow(clippy::type_complexity)]
fn burn_batch_norm(
    data: &[f32],
    shape: [usize; 4],
    weight: &[f32],
    bias: &[f32],
    upstream: &[f32],
) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) {
    let device = Device::flex().autodiff();
    let c = shape[1];
    let x = tensor(data.to_vec(), shape, &device).require_grad();
    let w = tensor(weight.to_vec(), [c], &device).require_grad();
    let b = tensor(bias.to_vec(), [c], &device).require_grad();
    let out = batch_norm_train(x.clone(), w.clone(), b.clone(), 1e-5);
    let grads = (out.output.clone() * tensor(upstream.to_vec(), shape, &device)).sum().backward();
    (
        values(out.output),
        values(x.grad(&grads).unwrap()),
        values(w.grad(&grads).unwrap()),
        values(b.grad(&grads).unwrap()),
        values(out.mean),
        values(out.variance),
    )
}

fn with_params(bn: &mut BatchNorm2d, weight: &[f32], bias: &[f32], device: &Device) {
    let c = weight.len();
    bn.weight = Param::from_tensor(tensor(weight.to_vec(), [c], device));
    bn.bias = Param::from_tensor(tensor(bias.to_vec(), [c], device));
}

#[test]
fn fused_batch_norm_equals_burns_batch_norm_train() {
    let device = Device::flex().autodiff();
    let mut rng = Rng(0x5eed_0003);
    for case in 0..12 {
        let mut shape = random_shape(&mut rng);
        if shape[0] * shape[2] * shape[3] < 2 {
            shape[0] = 2;
        }
        let c = shape[1];
        let n: usize = shape.iter().product();
        let offset = 4.0 * rng.uniform();
        let data: Vec<f32> = (0..n).map(|_| offset + 2.0 * rng.uniform()).collect();
        let upstream: Vec<f32> = (0..n).map(|_| rng.uniform()).collect();
        let weight: Vec<f32> = (0..c).map(|_| 1.0 + 0.5 * rng.uniform()).collect();
        let bias: Vec<f32> = (0..c).map(|_| 0.5 * rng.uniform()).collect();
        let (y_ref, dx_ref, dw_ref, db_ref, mean_ref, var_ref) = burn_batch_norm(&data, shape, &weight, &bias, &upstream);

        let mut bn = BatchNorm2d::new(c, &device);
        with_params(&mut bn, &weight, &bias, &device);
        let x = tensor(data.clone(), shape, &device).require_grad();
        let y = bn.forward(x.clone());
        let grads = (y.clone() * tensor(upstream.clone(), shape, &device)).sum().backward();
        close(&values(y), &y_ref, 2e-5, &format!("case {case}: y"));
        close(&values(x.grad(&grads).unwrap()), &dx_ref, 1e-4, &format!("case {case}: dx"));
        close(&values(bn.weight.val().grad(&grads).unwrap()), &dw_ref, 1e-4, &format!("case {case}: dγ"));
        close(&values(bn.bias.val().grad(&grads).unwrap()), &db_ref, 1e-4, &format!("case {case}: dβ"));
        // Running statistics: momentum 0.1 from (0, 1) with PyTorch's unbiased variance.
        let count = (shape[0] * shape[2] * shape[3]) as f32;
        let mean_expected: Vec<f32> = mean_ref.iter().map(|m| 0.1 * m).collect();
        let var_expected: Vec<f32> = var_ref.iter().map(|v| 0.9 + 0.1 * v * count / (count - 1.0)).collect();
        close(&values(bn.running_mean.value()), &mean_expected, 1e-5, &format!("case {case}: running mean"));
        close(&values(bn.running_var.value()), &var_expected, 1e-5, &format!("case {case}: running var"));
    }
}

#[test]
fn batch_norm_synchronised_over_two_replicas_is_one_batch_norm_over_both_samples() {
    let device = Device::flex().autodiff();
    let mut rng = Rng(0x5eed_0004);
    let (c, h, w) = (5, 3, 7);
    let per = c * h * w;
    let data: Vec<f32> = (0..2 * per).map(|i| if i < per { 1.0 } else { -0.5 } + rng.uniform()).collect();
    let upstream: Vec<f32> = (0..2 * per).map(|_| rng.uniform()).collect();
    let weight: Vec<f32> = (0..c).map(|_| 1.0 + 0.3 * rng.uniform()).collect();
    let bias: Vec<f32> = (0..c).map(|_| 0.3 * rng.uniform()).collect();
    let (y_ref, dx_ref, dw_ref, db_ref, _, _) = burn_batch_norm(&data, [2, c, h, w], &weight, &bias, &upstream);

    let group = SyncGroup::new(2);
    let replica = |rank: usize| {
        let (data, upstream, weight, bias, group, device) = (&data, &upstream, &weight, &bias, &group, &device);
        move || {
            in_sync_group(group, rank, || {
                let mut bn = BatchNorm2d::new(c, device);
                with_params(&mut bn, weight, bias, device);
                let part = |v: &[f32]| v[rank * per..(rank + 1) * per].to_vec();
                let x = tensor(part(data), [1, c, h, w], device).require_grad();
                let y = bn.forward(x.clone());
                let grads = (y.clone() * tensor(part(upstream), [1, c, h, w], device)).sum().backward();
                (
                    values(y),
                    values(x.grad(&grads).unwrap()),
                    values(bn.weight.val().grad(&grads).unwrap()),
                    values(bn.bias.val().grad(&grads).unwrap()),
                )
            })
        }
    };
    let (r0, r1) = std::thread::scope(|s| {
        let a = s.spawn(replica(0));
        let b = s.spawn(replica(1));
        (a.join().unwrap(), b.join().unwrap())
    });
    let joined = |a: &[f32], b: &[f32]| [a, b].concat();
    close(&joined(&r0.0, &r1.0), &y_ref, 2e-5, "y");
    close(&joined(&r0.1, &r1.1), &dx_ref, 1e-4, "dx");
    // Each replica's γ/β gradient is its own samples' share; their sum is the batch's.
    let summed = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x + y).collect::<Vec<f32>>();
    close(&summed(&r0.2, &r1.2), &dw_ref, 1e-4, "dγ");
    close(&summed(&r0.3, &r1.3), &db_ref, 1e-4, "dβ");
}

#[test]
fn one_pass_moments_keep_the_variance_of_channels_far_from_zero() {
    let mut rng = Rng(0x5eed_0005);
    for &(offset, spread) in &[(0.0f64, 1.0f64), (1000.0, 1.0), (-3.0e4, 0.5), (1.0e-3, 1.0e-4)] {
        let (n, c, plane) = (3, 4, 37);
        let x: Vec<f32> = (0..n * c * plane).map(|_| (offset + spread * rng.uniform() as f64) as f32).collect();
        let m = kernels::moments(&x, c, plane);
        for ch in 0..c {
            let vals: Vec<f64> = (0..n).flat_map(|b| x[(b * c + ch) * plane..(b * c + ch + 1) * plane].iter().map(|&v| v as f64)).collect();
            let count = vals.len() as f64;
            let mean = vals.iter().sum::<f64>() / count;
            let var = vals.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / count;
            let (got_mean, got_var) = (m[ch] / count, m[c + ch] / count - (m[ch] / count).powi(2));
            assert!((got_mean - mean).abs() <= 1e-6 * spread + 1e-7 * mean.abs(), "offset {offset}: mean {got_mean} vs {mean}");
            assert!((got_var - var).abs() <= 1e-4 * var, "offset {offset}, spread {spread}: variance {got_var} vs {var}");
        }
    }
}
