//! Full-size forward in the engine (default `configs/bdc-t.toml`, random weights) against the
//! training graph's eval forward of the same model, side by side, 6 cameras.
//!
//! `cargo run --release -p bdc-occ --example engine_forward -- [CONFIG] [RUNS] [engine|graph|both]`
use bdc_nn::burn::tensor::{Device, Distribution, Tensor};
use bdc_nn::net::{BevDetOcc, NetConfig};
use std::time::Instant;

use bdc_occ::bench::{peak_rss_mib, rig};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let config = args.get(1).cloned().unwrap_or_else(|| "configs/bdc-t.toml".into());
    let runs: usize = args.get(2).and_then(|r| r.parse().ok()).unwrap_or(2);
    let which = args.get(3).cloned().unwrap_or_else(|| "both".into());
    let cfg = NetConfig::from_file(std::path::Path::new(&config))?;
    let device = Device::flex();
    device.seed(0);
    let net = BevDetOcc::new(&cfg.model, &device)?;
    let [h, w] = cfg.model.img_view_transformer.input_size;
    let geometry = rig(1, [h, w]);
    let x = Tensor::<5>::random([1, 6, 3, h, w], Distribution::Normal(0.0, 1.0), &device);
    let xv = x.clone().into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    if which == "graph" || which == "both" {
        let mut t = Vec::new();
        for i in 0..=runs {
            let s = Instant::now();
            let _ = net.forward(x.clone(), &geometry)?.logits.into_data();
            if i > 0 {
                t.push(s.elapsed().as_secs_f64());
            }
        }
        println!("training graph (eval): {:.2} s, peak RSS {:.0} MiB", median(t), peak_rss_mib());
    }
    if which == "engine" || which == "both" {
        let s = Instant::now();
        let engine = bdc_occ::lower::network(&net)?;
        let plan = bdc_occ::lower::pool_plan(&net, &geometry)?;
        println!("lowered in {:.2} s", s.elapsed().as_secs_f64());
        let xe = bdc_engine::Tensor::from_nchw(6, 3, h, w, &xv);
        for isa in bdc_engine::Isa::available() {
            let mut t = Vec::new();
            for i in 0..=runs {
                let s = Instant::now();
                let _ = engine.forward(isa, &xe, &plan, 1);
                if i > 0 {
                    t.push(s.elapsed().as_secs_f64());
                }
            }
            println!("engine {isa}: {:.3} s, peak RSS {:.0} MiB", median(t), peak_rss_mib());
            let t0 = Instant::now();
            let feats = engine.img_backbone.forward(isa, &xe);
            let t1 = Instant::now();
            let neck = engine.img_neck.forward(isa, &feats);
            let t2 = Instant::now();
            let bev = engine.view_transformer.forward(isa, &neck, &plan, 1);
            let t3 = Instant::now();
            let mut hh = bev.clone();
            let mut stages = Vec::new();
            for st in &engine.bev_backbone {
                for b in st {
                    hh = b.forward(isa, &hh);
                }
                stages.push(hh.clone());
            }
            let t4 = Instant::now();
            let bn = engine.bev_neck.forward(isa, &stages[0], &stages[stages.len() - 1]);
            let t5 = Instant::now();
            let _ = engine.head.forward(isa, &bn);
            let t6 = Instant::now();
            let d = |a: Instant, b: Instant| (b - a).as_secs_f64();
            println!("  parts (s): image backbone {:.3} | image neck {:.3} | view transformer {:.3} | BEV backbone {:.3} | BEV neck {:.3} | head {:.3}", d(t0, t1), d(t1, t2), d(t2, t3), d(t3, t4), d(t4, t5), d(t5, t6));
        }
    }
    Ok(())
}
