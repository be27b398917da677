//! Camera geometry of the LSS view transform (spec §3.2, ARCHITECTURE.md "Conventions"): the
//! frustum of every camera lifted into the key-ego frame and the BEV cell of every frustum
//! point. It depends only on the calibration, so it lives here, with the engine: a deployment
//! computes its pooling plan without the training graph, and the training graph (`bdc-nn`)
//! uses this same code, so both always agree on which point goes where. The small rigid-
//! transform helpers (quaternions as nuScenes stores them, 4×4 row-major matrices) are the
//! project's one copy: the data crate and the synthetic world use them too.

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("view transformer: {0}")]
pub struct GeometryError(pub String);

type Result<T> = std::result::Result<T, GeometryError>;

/// `[start, end, step]` of one axis (`grid_config` entries).
pub type AxisRange = [f64; 3];

#[derive(Debug, Clone, PartialEq)]
pub struct GridConfig {
    pub x: AxisRange,
    pub y: AxisRange,
    pub z: AxisRange,
    pub depth: AxisRange,
}

/// Cells along one axis, `(end − start) / step` rounded: the project's one copy of the
/// formula (the grid, the labels, the synthetic world and RayIoU's grid all count with it).
pub fn cells(a: AxisRange) -> usize {
    ((a[1] - a[0]) / a[2]).round() as usize
}

impl GridConfig {
    /// Cells per axis, `(end − start) / step` (x, y, z).
    pub fn size(&self) -> [usize; 3] {
        [self.x, self.y, self.z].map(cells)
    }

