//! Time to load and preprocess one 6-camera sample (decode, resize, crop, normalise, labels),
//! single-threaded, in test and train mode: `cargo run --release -p bdc-occ --example
//! data_timing -- DATA_DIR [H W]`.
use bdc_data::loader::{prepare, PrepareOptions};
use bdc_data::nuscenes::NuScenes;
use bdc_data::pipeline::AugConfig;
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let root = std::path::PathBuf::from(args.get(1).map(String::as_str).unwrap_or("/tmp/synth_occ3d"));
    let h: u32 = args.get(2).and_then(|v| v.parse().ok()).unwrap_or(256);
    let w: u32 = args.get(3).and_then(|v| v.parse().ok()).unwrap_or(704);
    let ns = NuScenes::open(&root, &NuScenes::detect_version(&root)?)?;
    let tokens: Vec<String> = ns.scenes.iter().flat_map(|s| ns.scene_samples(s).unwrap_or_default()).collect();
    let infos: Vec<_> = tokens.iter().map(|t| ns.sample_info(t)).collect::<Result<_, _>>()?;
    for train in [false, true] {
        let opts = PrepareOptions {
            aug: AugConfig::nuscenes((h, w)),
            train,
            label_dims: None,
            with_labels: true,
            depth_range: None,
            boxes: None,
            seed: 0,
        };
        let t = Instant::now();
        for (i, info) in infos.iter().enumerate() {
            prepare(info, &opts, i as u64)?;
        }
        let per = t.elapsed().as_secs_f64() / infos.len() as f64;
        println!(
            "{} mode: {:.3} s per 6-camera sample ({} samples, {}x{} source → {h}x{w})",
            if train { "train" } else { "test" },
            per,
            infos.len(),
            infos[0].cameras[0].width,
            infos[0].cameras[0].height
        );
    }
    Ok(())
}
