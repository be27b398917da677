//! The synthetic world's objects as nuScenes annotates them (issue 26): one `instance` per
//! object of a scene, one `sample_annotation` per key frame in which it lies within
//! [`ANNOTATION_RANGE`] of the ego (global frame; centre at half height; w l h; the heading as
//! a quaternion), linked prev/next, with the lidar points the sweep put on it and the
//! attribute its motion implies. Velocities then follow from consecutive annotations, as the
//! devkit's `box_velocity` takes them. Tokens come from their own generator, so a seed's
//! images, labels and other tables stay what they were before boxes were written.
use super::world::{class::*, Box3, Rng, World};
use crate::nuscenes::{Attribute, Instance, SampleAnnotation};
use std::collections::HashMap;

/// Objects farther than this from the ego (in the plane) are not annotated; nuScenes annotates
/// within its lidar's reach, and the benchmark's largest class range is 50 m.
pub const ANNOTATION_RANGE: f64 = 60.0;

/// The nuScenes category of each Occ3D object class (ids 0–10; spec §4 order), so that the
/// devkit's `category_to_detection_name` maps them to its ten classes (`others` is dropped).
pub const OBJECT_CATEGORIES: [&str; 11] = [
    "movable_object.pushable_pullable",
    "movable_object.barrier",
    "vehicle.bicycle",
    "vehicle.bus.rigid",
    "vehicle.car",
    "vehicle.construction",
    "vehicle.motorcycle",
    "human.pedestrian.adult",
    "movable_object.trafficcone",
    "vehicle.trailer",
    "vehicle.truck",
];

/// The attribute an object's motion implies (none for barriers, cones and others).
fn attribute(b: &Box3) -> Option<&'static str> {
    let moving = b.velocity[0].hypot(b.velocity[1]) > 0.0;
    match b.class {
        PEDESTRIAN => Some(if moving { "pedestrian.moving" } else { "pedestrian.standing" }),
        BICYCLE | MOTORCYCLE => Some(if moving { "cycle.with_rider" } else { "cycle.without_rider" }),
        CAR | TRUCK | BUS | TRAILER | CONSTRUCTION_VEHICLE => Some(if moving { "vehicle.moving" } else { "vehicle.parked" }),
        _ => None,
    }
}

/// The objects of `world` a key frame annotates: (box index, lidar points on it), by index.
pub fn seen(world: &World, ego_xy: [f64; 2], t: f64, hits: &HashMap<usize, i64>) -> Vec<(usize, i64)> {
    let mut v: Vec<(usize, i64)> = world
        .near(ego_xy[0], ego_xy[1], ANNOTATION_RANGE, t)
        .into_iter()
        .filter(|&i| {
            let b = &world.boxes[i];
            let c = b.at(t);
            b.class <= TRUCK && (c[0] - ego_xy[0]).hypot(c[1] - ego_xy[1]) <= ANNOTATION_RANGE
        })
        .map(|i| (i, hits.get(&i).copied().unwrap_or(0)))
        .collect();
    v.sort_unstable();
    v
}

/// Builds the four tables while the scenes are written.
pub struct Annotator {
    rng: Rng,
    pub attributes: Vec<Attribute>,
    pub annotations: Vec<SampleAnnotation>,
    /// Per object (scene, box index): its instance record and its last annotation's index.
    instances: Vec<(Instance, u8)>,
    open: HashMap<(usize, usize), (usize, usize)>,
}

impl Annotator {
    pub fn new(seed: u64) -> Self {
        let mut rng = Rng::new(seed ^ 0x5A17_A77E_0B0C_5E5D);
        let attributes = crate::detection::ATTRIBUTE_NAMES
            .iter()
            .map(|n| Attribute { token: token(&mut rng), name: n.to_string(), description: format!("nuScenes attribute {n}") })
            .collect();
        Self { rng, attributes, annotations: Vec::new(), instances: Vec::new(), open: HashMap::new() }
    }

    /// Annotates the objects `seen` in one key frame of scene `scene` at time `t`.
    pub fn add_sample(&mut self, scene: usize, world: &World, sample_token: &str, t: f64, seen: &[(usize, i64)]) {
        for &(i, points) in seen {
            let b = &world.boxes[i];
            let c = b.at(t);
            let ann_token = token(&mut self.rng);
            let idx = self.annotations.len();
            let prev = match self.open.get(&(scene, i)) {
                Some(&(inst, last)) => {
                    self.annotations[last].next = ann_token.clone();
                    let rec = &mut self.instances[inst].0;
                    rec.nbr_annotations += 1;
                    rec.last_annotation_token = ann_token.clone();
                    self.open.insert((scene, i), (inst, idx));
                    self.annotations[last].token.clone()
                }
                None => {
                    let inst = self.instances.len();
                    self.instances.push((
                        Instance {
                            token: token(&mut self.rng),
                            category_token: String::new(),
                            nbr_annotations: 1,
                            first_annotation_token: ann_token.clone(),
                            last_annotation_token: ann_token.clone(),
                        },
                        b.class,
                    ));
                    self.open.insert((scene, i), (inst, idx));
                    String::new()
                }
            };
            let attribute_tokens = attribute(b)
                .map(|a| vec![self.attributes.iter().find(|r| r.name == a).expect("every attribute has a record").token.clone()])
                .unwrap_or_default();
            let (s, co) = (b.yaw / 2.0).sin_cos();
            let instance_token = self.instances[self.open[&(scene, i)].0].0.token.clone();
            self.annotations.push(SampleAnnotation {
                token: ann_token,
                sample_token: sample_token.to_string(),
                instance_token,
                visibility_token: "4".into(),
                attribute_tokens,
                translation: [c[0], c[1], c[2] + b.size[2] / 2.0],
                size: [b.size[1], b.size[0], b.size[2]],
                rotation: [co, 0.0, 0.0, s],
                prev,
                next: String::new(),
                num_lidar_pts: points,
                num_radar_pts: 0,
            });
        }
    }

    /// The instance table, each pointing at its class's category token (`category_tokens[class]`).
    pub fn instances(&self, category_tokens: &[String]) -> Vec<Instance> {
        self.instances.iter().map(|(r, class)| Instance { category_token: category_tokens[*class as usize].clone(), ..r.clone() }).collect()
    }
}

fn token(rng: &mut Rng) -> String {
    format!("{:016x}{:016x}", rng.next_u64(), rng.next_u64())
}
