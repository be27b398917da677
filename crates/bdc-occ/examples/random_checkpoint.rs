//! Writes a randomly initialised checkpoint of a config (for timing, memory and export work
//! without a trained model): `cargo run --release -p bdc-occ --example random_checkpoint --
//! configs/bdc-t.toml out.safetensors [--shifts]`; the single-frame or the 4D-stereo network,
//! as the config says.
//!
//! `--shifts` also draws the pre-sign shifts (LearnableBias, ReDistribution's b, the RPReLU
//! biases) from U(−0.1, 0.1) instead of their zero init: with zero shifts every empty BEV cell
//! reaches a `Sign` as exactly 0, where float rounding order decides the sign (a tie a trained
//! network does not have), so runtimes that sum in other orders disagree on a few labels.
fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let (config, out) = (args.get(1).map_or("configs/bdc-t.toml", |s| s), args.get(2).map_or("random.safetensors", |s| s));
    let shifts = args.iter().any(|a| a == "--shifts");
    let cfg = bdc_nn::net::NetConfig::from_file(std::path::Path::new(config))?;
    let device = bdc_nn::burn::tensor::Device::flex();
    device.seed(7);
    // Either network: the single-frame one or the 4D-stereo one, as the config says.
    let net = bdc_nn::net::OccNet::new(&cfg.model, &device)?;
    let mut sd = bdc_nn::state_dict::collect(&net);
    if shifts {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        for (k, e) in sd.entries.iter_mut() {
            if (k.ends_with(".bias") && e.shape.len() == 4) || k.ends_with(".b") {
                for v in e.values.iter_mut() {
                    state ^= state << 13;
                    state ^= state >> 7;
                    state ^= state << 17;
                    *v = ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.2;
                }
            }
        }
    }
    sd.save_safetensors(std::path::Path::new(out))?;
    println!("wrote {out}");
    Ok(())
}
