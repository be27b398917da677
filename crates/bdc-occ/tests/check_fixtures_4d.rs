//! `check-fixtures` over the 4D-stereo fixtures (`../shared/fixtures-4d`, or
//! `BDC_FIXTURES_4D`): the three whole networks (FP, BDC-B, BDC-T) with every intermediate, the
//! cost volume and the SID depth loss must pass in the training graph; and a description that
//! changes what the authors' code computes (no +5 bias, linear instead of SID bins) must fail.
#[path = "../../../test-support/scratch.rs"]
mod scratch;
use bdc_occ::fixtures::{check_all, check_one, Outcome};
use scratch::scratch;
use std::path::PathBuf;

fn dir() -> PathBuf {
    let d = bdc_nn::fixtures_4d_root();
    assert!(d.is_dir(), "4D fixtures folder {} not found (set BDC_FIXTURES_4D)", d.display());
    d
}

#[test]
fn every_4d_fixture_passes_in_the_training_graph() {
    let d = dir();
    let mut out = Vec::new();
    let (passed, failed, skipped) = check_all(std::slice::from_ref(&d), &mut out).unwrap();
    let text = String::from_utf8(out).unwrap();
    assert_eq!((failed, skipped), (0, 0), "{text}");
    let jsons = std::fs::read_dir(&d).unwrap().filter(|e| e.as_ref().unwrap().path().extension().is_some_and(|x| x == "json")).count();
    assert_eq!(passed, jsons, "{text}");
    for name in ["net4d_fp_flashocc ", "net4d_bdc_b ", "net4d_bdc_t ", "stereo_cost_volume ", "depth_loss_sid "] {
        assert!(text.lines().any(|l| l.starts_with("ok") && l.contains(name)), "{name}: {text}");
    }
}

/// The copy's folder (removed when the guard drops) and its edited description.
fn edited_copy(name: &str, tag: &str, from: &str, to: &str) -> (scratch::Scratch, PathBuf) {
    let tmp = scratch(tag);
    std::fs::create_dir_all(&tmp).unwrap();
    let d = dir();
    std::fs::copy(d.join(format!("{name}.pth")), tmp.join(format!("{name}.pth"))).unwrap();
    let text = std::fs::read_to_string(d.join(format!("{name}.json"))).unwrap();
    assert!(text.contains(from), "`{from}` not in {name}.json");
    std::fs::write(tmp.join(format!("{name}.json")), text.replace(from, to)).unwrap();
    let json = tmp.join(format!("{name}.json"));
    (tmp, json)
}

fn fails((_folder, json): (scratch::Scratch, PathBuf), what: &str) {
    let r = check_one(&json);
    assert!(matches!(r.outcome, Outcome::Failed(..)), "{what}: must fail, got {:?}", r.outcome);
    std::fs::remove_dir_all(json.parent().unwrap()).ok();
}

#[test]
fn changing_what_the_authors_compute_fails() {
    // Without the +5 on exactly-zero warped samples the cost volume differs.
    fails(edited_copy("stereo_cost_volume", "nobias", "\"bias\": 5.0", "\"bias\": 0.0"), "cost volume without its bias");
    // Linear depth bins instead of SID move every frustum point and the depth net's input.
    fails(edited_copy("net4d_fp_flashocc", "nosid", "\"sid\": true", "\"sid\": false"), "a 4D network with linear bins");
    // The depth loss with linear bins labels other bins.
    fails(edited_copy("depth_loss_sid", "lin", "\"sid\": true", "\"sid\": false"), "the depth loss with linear bins");
}

#[test]
fn sid_depth_bins_are_the_authors_f32_values() {
    use bdc_engine::geometry::{GridConfig, LssConfig};
    for name in ["stereo_cost_volume", "depth_loss_sid"] {
        let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir().join(format!("{name}.json"))).unwrap()).unwrap();
        let depth: [f64; 3] = serde_json::from_value(json["args"]["grid_config"]["depth"].clone()).unwrap();
        let want: Vec<f32> = serde_json::from_value(json["args"]["sid_depths"].clone()).unwrap();
        let axis = [-40.0, 40.0, 0.4];
        let lss = LssConfig {
            grid: GridConfig { x: axis, y: axis, z: [-1.0, 5.4, 6.4], depth },
            input_size: [64, 176],
            in_channels: 1,
            out_channels: 1,
            downsample: 16,
            sid: true,
        };
        let got: Vec<f32> = lss.depth_values().iter().map(|&v| v as f32).collect();
        assert_eq!(got.len(), want.len(), "{name}");
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            // f32 exp/ln may differ from PyTorch's by an ulp.
            assert!((g - w).abs() <= 2.0 * f32::EPSILON * w.abs(), "{name}: bin {i}: {g} vs the authors' {w}");
        }
    }
}

#[test]
fn every_4d_fixture_passes_through_the_engine_on_every_isa() {
    use bdc_occ::fixtures::{check_all_with, Runner};
    let d = dir();
    let mut out = Vec::new();
    let (passed, failed, skipped) = check_all_with(std::slice::from_ref(&d), &Runner::Engine, &mut out).unwrap();
    let text = String::from_utf8(out).unwrap();
    assert_eq!(failed, 0, "{text}");
    assert_eq!((passed, skipped), (5, 0), "{text}");
    for name in ["net4d_fp_flashocc ", "net4d_bdc_b ", "net4d_bdc_t ", "stereo_cost_volume ", "depth_loss_sid "] {
        assert!(text.lines().any(|l| l.starts_with("ok") && l.contains(name)), "{name}: {text}");
    }
}
