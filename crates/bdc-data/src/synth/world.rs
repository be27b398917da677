//! The procedural street world: a main road with cross streets, kerbed sidewalks, plazas
//! (other_flat), grass (terrain), buildings and walls (manmade), trees and hedges (vegetation),
//! and every object class of Occ3D, parked or moving. Everything above the ground is an
//! oriented box; the ground is the plane z = 0 whose class depends on (x, y).
use crate::occ3d::FREE;

/// Occ3D class ids (spec §4).
pub mod class {
    pub const OTHERS: u8 = 0;
    pub const BARRIER: u8 = 1;
    pub const BICYCLE: u8 = 2;
    pub const BUS: u8 = 3;
    pub const CAR: u8 = 4;
    pub const CONSTRUCTION_VEHICLE: u8 = 5;
    pub const MOTORCYCLE: u8 = 6;
    pub const PEDESTRIAN: u8 = 7;
    pub const TRAFFIC_CONE: u8 = 8;
    pub const TRAILER: u8 = 9;
    pub const TRUCK: u8 = 10;
    pub const DRIVEABLE_SURFACE: u8 = 11;
    pub const OTHER_FLAT: u8 = 12;
    pub const SIDEWALK: u8 = 13;
    pub const TERRAIN: u8 = 14;
    pub const MANMADE: u8 = 15;
    pub const VEGETATION: u8 = 16;
}
use class::*;

/// A small deterministic generator (SplitMix64), so a seed fixes the whole world; the
/// project's one generator (the loader's augmentation, the epoch order and the benchmarks' random
/// inputs draw from it too; the tests have their own in `test-support/rng.rs`).
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed ^ 0x9E37_79B9_7F4A_7C15)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn f(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    pub fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.f()
    }
    pub fn chance(&mut self, p: f64) -> bool {
        self.f() < p
    }
    pub fn pick<T: Copy>(&mut self, items: &[T]) -> T {
        items[(self.next_u64() % items.len() as u64) as usize]
    }
    /// Uniform in [−1, 1), as f32 (random weights and inputs of the benchmarks).
    pub fn uniform_f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
    }
    /// `n` values of [`Rng::uniform_f32`].
    pub fn vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.uniform_f32()).collect()
    }
}

/// An oriented box: centre of its base footprint at `center` (z = bottom), size (l, w, h),
/// heading `yaw`, moving at `velocity` (m/s in the plane).
#[derive(Debug, Clone)]
pub struct Box3 {
    pub center: [f64; 3],
    pub size: [f64; 3],
    pub yaw: f64,
    pub class: u8,
    pub velocity: [f64; 2],
    /// Base colour (linear RGB 0..1), varied per object.
    pub color: [f64; 3],
}

impl Box3 {
    /// The box at time `t` (seconds from the scene start).
    pub fn at(&self, t: f64) -> [f64; 3] {
        [self.center[0] + self.velocity[0] * t, self.center[1] + self.velocity[1] * t, self.center[2]]
    }

    /// Point in box coordinates (x along the heading, origin at the base centre).
    fn local(&self, p: [f64; 3], t: f64) -> [f64; 3] {
        let c = self.at(t);
        let (s, co) = self.yaw.sin_cos();
        let (dx, dy) = (p[0] - c[0], p[1] - c[1]);
        [co * dx + s * dy, -s * dx + co * dy, p[2] - c[2]]
    }

    pub fn contains(&self, p: [f64; 3], t: f64) -> bool {
        let l = self.local(p, t);
        l[0].abs() <= self.size[0] / 2.0 && l[1].abs() <= self.size[1] / 2.0 && l[2] >= 0.0 && l[2] <= self.size[2]
    }

    /// The box at time `t` with its heading's sine and cosine computed once: a camera casts
    /// 90 000 rays against the same boxes, and each used to recompute them (same arithmetic,
    /// so the same images).
    pub fn posed(&self, t: f64, index: usize) -> PosedBox {
        let (sin, cos) = self.yaw.sin_cos();
        PosedBox { centre: self.at(t), sin, cos, size: self.size, index }
    }

    /// Bounding radius in the plane (for culling).
    pub fn radius(&self) -> f64 {
        0.5 * (self.size[0].hypot(self.size[1]))
    }
}

/// A box frozen at one instant (`Box3::posed`); `index` is its place in `World::boxes`.
#[derive(Debug, Clone, Copy)]
pub struct PosedBox {
    pub centre: [f64; 3],
    pub sin: f64,
    pub cos: f64,
    pub size: [f64; 3],
    pub index: usize,
}