    /// Depth bins `arange(start, end, step)`.
    pub fn depth_bins(&self) -> Vec<f64> {
        let [start, end, step] = self.depth;
        let n = ((end - start) / step).ceil() as usize;
        (0..n).map(|i| start + i as f64 * step).filter(|&d| d < end - 1e-12).collect()
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct LssConfig {
    pub grid: GridConfig,
    /// Network input image size (H, W).
    pub input_size: [usize; 2],
    pub in_channels: usize,
    pub out_channels: usize,
    pub downsample: usize,
    /// Spacing-increasing depth (the 4D-stereo configs' `sid=True`): see [`LssConfig::depth_values`].
    pub sid: bool,
}

impl LssConfig {
    pub fn depth_channels(&self) -> usize {
        self.grid.depth_bins().len()
    }

    /// The depth of each bin: `arange(d0, d1, step)`, or with SID (fixtures-4d README §2,
    /// `create_frustum` with `sid`) `exp(log d0 + i/(D−1)·log((d1 − 1)/d0))`, i = 0..D−1, D the
    /// `arange` count, computed in f32 as the authors' code does (note `d1 − 1`: [1, 45]
    /// gives 44^(i/(D−1)), so the last bin sits at 44 m, not 45).
    pub fn depth_values(&self) -> Vec<f64> {
        let linear = self.grid.depth_bins();
        if !self.sid {
            return linear;
        }
        let n = linear.len();
        let (d0, d1) = (self.grid.depth[0] as f32, self.grid.depth[1] as f32);
        let span = ((d1 - 1.0) / d0).ln();
        (0..n)
            .map(|i| {
                let t = if n > 1 { i as f32 / (n - 1) as f32 } else { 0.0 };
                (d0.ln() + t * span).exp() as f64
            })
            .collect()
    }

    pub fn feature_size(&self) -> [usize; 2] {
        [self.input_size[0] / self.downsample, self.input_size[1] / self.downsample]
    }
}

/// A row-major 4×4 / 3×3 matrix in f64.
pub type Mat4 = [[f64; 4]; 4];
pub type Mat3 = [[f64; 3]; 3];

pub const IDENTITY4: Mat4 = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];

/// The calibration of one batch: per sample and camera.
#[derive(Debug, Clone)]
pub struct CameraGeometry {
    /// camera → ego at that camera's timestamp, `[b][n]`.
    pub sensor2egos: Vec<Vec<Mat4>>,
    /// ego (at each camera's timestamp) → global.
    pub ego2globals: Vec<Vec<Mat4>>,
    pub intrins: Vec<Vec<Mat3>>,
    pub post_rots: Vec<Vec<Mat3>>,
    pub post_trans: Vec<Vec<[f64; 3]>>,
    /// BEV augmentation per sample.
    pub bda: Vec<Mat3>,
}

/// Rotation matrix of a unit quaternion `[w, x, y, z]` (normalised first).
pub fn quat_to_mat(q: [f64; 4]) -> Mat3 {
    let n = (q.iter().map(|v| v * v).sum::<f64>()).sqrt().max(1e-300);
    let [w, x, y, z] = q.map(|v| v / n);
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

/// Quaternion `[w, x, y, z]` of a rotation matrix (Shepperd's method).
pub fn mat_to_quat(m: &Mat3) -> [f64; 4] {
    let tr = m[0][0] + m[1][1] + m[2][2];
    if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        [0.25 * s, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s]
    } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
        let s = (1.0 + m[0][0] - m[1][1] - m[2][2]).sqrt() * 2.0;
        [(m[2][1] - m[1][2]) / s, 0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s]
    } else if m[1][1] > m[2][2] {
        let s = (1.0 + m[1][1] - m[0][0] - m[2][2]).sqrt() * 2.0;
        [(m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s]
    } else {
        let s = (1.0 + m[2][2] - m[0][0] - m[1][1]).sqrt() * 2.0;
        [(m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s]
    }
}

/// `[[R, t], [0, 1]]` from a quaternion and a translation.
pub fn pose(q: [f64; 4], t: [f64; 3]) -> Mat4 {
    let r = quat_to_mat(q);
    [[r[0][0], r[0][1], r[0][2], t[0]], [r[1][0], r[1][1], r[1][2], t[1]], [r[2][0], r[2][1], r[2][2], t[2]], [0.0, 0.0, 0.0, 1.0]]
}

pub fn rot_z(yaw: f64) -> Mat3 {
    let (s, c) = yaw.sin_cos();
    [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
}

/// Applies a rigid 4×4 to a point.
pub fn apply(m: &Mat4, p: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| m[i][0] * p[0] + m[i][1] * p[1] + m[i][2] * p[2] + m[i][3])
}

pub fn mat_mul4(a: &Mat4, b: &Mat4) -> Mat4 {
    let mut r = [[0.0; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            r[i][j] = (0..4).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    r
}

/// Inverse of a rigid transform `[[R, t], [0, 1]]` is `[[Rᵀ, −Rᵀt], [0, 1]]`; ego poses are
/// rigid, but a general inverse keeps us exact for any input the reference would accept.
pub fn invert4(m: &Mat4) -> Option<Mat4> {
    // Gauss-Jordan with partial pivoting.
    let mut a = *m;
    let mut inv = [[0.0; 4]; 4];
    for (i, row) in inv.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for col in 0..4 {
        let pivot = (col..4).max_by(|&x, &y| a[x][col].abs().total_cmp(&a[y][col].abs()))?;
        if a[pivot][col].abs() < 1e-300 {
            return None;
        }
        a.swap(col, pivot);
        inv.swap(col, pivot);
        let p = a[col][col];
        for j in 0..4 {
            a[col][j] /= p;
            inv[col][j] /= p;
        }
        for r in 0..4 {
            if r != col {
                let f = a[r][col];
                for j in 0..4 {
                    a[r][j] -= f * a[col][j];
                    inv[r][j] -= f * inv[col][j];
                }
            }
        }
    }
    Some(inv)
}

pub fn invert3(m: &Mat3) -> Option<Mat3> {
    let mut e = [[0.0; 4]; 4];
    for i in 0..3 {
        for j in 0..3 {
            e[i][j] = m[i][j];
        }
    }
    e[3][3] = 1.0;
    let inv = invert4(&e)?;
    Some([[inv[0][0], inv[0][1], inv[0][2]], [inv[1][0], inv[1][1], inv[1][2]], [inv[2][0], inv[2][1], inv[2][2]]])
}

pub fn mat3_vec(m: &Mat3, v: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2])
}

pub fn mat3_mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    r
}

/// `inv(key_ego2global[b]) · ego2global[b][n] · sensor2ego[b][n]` in f64, rounded to f32 (the
/// reference's `prepare_inputs` returns f32), per sample and camera.
pub fn sensor2keyegos(geo: &CameraGeometry, key_ego2global: &[Mat4]) -> Result<Vec<Vec<Mat4>>> {
    let mut out = Vec::new();
    for (bi, key) in key_ego2global.iter().enumerate() {
        let global2key = invert4(key).ok_or_else(|| GeometryError("ego2global of the key camera is singular".into()))?;
        let row = (0..geo.sensor2egos[bi].len())
            .map(|ni| {
                mat_mul4(&mat_mul4(&global2key, &geo.ego2globals[bi][ni]), &geo.sensor2egos[bi][ni]).map(|r| r.map(|v| v as f32 as f64))
            })
            .collect();
        out.push(row);
    }
    Ok(out)
}

/// The 4D model's `curr2adjsensor`: each camera of the current frame into the same camera of
/// the adjacent one, `inv(E_adj · S_adj) · E_curr · S_curr` in f64, rounded to f32.
pub fn curr2adjsensor(curr: &CameraGeometry, adj: &CameraGeometry) -> Result<Vec<Vec<Mat4>>> {
    let mut out = Vec::new();
    for bi in 0..curr.sensor2egos.len() {
        let mut row = Vec::new();
        for ni in 0..curr.sensor2egos[bi].len() {
            let adj2global = mat_mul4(&adj.ego2globals[bi][ni], &adj.sensor2egos[bi][ni]);
            let global2adj = invert4(&adj2global).ok_or_else(|| GeometryError(format!("adjacent camera {ni} pose is singular")))?;
            let curr2global = mat_mul4(&curr.ego2globals[bi][ni], &curr.sensor2egos[bi][ni]);
            row.push(mat_mul4(&global2adj, &curr2global).map(|r| r.map(|v| v as f32 as f64)));
        }
        out.push(row);
    }
    Ok(out)
}

/// The depth net's camera vector (`get_mlp_input`, 27 values per camera, f32): fx, fy, cx, cy,
/// `post_rot[0][0..2]`, `post_tran[0]`, `post_rot[1][0..2]`, `post_tran[1]`, `bda` 00 01 10
/// 11 22, then `sensor2keyego[0..3][0..4]` row-major. `[b][n]`.
pub fn mlp_input(geo: &CameraGeometry, sensor2keyego: &[Vec<Mat4>]) -> Vec<Vec<[f32; 27]>> {
    (0..geo.intrins.len())
        .map(|bi| {
            let bda = &geo.bda[bi];
            (0..geo.intrins[bi].len())
                .map(|ni| {
                    let (k, pr, pt, s) = (&geo.intrins[bi][ni], &geo.post_rots[bi][ni], &geo.post_trans[bi][ni], &sensor2keyego[bi][ni]);
                    let mut v = [0.0f32; 27];
                    let head = [
                        k[0][0], k[1][1], k[0][2], k[1][2], pr[0][0], pr[0][1], pt[0], pr[1][0], pr[1][1], pt[1], bda[0][0], bda[0][1],
                        bda[1][0], bda[1][1], bda[2][2],
                    ];
                    for (d, x) in v.iter_mut().zip(head.iter().chain(s[..3].iter().flatten())) {
                        *d = *x as f32;
                    }
                    v
                })
                .collect()
        })
        .collect()
}

/// The frustum points in the key-ego frame and the BEV cell each falls in.
#[derive(Debug, Clone)]
pub struct Lifted {
    /// `ego[b][n][d][h][w] = [x, y, z]`, flattened in that order.
    pub ego_coor: Vec<[f64; 3]>,
    /// `sensor2keyego[b][n]`, rounded to f32 as the reference's `prepare_inputs` returns it.
    pub sensor2keyego: Vec<Vec<Mat4>>,
    /// For kept points: index into the flattened depth `(B·N·D·fH·fW)`.
    pub point_index: Vec<i64>,
    /// For kept points: index into the flattened context rows `(B·N·fH·fW)`.
    pub pixel_index: Vec<i64>,
    /// For kept points: flattened BEV cell `(b·Dz + z)·Dy·Dx + y·Dx + x`.
    pub cell_index: Vec<i64>,
}

impl LssConfig {
    /// Lifts the frustum of every camera into the key ego frame (CAM_FRONT_LEFT, index 0, is
    /// the key; spec pitfall 7) and assigns voxels by truncation toward zero (`.long()`).
    pub fn lift(&self, geo: &CameraGeometry) -> Result<Lifted> {
        let keys: Vec<Mat4> = geo.ego2globals.iter().map(|row| row.first().copied().unwrap_or(IDENTITY4)).collect();
        self.lift_with_key(geo, &keys)
    }

