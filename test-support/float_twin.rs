//! A binarized config's float twin for the tests that compare CPU replicas with one net: the
//! binary classes of the image neck, BEV backbone, BEV neck and head replaced by their float
//! ones and the `with_bn` lines dropped (a binarized network's signs turn the float rounding of
//! statistics synchronised in another order into changed activations).
#![allow(dead_code)]

/// `config` with BDC's binary classes made float; `head` is (binary class, float class).
pub fn float_twin(config: &str, head: (&str, &str)) -> String {
    let float = config
        .replace("\"Binary_CustomFPN_BDC\"", "\"CustomFPN\"")
        .replace("\"BinaryResNetBDCDown\"", "\"CustomResNet\"")
        .replace("\"Binary_FPN_LSS_BDC_Up\"", "\"FPN_LSS\"")
        .replace(&format!("\"{}\"", head.0), &format!("\"{}\"", head.1))
        .lines()
        .filter(|l| !l.starts_with("with_bn"))
        .collect::<Vec<_>>()
        .join("\n");
    assert_ne!(float, config, "the config had no binary parts to replace");
    float
}
