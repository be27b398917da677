//! Runs whole frames of a deploy file at a precision, for profilers:
//! `cargo run --release -p bdc-occ --example frame_profile -- model.bdc bf16 3`
//! (`perf record -g target/release/examples/frame_profile model.bdc bf16 3`).
fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let model = args.get(1).map_or("model.bdc", |s| s);
    let precision = bdc_engine::fconv::Precision::parse(args.get(2).map_or("f32", |s| s)).ok_or_else(|| anyhow::anyhow!("f32 or bf16"))?;
    let frames: usize = args.get(3).map_or(Ok(3), |s| s.parse())?;
    precision.set().map_err(anyhow::Error::msg)?;
    let d = bdc_occ::deploy::Deployed::load(std::path::Path::new(model))?;
    let [h, w] = d.network.input_size;
    let plan = d.plan(&bdc_occ::bench::rig(1, [h, w]))?;
    let imgs: Vec<f32> = (0..6 * 3 * h * w).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0).collect();
    for f in 0..frames {
        let t = std::time::Instant::now();
        d.run(bdc_engine::Isa::current(), &imgs, &plan)?;
        println!("frame {f}: {:.0} ms ({})", t.elapsed().as_secs_f64() * 1e3, precision.name());
    }
    Ok(())
}