    /// [`lift`](Self::lift) into the ego frame `key_ego2global[b]` instead of the first camera's:
    /// the 4D model lifts the previous frame's cameras into the *key* frame's ego (no BEV
    /// warping afterwards; fixtures-4d README §2 step 1).
    pub fn lift_with_key(&self, geo: &CameraGeometry, key_ego2global: &[Mat4]) -> Result<Lifted> {
        let b = geo.sensor2egos.len();
        if key_ego2global.len() != b {
            return Err(GeometryError(format!("{} key poses for {b} samples", key_ego2global.len())));
        }
        let bins = self.depth_values();
        let [fh, fw] = self.feature_size();
        let [ih, iw] = self.input_size;
        let lin = |n: usize, end: f64| -> Vec<f64> {
            if n <= 1 {
                vec![0.0]
            } else {
                (0..n).map(|i| end * i as f64 / (n - 1) as f64).collect()
            }
        };
        let us = lin(fw, (iw - 1) as f64);
        let vs = lin(fh, (ih - 1) as f64);
        let [dx, dy, dz] = self.grid.size();
        let lower = [self.grid.x[0], self.grid.y[0], self.grid.z[0]];
        let step = [self.grid.x[2], self.grid.y[2], self.grid.z[2]];
        let mut out = Lifted {
            ego_coor: Vec::new(),
            sensor2keyego: Vec::new(),
            point_index: Vec::new(),
            pixel_index: Vec::new(),
            cell_index: Vec::new(),
        };
        let bad = |what: &str| GeometryError(format!("{what} is singular"));
        for (bi, key) in key_ego2global.iter().enumerate() {
            let n = geo.sensor2egos[bi].len();
            let global2key = invert4(key).ok_or_else(|| bad("ego2global of the key camera"))?;
            let mut s2k_row = Vec::new();
            for ni in 0..n {
                let s2k = mat_mul4(&mat_mul4(&global2key, &geo.ego2globals[bi][ni]), &geo.sensor2egos[bi][ni]);
                let s2k = s2k.map(|r| r.map(|v| v as f32 as f64));
                s2k_row.push(s2k);
                let rot: Mat3 = [0, 1, 2].map(|i| [s2k[i][0], s2k[i][1], s2k[i][2]]);
                let trans = [s2k[0][3], s2k[1][3], s2k[2][3]];
                let inv_k = invert3(&geo.intrins[bi][ni]).ok_or_else(|| bad("an intrinsic matrix"))?;
                let combine = mat3_mul(&rot, &inv_k);
                let inv_post = invert3(&geo.post_rots[bi][ni]).ok_or_else(|| bad("a post_rot"))?;
                let pt = geo.post_trans[bi][ni];
                for (di, &d) in bins.iter().enumerate() {
                    for (hi, &v) in vs.iter().enumerate() {
                        for (wi, &u) in us.iter().enumerate() {
                            let p = mat3_vec(&inv_post, [u - pt[0], v - pt[1], d - pt[2]]);
                            let p = [p[0] * p[2], p[1] * p[2], p[2]];
                            let p = mat3_vec(&combine, p);
                            let p = [p[0] + trans[0], p[1] + trans[1], p[2] + trans[2]];
                            let p = mat3_vec(&geo.bda[bi], p);
                            out.ego_coor.push(p);
                            let c: [f64; 3] = [0, 1, 2].map(|k| (p[k] - lower[k]) / step[k]);
                            // `.long()` truncates toward zero.
                            let [cx, cy, cz] = c.map(|v| v as i64);
                            if c.iter().any(|v| !v.is_finite()) {
                                continue;
                            }
                            if cx >= 0 && cy >= 0 && cz >= 0 && (cx as usize) < dx && (cy as usize) < dy && (cz as usize) < dz {
                                let pixel = ((bi * n + ni) * fh + hi) * fw + wi;
                                let point = (((bi * n + ni) * bins.len() + di) * fh + hi) * fw + wi;
                                out.point_index.push(point as i64);
                                out.pixel_index.push(pixel as i64);
                                out.cell_index.push((((bi * dz + cz as usize) * dy + cy as usize) * dx + cx as usize) as i64);
                            }
                        }
                    }
                }
            }
            out.sensor2keyego.push(s2k_row);
        }
        Ok(out)
    }
}