impl PosedBox {
    /// The 8 corners in world coordinates.
    pub fn corners(&self) -> [[f64; 3]; 8] {
        let (hx, hy) = (self.size[0] / 2.0, self.size[1] / 2.0);
        std::array::from_fn(|i| {
            let lx = if i & 1 == 0 { -hx } else { hx };
            let ly = if i & 2 == 0 { -hy } else { hy };
            let lz = if i & 4 == 0 { 0.0 } else { self.size[2] };
            [self.centre[0] + self.cos * lx - self.sin * ly, self.centre[1] + self.sin * lx + self.cos * ly, self.centre[2] + lz]
        })
    }

    /// Slab test in box coordinates: the entry distance and the world normal of the entry face.
    pub fn intersect(&self, o: [f64; 3], d: [f64; 3]) -> Option<(f64, [f64; 3])> {
        let (s, c) = (self.sin, self.cos);
        let (dx, dy) = (o[0] - self.centre[0], o[1] - self.centre[1]);
        let lo = [c * dx + s * dy, -s * dx + c * dy, o[2] - self.centre[2]];
        let ld = [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]];
        let half = [self.size[0] / 2.0, self.size[1] / 2.0];
        let bounds = [(-half[0], half[0]), (-half[1], half[1]), (0.0, self.size[2])];
        let (mut tmin, mut tmax, mut axis, mut sign) = (0.0f64, f64::INFINITY, 3usize, 0.0);
        for k in 0..3 {
            if ld[k].abs() < 1e-12 {
                if lo[k] < bounds[k].0 || lo[k] > bounds[k].1 {
                    return None;
                }
                continue;
            }
            let (mut t0, mut t1) = ((bounds[k].0 - lo[k]) / ld[k], (bounds[k].1 - lo[k]) / ld[k]);
            let mut sg = -1.0;
            if t0 > t1 {
                std::mem::swap(&mut t0, &mut t1);
                sg = 1.0;
            }
            if t0 > tmin {
                tmin = t0;
                axis = k;
                sign = sg;
            }
            tmax = tmax.min(t1);
            if tmin > tmax {
                return None;
            }
        }
        if axis == 3 {
            return None; // origin inside the box
        }
        let mut ln = [0.0; 3];
        ln[axis] = sign;
        let n = [c * ln[0] - s * ln[1], s * ln[0] + c * ln[1], ln[2]];
        Some((tmin, n))
    }
}

/// Layout parameters of the street grid.
#[derive(Debug, Clone)]
pub struct Layout {
    /// Half width of the main road (4 lanes of 3.5 m).
    pub road_half: f64,
    pub sidewalk: f64,
    /// x positions of cross streets and their half width.
    pub cross_x: Vec<f64>,
    pub cross_half: f64,
}

impl Layout {
    fn on_road(&self, x: f64, y: f64) -> bool {
        y.abs() <= self.road_half || self.cross_x.iter().any(|c| (x - c).abs() <= self.cross_half)
    }
}

/// A whole scene's world.
#[derive(Debug, Clone)]
pub struct World {
    pub layout: Layout,
    pub boxes: Vec<Box3>,
    /// Seeds the texture noise.
    pub seed: u64,
    /// Extent along x that the ego drives through.
    pub x_range: (f64, f64),
}

fn color_jitter(rng: &mut Rng, base: [f64; 3], amount: f64) -> [f64; 3] {
    base.map(|c| (c * (1.0 + rng.range(-amount, amount))).clamp(0.02, 1.0))
}

