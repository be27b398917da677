//! `train --init`: the checkpoints every published run starts from (issue 13): torchvision's
//! ImageNet ResNet-50 (`resnet50-*.pth`, keys `conv1.weight`, `layer1.0.…`, `fc.…`), mapped
//! onto `img_backbone.` with the classifier dropped, or a BEVDet detection checkpoint
//! (`bevdet-r50-cbgs.pth`, `bevdet-r50-4d-stereo-cbgs.pth`), whose matching keys load as they
//! are. What was loaded and what stays random is reported per top-level part.
use bdc_nn::state_dict::{LoadReport, StateDict};

/// `sd` with torchvision's ResNet keys moved under `img_backbone.` (other checkpoints as they are).
pub fn for_network(mut sd: StateDict) -> StateDict {
    let torchvision = sd.entries.keys().any(|k| k.starts_with("layer1.")) && !sd.entries.keys().any(|k| k.starts_with("img_backbone."));
    if !torchvision {
        return sd;
    }
    let entries = std::mem::take(&mut sd.entries);
    sd.entries = entries.into_iter().filter(|(k, _)| !k.starts_with("fc.")).map(|(k, v)| (format!("img_backbone.{k}"), v)).collect();
    sd
}

/// One line per top-level part of the network: how many of its tensors were loaded and how
/// many were left at their random initialisation.
pub fn prefix_report(report: &LoadReport) -> String {
    let part = |k: &str| k.split('.').next().unwrap_or(k).to_string();
    let mut parts: std::collections::BTreeMap<String, (usize, usize)> = Default::default();
    for k in &report.loaded {
        parts.entry(part(k)).or_default().0 += 1;
    }
    for k in report.missing.iter().map(|m| &m.0).chain(report.mismatched.iter().map(|m| &m.0)) {
        parts.entry(part(k)).or_default().1 += 1;
    }
    parts
        .iter()
        .map(|(p, (loaded, random))| {
            let state = match (loaded, random) {
                (0, _) => "left at random".to_string(),
                (_, 0) => "loaded".to_string(),
                _ => format!("partly loaded ({random} tensors left at random)"),
            };
            format!("  {p}: {loaded} tensors loaded, {state}\n")
        })
        .collect()
}
