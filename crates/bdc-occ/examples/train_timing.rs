//! Training-speed numbers for BENCHMARKS.md (issue 5): forward + backward of one BDC unit at
//! each BEV-encoder size of BDC-T (128 ch at 100², 256 at 50², 512 at 25², batch 1), and one
//! whole training step (forward, masked loss, backward, global-norm clip, AdamW) split into
//! its phases, for the demo config and, with `--full`, BDC-T at full size (batch 1).
//!
//! `cargo run --release -p bdc-occ --example train_timing -- [--full] [--runs N]`
use bdc_nn::burn::module::Module;
use bdc_nn::burn::optim::{AdamWConfig, GradientsParams};
use bdc_nn::burn::tensor::{Device, Distribution, Int, Tensor};
use bdc_nn::loss::occupancy_loss;
use bdc_nn::net::{BevDetOcc, CameraGeometry, NetConfig};
use bdc_nn::units::{BdcConfig, BdcUnit, Forward};
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn unit_timings(runs: usize) {
    let device = Device::flex().autodiff();
    println!("## One BDC unit (V3, BDC-T's BEV encoder, with_bn = false), batch 1");
    println!("| channels | size | forward (ms) | forward + backward (ms) |");
    println!("|---:|---:|---:|---:|");
    for (c, s) in [(128usize, 100usize), (256, 50), (512, 25)] {
        let unit = BdcUnit::new(&BdcConfig::v3(false), c, c, 1, &device).expect("unit");
        let (mut fwd, mut both) = (Vec::new(), Vec::new());
        for i in 0..=runs {
            let x = Tensor::<4>::random([1, c, s, s], Distribution::Normal(0.0, 1.0), &device).require_grad();
            let t = Instant::now();
            let y = unit.forward(x.clone());
            let _ = y.clone().sum().into_scalar::<f32>();
            let tf = t.elapsed().as_secs_f64();
            let grads = y.sum().backward();
            let g = x.grad(&grads).expect("input grad");
            let _ = g.sum().into_scalar::<f32>();
            let tb = t.elapsed().as_secs_f64();
            if i > 0 {
                fwd.push(tf);
                both.push(tb);
            }
        }
        println!("| {c} | {s}×{s} | {:.1} | {:.1} |", 1e3 * median(fwd), 1e3 * median(both));
    }
}

fn step_timings(config: &str, batch: usize, runs: usize) -> anyhow::Result<()> {
    let cfg = NetConfig::from_file(std::path::Path::new(config))?;
    let device = Device::flex().autodiff();
    device.seed(0);
    let mut net = BevDetOcc::new(&cfg.model, &device)?;
    let mut optim = AdamWConfig::new().with_weight_decay(1e-2).with_epsilon(1e-8).init();
    let [h, w] = cfg.model.img_view_transformer.input_size;
    let [x, y, z] = bdc_occ::inputs::label_dims(&cfg);
    let geometry: CameraGeometry = bdc_occ::bench::rig(batch, [h, w]);
    let (mut tf, mut tb, mut to, mut tt) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for i in 0..=runs {
        let imgs = Tensor::<5>::random([batch, 6, 3, h, w], Distribution::Normal(0.0, 1.0), &device);
        let labels = Tensor::<4, Int>::random([batch, x, y, z], Distribution::Uniform(0.0, 18.0), &device);
        let mask = Tensor::<4>::ones([batch, x, y, z], &device);
        let t = Instant::now();
        let out = net.forward(imgs, &geometry)?;
        let loss = occupancy_loss(out.logits, labels, mask);
        let _ = loss.clone().into_scalar::<f32>();
        let t1 = t.elapsed().as_secs_f64();
        let mut grads = GradientsParams::from_grads(loss.backward(), &net);
        let t2 = t.elapsed().as_secs_f64();
        bdc_occ::train::clip_global_norm(&net, &mut grads, 5.0);
        net = optim.step(1e-4, net, grads);
        // Touch one parameter so the step has really run.
        let _ = bdc_nn::state_dict::collect(&net).entries.len();
        let t3 = t.elapsed().as_secs_f64();
        if i > 0 {
            tf.push(t1);
            tb.push(t2 - t1);
            to.push(t3 - t2);
            tt.push(t3);
        }
    }
    let total = median(tt);
    println!(
        "| {} | {}×{} | {batch} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.0} |",
        cfg.name,
        h,
        w,
        median(tf),
        median(tb),
        median(to),
        total,
        batch as f64 / total,
        bdc_occ::bench::peak_rss_mib()
    );
    let _ = net.num_params();
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let full = args.iter().any(|a| a == "--full");
    let runs = args.iter().position(|a| a == "--runs").and_then(|i| args.get(i + 1)).and_then(|r| r.parse().ok()).unwrap_or(3);
    let threads = rayon_threads();
    println!("threads: {threads}\n");
    unit_timings(runs);
    println!("\n## One training step (forward + loss, backward, clip + AdamW), seconds");
    println!("| config | input | batch | forward | backward | clip + AdamW | step | samples/s | peak RSS (MiB) |");
    println!("|---|---|---:|---:|---:|---:|---:|---:|---:|");
    step_timings("configs/demo-bdc-t.toml", 2, runs)?;
    if full {
        step_timings("configs/bdc-t.toml", 1, runs.min(2))?;
    }
    Ok(())
}

fn rayon_threads() -> usize {
    std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
}
