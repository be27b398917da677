//! Writes a randomly initialised checkpoint of a config (for timing and memory work without a
//! trained model): `cargo run --release -p bdc-occ --example random_checkpoint -- configs/bdc-t.toml out.safetensors`
fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let (config, out) = (args.get(1).map_or("configs/bdc-t.toml", |s| s), args.get(2).map_or("random.safetensors", |s| s));
    let cfg = bdc_nn::net::NetConfig::from_file(std::path::Path::new(config))?;
    let device = bdc_nn::burn::tensor::Device::flex();
    device.seed(7);
    let net = bdc_nn::net::BevDetOcc::new(&cfg.model, &device)?;
    bdc_nn::state_dict::collect(&net).save_safetensors(std::path::Path::new(out))?;
    println!("wrote {out}");
    Ok(())
}