impl World {
    /// A street `length` metres long around x = 0 (the ego drives along +x at y = −1.75).
    pub fn generate(seed: u64, length: f64) -> Self {
        let mut rng = Rng::new(seed);
        let (x0, x1) = (-60.0, length + 60.0);
        let mut cross_x = Vec::new();
        let mut x = x0 + rng.range(20.0, 50.0);
        while x < x1 {
            cross_x.push(x);
            x += rng.range(70.0, 110.0);
        }
        let layout = Layout { road_half: 7.0, sidewalk: 3.0, cross_x, cross_half: 5.0 };
        let mut boxes = Vec::new();
        let sw_in = layout.road_half;
        let sw_out = layout.road_half + layout.sidewalk;
        // Sidewalk slabs (0.15 m kerb) along both sides, interrupted at the crossings.
        let mut cuts: Vec<(f64, f64)> = layout.cross_x.iter().map(|c| (c - layout.cross_half, c + layout.cross_half)).collect();
        cuts.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut start = x0;
        let mut segments = Vec::new();
        for (a, b) in cuts.iter().chain(std::iter::once(&(x1, x1))) {
            if *a > start {
                segments.push((start, *a));
            }
            start = *b;
        }
        for &(a, b) in &segments {
            for side in [-1.0, 1.0] {
                boxes.push(Box3 {
                    center: [(a + b) / 2.0, side * (sw_in + sw_out) / 2.0, 0.0],
                    size: [b - a, sw_out - sw_in, 0.15],
                    yaw: 0.0,
                    class: SIDEWALK,
                    velocity: [0.0; 2],
                    color: [0.62, 0.62, 0.60],
                });
            }
        }
        // Along each segment and side: buildings or walls set back, trees and hedges, poles.
        for &(a, b) in &segments {
            for side in [-1.0f64, 1.0] {
                let mut x = a + 2.0;
                while x < b - 4.0 {
                    let kind = rng.f();
                    if kind < 0.55 {
                        let l = rng.range(8.0, 22.0).min(b - x - 1.0);
                        if l < 4.0 {
                            break;
                        }
                        let set_back = rng.range(4.0, 12.0);
                        let depth = rng.range(8.0, 16.0);
                        let h = rng.range(4.0, 18.0);
                        let base = rng.pick(&[[0.70, 0.55, 0.45], [0.80, 0.78, 0.72], [0.45, 0.47, 0.52], [0.60, 0.35, 0.30]]);
                        boxes.push(Box3 {
                            center: [x + l / 2.0, side * (sw_out + set_back + depth / 2.0), 0.0],
                            size: [l, depth, h],
                            yaw: 0.0,
                            class: MANMADE,
                            velocity: [0.0; 2],
                            color: color_jitter(&mut rng, base, 0.15),
                        });
                        x += l + rng.range(1.0, 5.0);
                    } else if kind < 0.7 {
                        let l = rng.range(6.0, 15.0).min(b - x - 1.0);
                        boxes.push(Box3 {
                            center: [x + l / 2.0, side * (sw_out + rng.range(1.0, 3.0)), 0.0],
                            size: [l, 0.4, rng.range(1.2, 2.5)],
                            yaw: 0.0,
                            class: MANMADE,
                            velocity: [0.0; 2],
                            color: color_jitter(&mut rng, [0.55, 0.52, 0.48], 0.2),
                        });
                        x += l + 1.0;
                    } else {
                        // A tree: trunk and canopy are both vegetation in Occ3D.
                        let ty = side * (sw_out + rng.range(1.5, 6.0));
                        let h = rng.range(4.0, 8.0);
                        let r = rng.range(1.5, 3.0);
                        boxes.push(Box3 {
                            center: [x + 1.0, ty, 0.0],
                            size: [0.4, 0.4, h * 0.5],
                            yaw: 0.0,
                            class: VEGETATION,
                            velocity: [0.0; 2],
                            color: [0.35, 0.25, 0.15],
                        });
                        boxes.push(Box3 {
                            center: [x + 1.0, ty, h * 0.45],
                            size: [2.0 * r, 2.0 * r, h * 0.55],
                            yaw: rng.range(0.0, 1.5),
                            class: VEGETATION,
                            velocity: [0.0; 2],
                            color: color_jitter(&mut rng, [0.18, 0.45, 0.15], 0.25),
                        });
                        if rng.chance(0.4) {
                            boxes.push(Box3 {
                                center: [x + 4.0, side * (sw_out + 0.6), 0.0],
                                size: [rng.range(2.0, 5.0), 0.8, rng.range(0.6, 1.2)],
                                yaw: 0.0,
                                class: VEGETATION,
                                velocity: [0.0; 2],
                                color: color_jitter(&mut rng, [0.15, 0.38, 0.12], 0.2),
                            });
                        }
                        x += rng.range(5.0, 9.0);
                    }
                }
                // Pedestrians walking on the sidewalk, bicycles parked on it, others (bins, benches).
                let mut x = a + rng.range(0.0, 8.0);
                while x < b {
                    let y = side * rng.range(sw_in + 0.5, sw_out - 0.5);
                    let r = rng.f();
                    let (class, size, color, speed) = if r < 0.5 {
                        (PEDESTRIAN, [0.6, 0.6, rng.range(1.55, 1.9)], color_jitter(&mut rng, [0.3, 0.25, 0.5], 0.5), rng.range(-1.5, 1.5))
                    } else if r < 0.7 {
                        (BICYCLE, [1.7, 0.5, 1.1], color_jitter(&mut rng, [0.2, 0.6, 0.8], 0.5), 0.0)
                    } else {
                        (
                            OTHERS,
                            [rng.range(0.8, 1.6), rng.range(0.5, 0.9), rng.range(0.8, 1.3)],
                            color_jitter(&mut rng, [0.3, 0.35, 0.3], 0.4),
                            0.0,
                        )
                    };
                    boxes.push(Box3 {
                        center: [x, y, 0.15],
                        size,
                        yaw: if speed < 0.0 { std::f64::consts::PI } else { 0.0 },
                        class,
                        velocity: [speed, 0.0],
                        color,
                    });
                    x += rng.range(4.0, 14.0);
                }
            }
        }
        // Vehicles: parked along the kerb in the outer lanes, moving in the inner lanes.
        let vehicle = |rng: &mut Rng| -> (u8, [f64; 3], [f64; 3]) {
            let r = rng.f();
            if r < 0.55 {
                (
                    CAR,
                    [rng.range(4.2, 4.9), rng.range(1.8, 2.0), rng.range(1.45, 1.75)],
                    rng.pick(&[[0.7, 0.1, 0.1], [0.1, 0.2, 0.6], [0.85, 0.85, 0.85], [0.1, 0.1, 0.1], [0.5, 0.5, 0.55], [0.2, 0.5, 0.2]]),
                )
            } else if r < 0.68 {
                (TRUCK, [rng.range(6.5, 9.0), 2.5, rng.range(2.8, 3.5)], [0.9, 0.9, 0.85])
            } else if r < 0.76 {
                (BUS, [rng.range(11.0, 12.5), 2.6, 3.2], [0.95, 0.75, 0.1])
            } else if r < 0.84 {
                (MOTORCYCLE, [2.1, 0.8, 1.4], [0.2, 0.2, 0.25])
            } else if r < 0.92 {
                (TRAILER, [rng.range(7.0, 10.0), 2.5, 3.0], [0.6, 0.6, 0.65])
            } else {
                (BICYCLE, [1.8, 0.6, 1.2], [0.8, 0.3, 0.2])
            }
        };
        for (lane_y, dir, moving) in [(-5.25, 1.0, false), (-1.75, 1.0, true), (1.75, -1.0, true), (5.25, -1.0, false)] {
            let mut x = x0 + rng.range(0.0, 15.0);
            while x < x1 {
                let (class, size, color) = vehicle(&mut rng);
                let on_ego_lane = lane_y == -1.75;
                // Keep the ego's own lane clear near its path; other lanes are busy.
                if on_ego_lane && !rng.chance(0.25) {
                    x += rng.range(20.0, 40.0);
                    continue;
                }
                let speed = if moving { rng.range(3.0, 10.0) * dir } else { 0.0 };
                let in_crossing = layout.cross_x.iter().any(|c| (x - c).abs() < layout.cross_half + size[0]);
                if !in_crossing || moving {
                    boxes.push(Box3 {
                        center: [x, lane_y + rng.range(-0.3, 0.3), 0.0],
                        size,
                        yaw: if dir < 0.0 { std::f64::consts::PI } else { 0.0 } + rng.range(-0.05, 0.05),
                        class,
                        velocity: [speed, 0.0],
                        color: color_jitter(&mut rng, color, 0.15),
                    });
                }
                x += size[0] + rng.range(if moving { 15.0 } else { 2.0 }, if moving { 45.0 } else { 12.0 });
            }
        }
        // A construction site on a plaza beside each cross street: a construction vehicle,
        // cones and barriers around it.
        for &c in &layout.cross_x {
            let side = if rng.chance(0.5) { 1.0 } else { -1.0 };
            let cy = side * (sw_out + 9.0);
            let cx = c + side * 14.0;
            boxes.push(Box3 {
                center: [cx, cy, 0.0],
                size: [6.5, 2.8, 3.2],
                yaw: rng.range(0.0, 3.1),
                class: CONSTRUCTION_VEHICLE,
                velocity: [0.0; 2],
                color: [0.95, 0.6, 0.05],
            });
            for k in 0..8 {
                let a = k as f64 / 8.0 * std::f64::consts::TAU;
                let (bx, by) = (cx + 6.0 * a.cos(), cy + 5.0 * a.sin());
                if k % 2 == 0 {
                    boxes.push(Box3 {
                        center: [bx, by, 0.0],
                        size: [0.4, 0.4, 0.75],
                        yaw: 0.0,
                        class: TRAFFIC_CONE,
                        velocity: [0.0; 2],
                        color: [1.0, 0.35, 0.05],
                    });
                } else {
                    boxes.push(Box3 {
                        center: [bx, by, 0.0],
                        size: [2.0, 0.5, 1.0],
                        yaw: a + 1.57,
                        class: BARRIER,
                        velocity: [0.0; 2],
                        color: [0.85, 0.85, 0.8],
                    });
                }
            }
            // Cones and a barrier at the kerb of the crossing.
            boxes.push(Box3 {
                center: [c + layout.cross_half + 1.0, -side * (layout.road_half - 0.6), 0.0],
                size: [0.4, 0.4, 0.7],
                yaw: 0.0,
                class: TRAFFIC_CONE,
                velocity: [0.0; 2],
                color: [1.0, 0.4, 0.1],
            });
            boxes.push(Box3 {
                center: [c - layout.cross_half - 2.0, side * (layout.road_half - 0.5), 0.0],
                size: [2.5, 0.5, 1.0],
                yaw: 0.0,
                class: BARRIER,
                velocity: [0.0; 2],
                color: [0.9, 0.2, 0.2],
            });
        }
        World { layout, boxes, seed, x_range: (x0, x1) }
    }

