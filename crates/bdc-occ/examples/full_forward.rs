//! Full-size forward of a config (default `configs/bdc-t.toml`) on random images with a
//! nuScenes-like six-camera rig, in eval mode on the `flex` CPU backend: prints the forward time
//! (median of the runs after a warm-up) and the process's peak resident memory.
//!
//! `cargo run --release -p bdc-occ --example full_forward -- [CONFIG] [RUNS]`
use bdc_nn::burn::tensor::{Device, Distribution, Tensor};
use bdc_nn::net::{BevDetOcc, CameraGeometry, NetConfig};
use std::time::Instant;

fn rig(b: usize, input: [usize; 2]) -> CameraGeometry {
    let yaws: [f64; 6] = [55.0, 0.0, -55.0, 110.0, 180.0, -110.0];
    let id4 = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];
    let cam = |yaw: f64| {
        let (s, c) = yaw.to_radians().sin_cos();
        // R = Rz(yaw) · R0, R0 maps camera (x right, y down, z forward) to ego (x fwd, y left, z up).
        let r0 = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]];
        let rz = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
        let mut m = id4;
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = (0..3).map(|k| rz[i][k] * r0[k][j]).sum();
            }
        }
        m[0][3] = 1.0 * c;
        m[1][3] = 1.0 * s;
        m[2][3] = 1.5;
        m
    };
    let scale = input[1] as f64 / 1600.0;
    let k = [[1266.0 * scale, 0.0, 816.0 * scale], [0.0, 1266.0 * scale, 491.0 * scale], [0.0, 0.0, 1.0]];
    let crop_top = 900.0 * scale - input[0] as f64;
    let post_rot = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    CameraGeometry {
        sensor2egos: vec![yaws.iter().map(|&y| cam(y)).collect(); b],
        ego2globals: vec![vec![id4; 6]; b],
        intrins: vec![vec![k; 6]; b],
        post_rots: vec![vec![post_rot; 6]; b],
        post_trans: vec![vec![[0.0, -crop_top, 0.0]; 6]; b],
        bda: vec![[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]; b],
    }
}

fn peak_rss_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<f64>().ok())
        .map(|kb| kb / 1024.0)
        .unwrap_or(f64::NAN)
}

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
    times.sort_by(f64::total_cmp);
    println!("{}: forward median {:.2} s over {} runs; peak RSS {:.0} MiB; threads {}", cfg.name, times[times.len() / 2], times.len(), peak_rss_mib(), std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    Ok(())
}
