//! A BDC-T-4D video stream at full size (random weights, the benchmark rig): two warm-up
//! steps, then `N` timed steps, for `perf record`.
//! `cargo run --release -p bdc-occ --example stream_profile -- [N]`
fn main() -> anyhow::Result<()> {
    let n: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(2);
    let configs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let cfg = bdc_nn::net::NetConfig::from_file(&configs.join("bdc-t-4d.toml"))?;
    let device = bdc_nn::burn::tensor::Device::flex();
    let net = bdc_nn::net::BevStereo4DOcc::new(&cfg.model, &device)?;
    let engine = bdc_occ::lower::stereo_network(&net)?;
    drop(net);
    let [h, w] = engine.lss.input_size;
    let geo = bdc_occ::bench::rig_4d([h, w]);
    let img = bdc_engine::Tensor::from_vec(6, h, w, 3, (0..6 * h * w * 3).map(|i| ((i * 7919) % 255) as f32 / 64.0 - 2.0).collect());
    let isa = bdc_engine::Isa::current();
    let mut stream = bdc_engine::stereo_net::StereoStream::new();
    for f in [2, 1] {
        stream.step(&engine, isa, &img, &geo.frames[f]).map_err(|e| anyhow::anyhow!(e))?;
    }
    // The parts of one step, timed alone.
    let ms = |t: std::time::Instant| t.elapsed().as_secs_f64() * 1e3;
    let (g0, g1) = (&geo.frames[0], &geo.frames[1]);
    let t = std::time::Instant::now();
    let key = engine.key_frame(g0).map_err(|e| anyhow::anyhow!(e))?;
    let splan = engine.stereo_plan(g0, g1).map_err(|e| anyhow::anyhow!(e))?;
    let (p0, p1) =
        (engine.pool_plan(g0, &key).map_err(|e| anyhow::anyhow!(e))?, engine.pool_plan(g1, &key).map_err(|e| anyhow::anyhow!(e))?);
    println!("plans (stereo + 2 pools): {:.0} ms", ms(t));
    let t = std::time::Instant::now();
    let prev_stereo = engine.stereo_feature(isa, &img);
    println!("(stereo feature alone: {:.0} ms)", ms(t));
    let t = std::time::Instant::now();
    let mut feats = Vec::new();
    for image in 0..6 {
        let one = bdc_engine::Tensor::from_vec(1, h, w, 3, img.data[image * h * w * 3..(image + 1) * h * w * 3].to_vec());
        feats.push(engine.img_backbone.forward(isa, &one));
    }
    println!("ResNet, 6 images: {:.0} ms", ms(t));
    let t = std::time::Instant::now();
    let f = engine.image_features(isa, &img, &prev_stereo, &splan).map_err(|e| anyhow::anyhow!(e))?;
    println!("image features (ResNet + neck + cost volume): {:.0} ms", ms(t));
    let t = std::time::Instant::now();
    let b0 = engine.frame_bev(isa, &f, &key, &p0, 1).map_err(|e| anyhow::anyhow!(e))?;
    let b1 = engine.frame_bev(isa, &f, &key, &p1, 1).map_err(|e| anyhow::anyhow!(e))?;
    println!("depth net + pool + pre_process, 2 frames: {:.0} ms", ms(t));
    let t = std::time::Instant::now();
    let _ = engine.fuse(isa, &b1.pre_process, &b0.pre_process);
    println!("BEV encoder + neck + head: {:.0} ms", ms(t));
    for i in 0..n {
        let t = std::time::Instant::now();
        stream.step(&engine, isa, &img, &geo.frames[0]).map_err(|e| anyhow::anyhow!(e))?;
        println!("step {}: {:.0} ms", i + 1, t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(())
}
