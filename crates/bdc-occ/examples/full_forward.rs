//! Full-size forward of a config (default `configs/bdc-t.toml`) on random images with a
//! nuScenes-like six-camera rig, in eval mode on the `flex` CPU backend: prints the forward time
//! (median of the runs after a warm-up) and the process's peak resident memory.
//!
//! `cargo run --release -p bdc-occ --example full_forward -- [CONFIG] [RUNS]`
use bdc_nn::burn::tensor::{Device, Distribution, Tensor};
use bdc_nn::net::{BevDetOcc, NetConfig};
use std::time::Instant;

use bdc_occ::bench::{peak_rss_mib, rig};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let config = args.get(1).cloned().unwrap_or_else(|| "configs/bdc-t.toml".into());
    let runs: usize = args.get(2).and_then(|r| r.parse().ok()).unwrap_or(3);
    let cfg = NetConfig::from_file(std::path::Path::new(&config))?;
    let device = Device::flex();
    let t0 = Instant::now();
    let net = BevDetOcc::new(&cfg.model, &device)?;
    println!("{}: built in {:.1} s (rss {:.0} MiB)", cfg.name, t0.elapsed().as_secs_f64(), peak_rss_mib());
    let [h, w] = cfg.model.img_view_transformer.input_size;
    let geometry = rig(1, [h, w]);
    let mut times = Vec::new();
    for i in 0..=runs {
        let x = Tensor::<5>::random([1, 6, 3, h, w], Distribution::Normal(0.0, 1.0), &device);
        let t = Instant::now();
        let out = net.forward(x, &geometry)?;
        let logits = out.logits.into_data();
        let dt = t.elapsed().as_secs_f64();
        println!("run {i}: {:.2} s ({} logits, {} frustum points kept)", dt, logits.num_elements(), out.lifted.point_index.len());
        if i > 0 {
            times.push(dt);
        }
    }
    // Per part (each part's output forced before the next starts; flex runs eagerly).
    let x = Tensor::<5>::random([1, 6, 3, h, w], Distribution::Normal(0.0, 1.0), &device);
    let sync = |t: &Tensor<4>| {
        let _ = t.clone().slice([0..1, 0..1, 0..1, 0..1]).into_data();
    };
    let t = Instant::now();
    let lifted = net.lss.lift(&geometry)?;
    let t_lift = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let feats = net.img_backbone.forward(x.reshape([6, 3, h, w]));
    sync(&feats[feats.len() - 1]);
    let t_backbone = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let neck = net.img_neck.forward(feats);
    sync(&neck);
    let t_neck = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let lss = net.img_view_transformer.forward(neck, &lifted, 1);
    sync(&lss.bev);
    let t_lss = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let bb = net.img_bev_encoder_backbone.forward(lss.bev);
    sync(&bb[bb.len() - 1]);
    let t_bb = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let bn = net.img_bev_encoder_neck.forward(bb[0].clone(), bb[bb.len() - 1].clone());
    sync(&bn);
    let t_bn = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let head = net.occ_head.forward(bn);
    let _ = head.logits.into_data();
    let t_head = t.elapsed().as_secs_f64();
    println!(
        "parts (s): lift {t_lift:.2} | image backbone {t_backbone:.2} | image neck {t_neck:.2} | view transformer {t_lss:.2} | BEV backbone {t_bb:.2} | BEV neck {t_bn:.2} | head {t_head:.2}"
    );
    times.sort_by(f64::total_cmp);
    println!(
        "{}: forward median {:.2} s over {} runs; peak RSS {:.0} MiB; threads {}",
        cfg.name,
        times[times.len() / 2],
        times.len(),
        peak_rss_mib(),
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
    );
    Ok(())
}