    /// The class of the ground at (x, y): road, plaza (other_flat) around the crossings, grass.
    pub fn ground_class(&self, x: f64, y: f64) -> u8 {
        let l = &self.layout;
        if l.on_road(x, y) {
            return DRIVEABLE_SURFACE;
        }
        if l.cross_x.iter().any(|c| (x - c).abs() < 26.0) && y.abs() > l.road_half + l.sidewalk {
            return OTHER_FLAT;
        }
        TERRAIN
    }

    /// The class occupying point `p` at time `t` (ground solid below z = 0.05), FREE if none.
    pub fn class_at(&self, p: [f64; 3], t: f64, candidates: &[usize]) -> u8 {
        for &i in candidates {
            if self.boxes[i].contains(p, t) {
                return self.boxes[i].class;
            }
        }
        if p[2] < 0.05 {
            return self.ground_class(p[0], p[1]);
        }
        FREE
    }

    /// Boxes whose footprint comes within `radius` of (x, y) at time `t`.
    pub fn near(&self, x: f64, y: f64, radius: f64, t: f64) -> Vec<usize> {
        (0..self.boxes.len())
            .filter(|&i| {
                let b = &self.boxes[i];
                let c = b.at(t);
                (c[0] - x).hypot(c[1] - y) <= radius + b.radius()
            })
            .collect()
    }

