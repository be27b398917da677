//! Checks that a training sample's augmented images, matrices, BEV flip and labels agree:
//! (a) lidar points, labelled by the synthetic world, land in label voxels of their class
//! after the BEV augmentation; (b) each augmented image pixel equals the source pixel that
//! post_rot/post_tran map it from. `cargo run --release -p bdc-occ --example geometry_probe -- DATA`
use bdc_data::geometry::{apply, invert3};
use bdc_data::loader::{prepare, PrepareOptions};
use bdc_data::nuscenes::NuScenes;
use bdc_data::pipeline::{AugConfig, MEAN, STD};

fn main() -> anyhow::Result<()> {
    let data = std::path::PathBuf::from(std::env::args().nth(1).expect("DATA"));
    let ns = NuScenes::open(&data, &NuScenes::detect_version(&data)?)?;
    let tokens = ns.split_samples("train", None)?;
    let info = ns.sample_info(&tokens[3])?;
    let (h, w) = (64u32, 176u32);
    let opts = PrepareOptions {
        aug: AugConfig::nuscenes((h, w)),
        train: true,
        label_dims: None,
        with_labels: true,
        depth_range: None,
        boxes: None,
        seed: 1,
    };
    let bytes = std::fs::read(info.lidar.as_ref().unwrap())?;
    let pts: Vec<[f32; 5]> =
        bytes.chunks_exact(20).map(|c| std::array::from_fn(|k| f32::from_le_bytes(c[k * 4..k * 4 + 4].try_into().unwrap()))).collect();
    let (lidar2ego, _) = info.lidar_pose.unwrap();
    for draw in 0..6u64 {
        let s = prepare(&info, &opts, draw)?;
        let l = s.labels.as_ref().unwrap();
        let [dx, dy, dz] = l.dims;
        let (mut hit, mut total) = (0, 0);
        for p in &pts {
            let class = ((p[3] - 10.0) / 12.0).round() as u8;
            let e = apply(&lidar2ego, [p[0] as f64, p[1] as f64, p[2] as f64]);
            let b = &s.bda;
            let q: [f64; 3] = [0, 1, 2].map(|i| b[i][0] * e[0] + b[i][1] * e[1] + b[i][2] * e[2]);
            let (ix, iy, iz) = (((q[0] + 40.0) / 2.0).floor(), ((q[1] + 40.0) / 2.0).floor(), ((q[2] + 1.0) / 0.4).floor());
            if ix < 0.0 || iy < 0.0 || iz < 0.0 || ix >= dx as f64 || iy >= dy as f64 || iz >= dz as f64 || class > 10 {
                continue;
            }
            total += 1;
            if l.semantics[l.index(ix as usize, iy as usize, iz as usize)] == class {
                hit += 1;
            }
        }
        // (b) image vs matrices, camera 1 (front).
        let mut diffs = [0.0f64; 2];
        for n in [1usize] {
            let src = image::open(&info.cameras[n].image)?.to_rgb8();
            let inv = invert3(&s.post_rots[n]).unwrap();
            let t = s.post_trans[n];
            let plane = (h * w) as usize;
            let mut count = 0;
            for v in 0..h as usize {
                for u in 0..w as usize {
                    let a = [u as f64 + 0.5 - t[0], v as f64 + 0.5 - t[1], 0.0];
                    let o = [inv[0][0] * a[0] + inv[0][1] * a[1], inv[1][0] * a[0] + inv[1][1] * a[1]];
                    let (ox, oy) = (o[0].floor() as i64, o[1].floor() as i64);
                    // the mirrored hypothesis: the other column
                    let mirrored = (src.width() as i64 - 1 - ox, oy);
                    for (k, (sx, sy)) in [(ox, oy), mirrored].into_iter().enumerate() {
                        if sx < 0 || sy < 0 || sx >= src.width() as i64 || sy >= src.height() as i64 {
                            continue;
                        }
                        let px = src.get_pixel(sx as u32, sy as u32).0;
                        let i = v * w as usize + u;
                        let got: [f32; 3] = [0, 1, 2].map(|c| s.imgs[(n * 3 + c) * plane + i] * STD[c] + MEAN[c]);
                        // got is BGR order of channel c = RGB 2 − c
                        diffs[k] += (0..3).map(|c| (got[c] - px[2 - c] as f32).abs() as f64).sum::<f64>() / 3.0;
                        if k == 0 {
                            count += 1;
                        }
                    }
                }
            }
            diffs = diffs.map(|d| d / count.max(1) as f64);
        }
        println!(
            "draw {draw}: bda {:?}  lidar points in voxels of their class {:.1} % of {total}  image vs matrices |Δ| {:.1} (mirrored {:.1})",
            [s.bda[0][0], s.bda[1][1]],
            100.0 * hit as f64 / total.max(1) as f64,
            diffs[0],
            diffs[1]
        );
    }
    Ok(())
}
