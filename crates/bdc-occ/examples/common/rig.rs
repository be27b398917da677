//! The nuScenes-like six-camera rig and the peak-RSS reading shared by the examples.
use bdc_nn::net::CameraGeometry;

pub fn rig(b: usize, input: [usize; 2]) -> CameraGeometry {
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

pub fn peak_rss_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<f64>().ok())
        .map(|kb| kb / 1024.0)
        .unwrap_or(f64::NAN)
}