    /// Nearest hit of a ray: (distance, class, normal, box index or None for the ground).
    pub fn raycast(&self, o: [f64; 3], d: [f64; 3], t: f64, candidates: &[usize], max: f64) -> Option<(f64, u8, [f64; 3], Option<usize>)> {
        self.raycast_posed(o, d, candidates.iter().map(|&i| self.boxes[i].posed(t, i)), max)
    }

    /// `raycast` against boxes already posed at the ray's instant.
    pub fn raycast_posed(
        &self,
        o: [f64; 3],
        d: [f64; 3],
        boxes: impl Iterator<Item = PosedBox>,
        max: f64,
    ) -> Option<(f64, u8, [f64; 3], Option<usize>)> {
        let mut best: Option<(f64, u8, [f64; 3], Option<usize>)> = None;
        if d[2] < -1e-9 {
            let s = -o[2] / d[2];
            if s > 0.0 && s < max {
                let (x, y) = (o[0] + s * d[0], o[1] + s * d[1]);
                best = Some((s, self.ground_class(x, y), [0.0, 0.0, 1.0], None));
            }
        }
        for b in boxes {
            if let Some((s, n)) = b.intersect(o, d) {
                if s < max && best.as_ref().is_none_or(|h| s < h.0) {
                    best = Some((s, self.boxes[b.index].class, n, Some(b.index)));
                }
            }
        }
        best
    }
}
