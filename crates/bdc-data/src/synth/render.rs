//! Sensors of the synthetic world: six surround cameras rendered by ray casting (per-class
//! colour, procedural texture, Lambert shading, fog), a spinning 32-beam lidar, and the Occ3D
//! labels with `mask_camera` / `mask_lidar` from ray marching through the voxel grid (a voxel is
//! observed when a sensor ray reaches it before, or as, the first occupied voxel; Occ3D §3).
use super::world::{class::*, PosedBox, World};
use crate::geometry::{apply, mat3_vec, rot_z, Mat3, Mat4};
use crate::occ3d::FREE;
use rayon::prelude::*;
use std::collections::HashMap;

/// One camera of the rig: nuScenes-like mounting and intrinsics.
#[derive(Debug, Clone)]
pub struct CameraRig {
    pub channel: &'static str,
    /// camera → ego (OpenCV camera axes: x right, y down, z forward).
    pub sensor2ego: Mat4,
    pub intrinsic: Mat3,
    pub width: u32,
    pub height: u32,
    /// Offset of its shutter after the sample timestamp (µs).
    pub time_offset_us: i64,
}

/// The six cameras in the network's order (spec §3.2) for an image of `width`×`height`
/// (1600×900 for nuScenes; intrinsics scale with the width).
pub fn camera_rig(width: u32, height: u32) -> Vec<CameraRig> {
    let mounts: [(&str, f64, [f64; 3]); 6] = [
        ("CAM_FRONT_LEFT", 55.0, [1.52, 0.49, 1.51]),
        ("CAM_FRONT", 0.0, [1.70, 0.02, 1.51]),
        ("CAM_FRONT_RIGHT", -55.0, [1.52, -0.49, 1.51]),
        ("CAM_BACK_LEFT", 110.0, [1.03, 0.48, 1.56]),
        ("CAM_BACK", 180.0, [0.03, 0.00, 1.57]),
        ("CAM_BACK_RIGHT", -110.0, [1.04, -0.48, 1.56]),
    ];
    let s = width as f64 / 1600.0;
    let r0: Mat3 = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]];
    mounts
        .iter()
        .enumerate()
        .map(|(i, &(channel, yaw, t))| {
            let r = crate::geometry::mat3_mul(&rot_z(yaw.to_radians()), &r0);
            let f = if channel == "CAM_BACK" { 800.0 } else { 1266.0 };
            CameraRig {
                channel,
                sensor2ego: [
                    [r[0][0], r[0][1], r[0][2], t[0]],
                    [r[1][0], r[1][1], r[1][2], t[1]],
                    [r[2][0], r[2][1], r[2][2], t[2]],
                    [0.0, 0.0, 0.0, 1.0],
                ],
                intrinsic: [[f * s, 0.0, 816.0 * s], [0.0, f * s, 491.0 * height as f64 / 900.0], [0.0, 0.0, 1.0]],
                width,
                height,
                time_offset_us: 6_000 * i as i64,
            }
        })
        .collect()
}

