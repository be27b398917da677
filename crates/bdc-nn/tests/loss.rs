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

/// `logit_adjustment` folded into the predicter's last bias moves every logit of class c by
/// exactly −τ·ln w_c (the head's output is affine in that bias), at every height and cell; a
/// mis-shaped bias is named with both shapes.
#[test]
fn logit_adjustment_folds_into_the_predicter_bias() {
    use bdc_nn::net::head::{fold_logit_adjustment, OccHead, PREDICTER_OUT_BIAS};
    use bdc_nn::state_dict::{collect, load, LoadMode, StateDict};
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/demo-bdc-t.toml")).unwrap();
    let mut cfg = bdc_nn::net::NetConfig::from_toml_str(&text).unwrap().model.occ_head.expect("an occupancy config");
    let (dz, classes) = (3, cfg.num_classes);
    cfg.dz = dz;
    let tau = cfg.logit_adjustment.expect("the demo config adjusts its logits");
    let weights = cfg.loss_class_weights().unwrap();
    let d = Device::flex();
    let head = OccHead::new(4, 4, dz, classes, None, &d).unwrap();
    let x = Tensor::<4>::random([1, 4, 2, 3], bdc_nn::burn::tensor::Distribution::Normal(0.0, 1.0), &d);
    let before = head.forward(x.clone()).logits.into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
    let mut sd = StateDict::default();
    for (k, e) in collect(&head).entries {
        sd.entries.insert(format!("occ_head.{k}"), e);
    }
    assert!(fold_logit_adjustment(&cfg, &mut sd).unwrap());
    let (head, _) = load(head, &sd.sub("occ_head"), LoadMode::Strict, &d).unwrap();
    let after = head.forward(x).logits.into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
    for (i, (a, b)) in after.iter().zip(&before).enumerate() {
        let want = b - tau as f32 * weights[i % classes].ln();
        assert!((a - want).abs() < 1e-5, "logit {i} (class {}): {a} vs {want}", i % classes);
    }
    // Free (weight 0.1) goes up, the objects (weight 4) go down.
    assert!(after[17] > before[17] && after[4] < before[4]);
    // Off: nothing changes. A bias of the wrong size is refused by name.
    let mut off = cfg.clone();
    off.logit_adjustment = None;
    assert!(!fold_logit_adjustment(&off, &mut sd.clone()).unwrap());
    sd.insert(PREDICTER_OUT_BIAS, vec![5], vec![0.0; 5]);
    let msg = fold_logit_adjustment(&cfg, &mut sd).unwrap_err().to_string();
    assert!(msg.contains(PREDICTER_OUT_BIAS) && msg.contains("[5]") && msg.contains(&format!("[{}]", dz * classes)), "{msg}");
}

/// mmdet's `GaussianFocalLoss(α = 2, γ = 4)` on CenterPoint's clamped sigmoid, cell by cell in
/// f64, and its gradient where the clamp is not active.
#[test]
fn gaussian_focal_loss_by_hand() {
    use bdc_nn::loss::gaussian_focal_loss_sum;
    let d = Device::flex().autodiff();
    let x = [2.0f32, -1.0, 0.3, -12.0, 0.0, 1.5];
    let t = [1.0f32, 0.5, 0.0, 0.0, 1.0, 0.9];
    let pos: Vec<f32> = t.iter().map(|&v| if v == 1.0 { 1.0 } else { 0.0 }).collect();
    let neg: Vec<f32> = t.iter().map(|&v| (1.0 - v).powi(4)).collect();
    let shape = [1, 2, 1, 3];
    let logits = Tensor::<4>::from_data(TensorData::new(x.to_vec(), shape), &d).require_grad();
    let l = gaussian_focal_loss_sum(
        logits.clone(),
        Tensor::<4>::from_data(TensorData::new(pos.clone(), shape), &d),
        Tensor::<4>::from_data(TensorData::new(neg.clone(), shape), &d),
    );
    let mut want = 0.0f64;
    for i in 0..6 {
        let p = (1.0 / (1.0 + (-(x[i] as f64)).exp())).clamp(1e-4, 1.0 - 1e-4);
        want += -(p + 1e-12).ln() * (1.0 - p).powi(2) * pos[i] as f64 - (1.0 - p + 1e-12).ln() * p * p * neg[i] as f64;
    }
    let got = l.clone().into_scalar::<f32>() as f64;
    assert!((got - want).abs() < 1e-5 * want.abs().max(1.0), "{got} vs {want}");
    let g = logits.grad(&l.backward()).unwrap().into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
    // d/dx of −ln(p)(1 − p)² at a positive: (1 − p)²·(−(1 − p)) + 2 ln(p)(1 − p)·p(1 − p).
    let p = 1.0 / (1.0 + (-2.0f64).exp());
    let want0 = -(1.0 - p).powi(3) + 2.0 * p.ln() * p * (1.0 - p).powi(2);
    assert!((g[0] as f64 - want0).abs() < 1e-5, "{} vs {want0}", g[0]);
    assert_eq!(g[3], 0.0, "the clamp stops the gradient of a saturated cell");
}

/// The L1 box loss gathers each object's 10-code at its cell and weighs each channel.
#[test]
fn box_l1_gathers_at_the_object_cells() {
    use bdc_nn::loss::box_l1_sum;
    let d = Device::flex().autodiff();
    let (c, h, w, m) = (10, 3, 4, 2);
    let pred: Vec<f32> = (0..c * h * w).map(|i| (i as f32 * 0.37).sin()).collect();
    let cells = [5i64, 11];
    let target: Vec<f32> = (0..c * m).map(|i| (i as f32 * 0.11).cos()).collect();
    let mask = [1.0f32, 0.0];
    let code_w = [1.0f32, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2];
    let ind: Vec<i64> = (0..c).flat_map(|_| cells).collect();
    let weight: Vec<f32> = (0..c).flat_map(|ch| mask.map(|mk| mk * code_w[ch])).collect();
    let p = Tensor::<4>::from_data(TensorData::new(pred.clone(), [1, c, h, w]), &d).require_grad();
    let l = box_l1_sum(
        p.clone(),
        Tensor::<3, Int>::from_data(TensorData::new(ind, [1, c, m]), &d),
        Tensor::<3>::from_data(TensorData::new(target.clone(), [1, c, m]), &d),
        Tensor::<3>::from_data(TensorData::new(weight, [1, c, m]), &d),
    );
    let mut want = 0.0f64;
    for ch in 0..c {
        // Only object 0 (cell 5) is masked in.
        want += ((pred[ch * h * w + 5] - target[ch * m]).abs() * code_w[ch]) as f64;
    }
    let got = l.clone().into_scalar::<f32>() as f64;
    assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    let g = p.grad(&l.backward()).unwrap().into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
    for ch in 0..c {
        let sign = if pred[ch * h * w + 5] > target[ch * m] { 1.0 } else { -1.0 };
        assert!((g[ch * h * w + 5] - sign * code_w[ch]).abs() < 1e-6, "channel {ch}");
        assert_eq!(g[ch * h * w + 11], 0.0, "the masked-out object's cell");
    }
}
