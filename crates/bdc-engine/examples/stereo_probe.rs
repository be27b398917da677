//! The 4D cost volume at full size (6 cameras, 88 SID bins, 64 × 176 stereo map, 256
//! channels): the sampling plan's build and the cost volume itself, on the current threads.
//! `cargo run --release -p bdc-engine --example stereo_probe`
use bdc_engine::stereo::{cost_volume_nhwc, frustum, StereoCalibration, StereoPlan};
use std::time::Instant;

fn main() {
    let (cams, d, h, w, c) = (6usize, 88usize, 64usize, 176usize, 256usize);
    let depths: Vec<f64> = (0..d).map(|i| (44f64).powf(i as f64 / (d - 1) as f64)).collect();
    let k = [[311.0, 0.0, 352.0], [0.0, 311.0, 128.0], [0.0, 0.0, 1.0]];
    // The adjacent camera 4 m behind along its optical axis.
    let k2s = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 4.0], [0.0, 0.0, 0.0, 1.0]];
    let eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let calib_k2s = vec![vec![k2s; cams]];
    let (ks, prs, pts) = (vec![vec![k; cams]], vec![vec![eye; cams]], vec![vec![[0.0, 0.0, 0.0]; cams]]);
    let calib = StereoCalibration { k2s: &calib_k2s, intrins: &ks, post_rots: &prs, post_trans: &pts };
    let t = Instant::now();
    let plan = StereoPlan::new(&calib, &frustum(&depths, [4 * h, 4 * w], h, w), d, h, w).unwrap();
    println!("plan: {:.0} ms", t.elapsed().as_secs_f64() * 1e3);
    let n = cams * h * w * c;
    let prev: Vec<f32> = (0..n).map(|i| ((i * 7919) % 1000) as f32 * 1e-3).collect();
    let curr: Vec<f32> = (0..n).map(|i| ((i * 104729) % 1000) as f32 * 1e-3).collect();
    for _ in 0..2 {
        let t = Instant::now();
        let cv = cost_volume_nhwc(&plan, &prev, &curr, c, 5.0).unwrap();
        println!("cost volume: {:.0} ms ({} values)", t.elapsed().as_secs_f64() * 1e3, cv.len());
    }
}