/// Ego pose at scene time `t`: driving along +x in the right-hand lane with a gentle weave.
pub fn ego_pose(world: &World, t: f64, speed: f64) -> Mat4 {
    let x = world.x_range.0 + 60.0 + speed * t;
    let yaw = 0.03 * (0.4 * t).sin();
    let y = -1.75 + 0.3 * (0.25 * t).sin();
    let r = rot_z(yaw);
    [[r[0][0], r[0][1], 0.0, x], [r[1][0], r[1][1], 0.0, y], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
}

fn hash3(x: i64, y: i64, z: i64, seed: u64) -> f64 {
    let mut h = seed
        ^ (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (z as u64).wrapping_mul(0x1656_67B1_9E37_79F9);
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Value noise in [0, 1) (trilinear between lattice hashes).
fn noise(p: [f64; 3], seed: u64) -> f64 {
    let f = p.map(f64::floor);
    let (fx, fy, fz) = (p[0] - f[0], p[1] - f[1], p[2] - f[2]);
    let (x, y, z) = (f[0] as i64, f[1] as i64, f[2] as i64);
    let mut acc = 0.0;
    for dx in 0..2 {
        for dy in 0..2 {
            for dz in 0..2 {
                let w =
                    (if dx == 1 { fx } else { 1.0 - fx }) * (if dy == 1 { fy } else { 1.0 - fy }) * (if dz == 1 { fz } else { 1.0 - fz });
                acc += w * hash3(x + dx, y + dy, z + dz, seed);
            }
        }
    }
    acc
}

/// Surface colour of a hit: class colour, texture and markings (not a flat code).
fn surface_color(world: &World, class: u8, base: Option<[f64; 3]>, p: [f64; 3], n: [f64; 3]) -> [f64; 3] {
    let s = world.seed;
    let fine = noise([p[0] * 3.0, p[1] * 3.0, p[2] * 3.0], s);
    let coarse = noise([p[0] * 0.3, p[1] * 0.3, p[2] * 0.3], s ^ 7);
    let tex = 0.75 + 0.3 * fine + 0.2 * coarse;
    let mut c = match class {
        DRIVEABLE_SURFACE => {
            let mark = (p[1].abs() < 0.1 && world.layout.cross_x.iter().all(|c| (p[0] - c).abs() > world.layout.cross_half))
                || ((p[1].abs() - 3.5).abs() < 0.08 && p[0].rem_euclid(6.0) < 3.0);
            if mark {
                [0.85, 0.85, 0.8]
            } else {
                [0.22, 0.22, 0.24]
            }
        }
        OTHER_FLAT => {
            let tile = (p[0].rem_euclid(1.2) < 0.05) || (p[1].rem_euclid(1.2) < 0.05);
            if tile {
                [0.35, 0.3, 0.25]
            } else {
                [0.55, 0.48, 0.38]
            }
        }
        TERRAIN => [0.30 + 0.15 * coarse, 0.45 + 0.1 * fine, 0.18],
        SIDEWALK => {
            let tile = (p[0].rem_euclid(0.6) < 0.03) || (p[1].rem_euclid(0.6) < 0.03);
            if tile {
                [0.45, 0.45, 0.45]
            } else {
                base.unwrap_or([0.62, 0.62, 0.6])
            }
        }
        MANMADE => {
            let b = base.unwrap_or([0.6, 0.6, 0.6]);
            // Windows on vertical faces of buildings.
            let along = if n[0].abs() > 0.5 { p[1] } else { p[0] };
            let window = n[2].abs() < 0.5 && p[2] > 1.0 && along.rem_euclid(3.0) < 1.4 && p[2].rem_euclid(3.2) < 1.6;
            if window {
                [0.15, 0.2, 0.3]
            } else {
                b
            }
        }
        VEGETATION => {
            let b = base.unwrap_or([0.2, 0.45, 0.15]);
            [b[0] * (0.6 + 0.8 * fine), b[1] * (0.6 + 0.8 * fine), b[2] * (0.6 + 0.8 * fine)]
        }
        _ => base.unwrap_or([0.5, 0.5, 0.5]),
    };
    // Vehicles: darker windows in the upper part, wheels near the bottom.
    if matches!(class, CAR | BUS | TRUCK | CONSTRUCTION_VEHICLE) && p[2] > 1.0 && n[2].abs() < 0.5 && class != TRUCK {
        c = [c[0] * 0.35, c[1] * 0.4, c[2] * 0.5];
    }
    if class != DRIVEABLE_SURFACE && class != VEGETATION {
        c = c.map(|v| v * tex);
    }
    c
}

const SUN: [f64; 3] = [0.42, 0.28, 0.86];

fn shade(world: &World, hit: Option<(f64, u8, [f64; 3], Option<usize>)>, o: [f64; 3], d: [f64; 3]) -> [u8; 3] {
    let sky = {
        let e = d[2].clamp(-0.2, 1.0);
        [0.55 + 0.25 * e, 0.68 + 0.2 * e, 0.85 + 0.1 * e]
    };
    let c = match hit {
        None => sky,
        Some((dist, class, n, bi)) => {
            let p = [o[0] + dist * d[0], o[1] + dist * d[1], o[2] + dist * d[2]];
            let base = bi.map(|i| world.boxes[i].color);
            let col = surface_color(world, class, base, p, n);
            let lambert = 0.38 + 0.62 * (n[0] * SUN[0] + n[1] * SUN[1] + n[2] * SUN[2]).max(0.0);
            let fog = 1.0 - (-dist / 140.0).exp();
            [0, 1, 2].map(|k| col[k] * lambert * (1.0 - fog) + sky[k] * fog)
        }
    };
    c.map(|v| (v.clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0).round() as u8)
}

/// A camera's centre and rotation in the world at scene time `t`, and the boxes within 120 m.
fn camera_in_world(world: &World, cam: &CameraRig, ego2global: &Mat4, t: f64) -> ([f64; 3], Mat3, Vec<usize>) {
    let cam2global = crate::geometry::mat_mul4(ego2global, &cam.sensor2ego);
    let origin = apply(&cam2global, [0.0, 0.0, 0.0]);
    let rot: Mat3 = [0, 1, 2].map(|i| [cam2global[i][0], cam2global[i][1], cam2global[i][2]]);
    (origin, rot, world.near(origin[0], origin[1], 120.0, t))
}

/// Renders one camera at scene time `t` (seconds) given the ego pose at that time.
pub fn render_camera(world: &World, cam: &CameraRig, ego2global: &Mat4, t: f64) -> image::RgbImage {
    let (origin, rot, candidates) = camera_in_world(world, cam, ego2global, t);
    let k = cam.intrinsic;
    let (w, h) = (cam.width as usize, cam.height as usize);
    // Each box's pixel rectangle: the hull of its projected corners (a box lies inside the
    // hull of its corners, and so does its image while all corners are in front of the
    // camera). A box partly behind the camera may cover any pixel; one wholly behind it none.
    // Only the boxes whose rectangle holds a pixel are cast against, in their original order,
    // so the nearest hit and its ties are those of casting against every candidate.
    let to_cam = |p: [f64; 3]| {
        let q = [p[0] - origin[0], p[1] - origin[1], p[2] - origin[2]];
        [0, 1, 2].map(|j| rot[0][j] * q[0] + rot[1][j] * q[1] + rot[2][j] * q[2])
    };
    let everywhere = [f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY];
    let culled: Vec<(PosedBox, [f64; 4])> = candidates
        .iter()
        .filter_map(|&i| {
            let b = world.boxes[i].posed(t, i);
            let cs = b.corners().map(to_cam);
            if cs.iter().all(|c| c[2] <= 0.0) {
                return None;
            }
            if cs.iter().any(|c| c[2] <= 1e-3) {
                return Some((b, everywhere));
            }
            let mut r = [f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY];
            for c in &cs {
                let (u, v) = (k[0][0] * c[0] / c[2] + k[0][2], k[1][1] * c[1] / c[2] + k[1][2]);
                r = [r[0].min(u), r[1].max(u), r[2].min(v), r[3].max(v)];
            }
            // One pixel of margin against rounding; pixel (u, v) casts through (u + ½, v + ½).
            let r = [r[0] - 1.0, r[1] + 1.0, r[2] - 1.0, r[3] + 1.0];
            (r[1] >= 0.0 && r[0] <= w as f64 && r[3] >= 0.0 && r[2] <= h as f64).then_some((b, r))
        })
        .collect();
    let mut buf = vec![0u8; w * h * 3];
    buf.par_chunks_mut(w * 3).enumerate().for_each(|(v, row)| {
        let pv = v as f64 + 0.5;
        let in_row: Vec<&(PosedBox, [f64; 4])> = culled.iter().filter(|(_, r)| pv >= r[2] && pv <= r[3]).collect();
        for u in 0..w {
            let pu = u as f64 + 0.5;
            let dc = [(pu - k[0][2]) / k[0][0], (pv - k[1][2]) / k[1][1], 1.0];
            let n = (dc[0] * dc[0] + dc[1] * dc[1] + 1.0).sqrt();
            let d = mat3_vec(&rot, dc.map(|x| x / n));
            let boxes = in_row.iter().filter(|(_, r)| pu >= r[0] && pu <= r[1]).map(|(b, _)| *b);
            let hit = world.raycast_posed(origin, d, boxes, 300.0);
            row[u * 3..u * 3 + 3].copy_from_slice(&shade(world, hit, origin, d));
        }
    });
    image::RgbImage::from_raw(cam.width, cam.height, buf).expect("buffer size")
}

/// The plain reference of `render_camera`: every pixel cast against every box within 120 m
/// (a test checks that the culled renderer gives the same image).
#[doc(hidden)]
pub fn render_camera_reference(world: &World, cam: &CameraRig, ego2global: &Mat4, t: f64) -> image::RgbImage {
    let (origin, rot, candidates) = camera_in_world(world, cam, ego2global, t);
    let k = cam.intrinsic;
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut buf = vec![0u8; w * h * 3];
    for v in 0..h {
        for u in 0..w {
            let dc = [(u as f64 + 0.5 - k[0][2]) / k[0][0], (v as f64 + 0.5 - k[1][2]) / k[1][1], 1.0];
            let n = (dc[0] * dc[0] + dc[1] * dc[1] + 1.0).sqrt();
            let d = mat3_vec(&rot, dc.map(|x| x / n));
            let hit = world.raycast(origin, d, t, &candidates, 300.0);
            buf[(v * w + u) * 3..(v * w + u) * 3 + 3].copy_from_slice(&shade(world, hit, origin, d));
        }
    }
    image::RgbImage::from_raw(cam.width, cam.height, buf).expect("buffer size")
}

/// The Occ3D grid of a preset: x, y, z ranges `[start, end, step]`.
#[derive(Debug, Clone, Copy)]
pub struct Grid {
    pub x: [f64; 3],
    pub y: [f64; 3],
    pub z: [f64; 3],
}

impl Grid {
    pub fn dims(&self) -> [usize; 3] {
        [self.x, self.y, self.z].map(bdc_engine::geometry::cells)
    }
}

/// Voxel classes in the ego frame at scene time `t`. Each voxel takes the most frequent
/// occupied class among sub-samples (every ~0.4 m), so small objects survive a coarse grid.
pub fn voxelize(world: &World, grid: &Grid, ego2global: &Mat4, t: f64) -> Vec<u8> {
    let [dx, dy, dz] = grid.dims();
    let sub_xy = (grid.x[2] / 0.4).ceil().max(1.0) as usize;
    let sub_z = (grid.z[2] / 0.4).ceil().max(1.0) as usize;
    let centre = apply(ego2global, [0.0, 0.0, 0.0]);
    let reach = (grid.x[1].abs().max(grid.x[0].abs())).hypot(grid.y[1].abs().max(grid.y[0].abs()));
    let near = world.near(centre[0], centre[1], reach + 2.0, t);
    let mut out = vec![FREE; dx * dy * dz];
    out.par_chunks_mut(dy * dz).enumerate().for_each(|(ix, plane)| {
        for iy in 0..dy {
            let cx = grid.x[0] + (ix as f64 + 0.5) * grid.x[2];
            let cy = grid.y[0] + (iy as f64 + 0.5) * grid.y[2];
            let g = apply(ego2global, [cx, cy, 0.0]);
            let col: Vec<usize> = near
                .iter()
                .copied()
                .filter(|&i| {
                    let b = &world.boxes[i];
                    let c = b.at(t);
                    (c[0] - g[0]).hypot(c[1] - g[1]) <= b.radius() + grid.x[2].max(grid.y[2])
                })
                .collect();
            for iz in 0..dz {
                let mut counts = [0u16; 18];
                for sx in 0..sub_xy {
                    for sy in 0..sub_xy {
                        for sz in 0..sub_z {
                            let px = grid.x[0] + (ix as f64 + (sx as f64 + 0.5) / sub_xy as f64) * grid.x[2];
                            let py = grid.y[0] + (iy as f64 + (sy as f64 + 0.5) / sub_xy as f64) * grid.y[2];
                            let pz = grid.z[0] + (iz as f64 + (sz as f64 + 0.5) / sub_z as f64) * grid.z[2];
                            counts[world.class_at(apply(ego2global, [px, py, pz]), t, &col) as usize] += 1;
                        }
                    }
                }
                let best = (0..17).max_by_key(|&c| (counts[c], std::cmp::Reverse(c))).filter(|&c| counts[c] > 0);
                plane[iy * dz + iz] = best.map(|c| c as u8).unwrap_or(FREE);
            }
        }
    });
    out
}

/// Marks the voxels a ray from `o` (ego frame) along `d` reaches up to and including the first
/// occupied one (3-D DDA, Amanatides & Woo).
pub fn march(grid: &Grid, semantics: &[u8], o: [f64; 3], d: [f64; 3], max_dist: f64, visible: &mut [u8]) {
    let dims = grid.dims();
    let lo = [grid.x[0], grid.y[0], grid.z[0]];
    let step = [grid.x[2], grid.y[2], grid.z[2]];
    let mut cell = [0i64; 3];
    for k in 0..3 {
        cell[k] = ((o[k] - lo[k]) / step[k]).floor() as i64;
        if cell[k] < 0 || cell[k] >= dims[k] as i64 {
            return; // sensors sit inside the grid
        }
    }
    let mut t_max = [f64::INFINITY; 3];
    let mut t_delta = [f64::INFINITY; 3];
    let mut dir = [0i64; 3];
    for k in 0..3 {
        if d[k] > 1e-12 {
            dir[k] = 1;
            t_max[k] = ((lo[k] + (cell[k] + 1) as f64 * step[k]) - o[k]) / d[k];
            t_delta[k] = step[k] / d[k];
        } else if d[k] < -1e-12 {
            dir[k] = -1;
            t_max[k] = ((lo[k] + cell[k] as f64 * step[k]) - o[k]) / d[k];
            t_delta[k] = -step[k] / d[k];
        }
    }
    loop {
        let idx = ((cell[0] as usize * dims[1]) + cell[1] as usize) * dims[2] + cell[2] as usize;
        visible[idx] = 1;
        if semantics[idx] != FREE {
            return;
        }
        let k = if t_max[0] < t_max[1] {
            if t_max[0] < t_max[2] {
                0
            } else {
                2
            }
        } else if t_max[1] < t_max[2] {
            1
        } else {
            2
        };
        if t_max[k] > max_dist {
            return;
        }
        cell[k] += dir[k];
        if cell[k] < 0 || cell[k] >= dims[k] as i64 {
            return;
        }
        t_max[k] += t_delta[k];
    }
}

/// `mask_camera`: rays through every `stride`-th pixel of every camera.
pub fn camera_mask(grid: &Grid, semantics: &[u8], cams: &[CameraRig], stride: usize) -> Vec<u8> {
    let mut visible = vec![0u8; semantics.len()];
    for cam in cams {
        let o = apply(&cam.sensor2ego, [0.0, 0.0, 0.0]);
        let rot: Mat3 = [0, 1, 2].map(|i| [cam.sensor2ego[i][0], cam.sensor2ego[i][1], cam.sensor2ego[i][2]]);
        let k = cam.intrinsic;
        for v in (0..cam.height as usize).step_by(stride) {
            for u in (0..cam.width as usize).step_by(stride) {
                let dc = [(u as f64 + 0.5 - k[0][2]) / k[0][0], (v as f64 + 0.5 - k[1][2]) / k[1][1], 1.0];
                let n = (dc[0] * dc[0] + dc[1] * dc[1] + 1.0).sqrt();
                march(grid, semantics, o, mat3_vec(&rot, dc.map(|x| x / n)), 120.0, &mut visible);
            }
        }
    }
    visible
}

/// The spinning lidar: origin in the ego frame, beam elevations, azimuth steps.
#[derive(Debug, Clone)]
pub struct Lidar {
    pub origin: [f64; 3],
    pub beams: usize,
    pub azimuths: usize,
}

impl Lidar {
    pub fn elevation(&self, ring: usize) -> f64 {
        // nuScenes HDL-32E: −30.67° … +10.67°.
        (-30.67 + ring as f64 * (41.34 / (self.beams - 1).max(1) as f64)).to_radians()
    }

    pub fn direction(&self, ring: usize, a: usize) -> [f64; 3] {
        let (el, az) = (self.elevation(ring), a as f64 / self.azimuths as f64 * std::f64::consts::TAU);
        [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()]
    }

    /// Points (x, y, z, intensity, ring) in the lidar frame (axes = ego axes), by casting the
    /// world, and the `mask_lidar` of the voxel grid along the same beams.
    /// Also returns, per box of `world.boxes` that any ray hit, its number of points (the
    /// annotations' `num_lidar_pts`).
    pub fn sweep(
        &self,
        world: &World,
        grid: &Grid,
        semantics: &[u8],
        ego2global: &Mat4,
        t: f64,
    ) -> (Vec<[f32; 5]>, Vec<u8>, HashMap<usize, i64>) {
        let og = apply(ego2global, self.origin);
        let rot: Mat3 = [0, 1, 2].map(|i| [ego2global[i][0], ego2global[i][1], ego2global[i][2]]);
        let posed: Vec<PosedBox> = world.near(og[0], og[1], 80.0, t).into_iter().map(|i| world.boxes[i].posed(t, i)).collect();
        let mut points = Vec::new();
        let mut visible = vec![0u8; semantics.len()];
        let mut hits = HashMap::new();
        for ring in 0..self.beams {
            for a in 0..self.azimuths {
                let d = self.direction(ring, a);
                if let Some((dist, class, _, hit)) = world.raycast_posed(og, mat3_vec(&rot, d), posed.iter().copied(), 70.0) {
                    if let Some(i) = hit {
                        *hits.entry(i).or_insert(0) += 1;
                    }
                    let intensity = 10.0 + 12.0 * class as f64;
                    points.push([(d[0] * dist) as f32, (d[1] * dist) as f32, (d[2] * dist) as f32, intensity as f32, ring as f32]);
                }
                march(grid, semantics, self.origin, d, 70.0, &mut visible);
            }
        }
        (points, visible, hits)
    }
}
