//! Structure of the unit versions and shape errors.
use bdc_nn::burn::tensor::{Device, Distribution, Tensor};
use bdc_nn::state_dict::module_keys;
use bdc_nn::units::{BdcConfig, BdcUnit, BdcVariant, BiMattingUnit, Forward, KernelPlan};

fn keys(u: &BdcUnit) -> Vec<String> {
    module_keys(u).into_iter().map(|(k, _)| k).collect()
}

fn conv_kernels(u: &BdcUnit) -> Vec<usize> {
    module_keys(u)
        .into_iter()
        .filter(|(k, s)| k.starts_with("binary_conv_relu.") && k.ends_with(".weight") && s.len() == 4)
        .map(|(_, s)| s[2])
        .collect()
}

#[test]
fn versions_follow_the_paper() {
    let d = Device::flex();
    let v0 = BdcUnit::new(&BdcConfig::variant(BdcVariant::V0, false), 8, 8, 1, &d).unwrap();
    let v1 = BdcUnit::new(&BdcConfig::variant(BdcVariant::V1, false), 8, 8, 1, &d).unwrap();
    let v2 = BdcUnit::new(&BdcConfig::variant(BdcVariant::V2, false), 8, 8, 1, &d).unwrap();
    let v3 = BdcUnit::new(&BdcConfig::variant(BdcVariant::V3, false), 8, 8, 1, &d).unwrap();
    assert_eq!(conv_kernels(&v0), vec![3]);
    assert_eq!(conv_kernels(&v1), vec![3, 1]);
    assert_eq!(conv_kernels(&v2), vec![3, 1, 1, 1], "V2 appends MulBiconv_2");
    assert_eq!(conv_kernels(&v3), vec![3, 1]);
    assert!(!keys(&v2).iter().any(|k| k.starts_with("se_block")));
    assert!(keys(&v3).contains(&"se_block.fc.2.weight".to_string()));
    let mut n0 = BdcConfig::v3(false);
    n0.mul_biconv_n = 0;
    let v3n0 = BdcUnit::new(&n0, 8, 8, 1, &d).unwrap();
    assert!(!keys(&v3n0).iter().any(|k| k.starts_with("se_block")), "N = 0: branch without weights");
    for u in [&v0, &v1, &v2, &v3, &v3n0] {
        let x = Tensor::<4>::random([2, 8, 5, 7], Distribution::Normal(0.0, 1.0), &d);
        assert_eq!(u.forward(x).dims(), [2, 8, 5, 7]);
    }
}

#[test]
fn kernel_ablation_plans() {
    let d = Device::flex();
    for (text, want) in [("3->1", vec![3, 1]), ("3->3", vec![3, 3]), ("1->1", vec![1, 1]), ("3->3->1", vec![3, 3, 1])] {
        let mut cfg = BdcConfig::variant(BdcVariant::V1, true);
        cfg.kernels = KernelPlan::parse(text).unwrap();
        let u = BdcUnit::new(&cfg, 8, 16, 2, &d).unwrap();
        assert_eq!(conv_kernels(&u), want, "{text}");
        let x = Tensor::<4>::random([1, 8, 6, 4], Distribution::Normal(0.0, 1.0), &d);
        assert_eq!(u.forward(x).dims(), [1, 16, 3, 2]);
    }
    assert!(KernelPlan::parse("5->1").is_err());
}

#[test]
fn impossible_shapes_are_errors() {
    let d = Device::flex();
    let e = BdcUnit::new(&BdcConfig::v3(false), 8, 24, 1, &d).unwrap_err();
    assert!(e.to_string().contains("8 -> 24"), "{e}");
    assert!(BdcUnit::new(&BdcConfig::v3(false), 8, 8, 3, &d).is_err());
    assert!(BiMattingUnit::new(8, 24, 1, &d).is_err());
}

#[test]
fn grouped_units_run() {
    let d = Device::flex();
    let mut cfg = BdcConfig::v3(true);
    cfg.groups = 4;
    let u = BdcUnit::new(&cfg, 8, 16, 2, &d).unwrap();
    let w = module_keys(&u).into_iter().find(|(k, _)| k == "binary_conv_relu.0.weight").unwrap().1;
    assert_eq!(w, vec![8, 2, 3, 3]);
    let x = Tensor::<4>::random([1, 8, 6, 6], Distribution::Normal(0.0, 1.0), &d);
    assert_eq!(u.forward(x).dims(), [1, 16, 3, 3]);
    cfg.groups = 3;
    assert!(BdcUnit::new(&cfg, 8, 16, 1, &d).is_err());
}
