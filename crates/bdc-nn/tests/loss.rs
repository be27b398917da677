//! The occupancy loss against a hand-computed example.
use bdc_nn::burn::tensor::{Device, Int, Tensor, TensorData};
use bdc_nn::loss::occupancy_loss;

#[test]
fn masked_cross_entropy_by_hand() {
    let d = Device::flex().autodiff();
    // Three voxels, 18 classes. Voxel 0: logit 2 on its class 4; voxel 1: all zeros, label 17;
    // voxel 2 is masked out (a huge loss that must not count).
    let mut v = vec![0.0f32; 3 * 18];
    v[4] = 2.0;
    v[2 * 18] = 50.0;
    let logits = Tensor::<5>::from_data(TensorData::new(v, [1, 3, 1, 1, 18]), &d).require_grad();
    let labels = Tensor::<4, Int>::from_data(TensorData::new(vec![4i64, 17, 9], [1, 3, 1, 1]), &d);
    let mask = Tensor::<4>::from_data(TensorData::new(vec![1.0f32, 1.0, 0.0], [1, 3, 1, 1]), &d);
    let loss = occupancy_loss(logits.clone(), labels, mask);
    let ce0 = -(2.0f64 - (2.0f64.exp() + 17.0).ln());
    let ce1 = (18.0f64).ln();
    let want = (ce0 + ce1) / (2.0 + f32::EPSILON as f64);
    let got = loss.clone().into_data().convert::<f32>().try_into_vec::<f32>().unwrap()[0] as f64;
    assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    // Gradient: (softmax − onehot) / 2 on visible voxels, 0 on the masked one.
    let g = logits.grad(&loss.backward()).unwrap().into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
    let p4 = 2.0f64.exp() / (2.0f64.exp() + 17.0);
    assert!((g[4] as f64 - (p4 - 1.0) / 2.0).abs() < 1e-5);
    assert!((g[18 + 17] as f64 - (1.0 / 18.0 - 1.0) / 2.0).abs() < 1e-5);
    assert!(g[36..].iter().all(|&x| x == 0.0));
}

/// FlashOcc's `class_balance`: each visible voxel's CE is weighted by `1/ln(f + 0.001)` of its
/// label's nuScenes frequency and the sum divided by the weights' sum (its `avg_factor`).
#[test]
fn class_balanced_cross_entropy_by_hand() {
    use bdc_nn::loss::{class_balance_weights, NUSC_CLASS_FREQUENCIES};
    let w = class_balance_weights(18);
    assert_eq!(w.len(), 18);
    // car (4) and free (17) from the table by hand.
    assert!((w[4] as f64 - 1.0 / (16957802.001f64).ln()).abs() < 1e-7);
    assert!((w[17] as f64 - 1.0 / (1892500630.001f64).ln()).abs() < 1e-7);
    // Rarer classes weigh more.
    let rarest = (0..18).min_by(|&a, &b| NUSC_CLASS_FREQUENCIES[a].total_cmp(&NUSC_CLASS_FREQUENCIES[b])).unwrap();
    assert!(w.iter().all(|&x| x <= w[rarest]));
    let d = Device::flex();
    let mut v = vec![0.0f32; 2 * 18];
    v[4] = 2.0;
    let logits = Tensor::<5>::from_data(TensorData::new(v, [1, 2, 1, 1, 18]), &d);
    let labels = Tensor::<4, Int>::from_data(TensorData::new(vec![4i64, 17], [1, 2, 1, 1]), &d);
    // The loss's voxel weights: the camera mask times the class weight.
    let mask = Tensor::<4>::from_data(TensorData::new(vec![w[4], w[17]], [1, 2, 1, 1]), &d);
    let got = occupancy_loss(logits, labels, mask).into_data().convert::<f32>().try_into_vec::<f32>().unwrap()[0] as f64;
    let ce0 = -(2.0f64 - (2.0f64.exp() + 17.0).ln());
    let ce1 = (18.0f64).ln();
    let want = (w[4] as f64 * ce0 + w[17] as f64 * ce1) / (w[4] as f64 + w[17] as f64 + f32::EPSILON as f64);
    assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    // Not the unweighted mean.
    assert!((got - (ce0 + ce1) / 2.0).abs() > 1e-3);
}
