//! RayIoU on the CPU against what SparseOcc's metric computes: the ray caster's first-hit exit
//! distance and class, its 14 040 lidar directions, perfect and empty predictions, and the
//! choice of at most eight origins.
use bdc_data::rayiou::{cast, lidar_rays, origins, RayGrid, RayIou, FREE};

fn line_grid() -> (Vec<u8>, RayGrid) {
    let mut labels = vec![FREE; 10];
    labels[5] = 3;
    (labels, RayGrid { dims: [10, 1, 1], lower: [0.0; 3], voxel: [1.0; 3] })
}

#[test]
fn the_ray_caster_reports_where_the_ray_leaves_the_first_occupied_voxel() {
    let (labels, grid) = line_grid();
    let (d, c) = cast(&labels, &grid, [0.5, 0.5, 0.5], [1.0, 0.0, 0.0]);
    assert_eq!(c, 3);
    assert!((d - 5.5).abs() < 1e-6, "{d}");
    // Backwards nothing is occupied: the last voxel inside, free, and its exit distance.
    let (d, c) = cast(&labels, &grid, [0.5, 0.5, 0.5], [-1.0, 0.0, 0.0]);
    assert_eq!((c, (d * 1e5).round() / 1e5), (FREE, 0.5));
    // Anisotropic cells: distances stay in metres.
    let grid2 = RayGrid { voxel: [2.0, 1.0, 1.0], ..grid };
    let (d, c) = cast(&labels, &grid2, [1.0, 0.5, 0.5], [1.0, 0.0, 0.0]);
    assert_eq!(c, 3);
    assert!((d - 11.0).abs() < 1e-5, "{d}");
    // A ray that never enters the grid: the reference's initial outputs, distance −1 voxel and
    // the class of voxel (0, 0, 0).
    let (d, c) = cast(&labels, &grid, [0.5, 5.5, 0.5], [0.0, 1.0, 0.0]);
    assert_eq!((c, d), (FREE, -1.0));
    // Cubic cells of 0.4 m: distances are float32 voxel counts times float32(0.4), as
    // `pred_dist *= _voxel_size` on a float32 tensor.
    let grid4 = RayGrid { voxel: [0.4; 3], ..grid };
    let (d, c) = cast(&labels, &grid4, [0.2, 0.2, 0.2], [1.0, 0.0, 0.0]);
    assert_eq!((c, d), (3, 5.5f32 * 0.4f32));
}

#[test]
fn the_reference_casts_14040_lidar_rays() {
    let rays = lidar_rays();
    // 39 pitches × 360 azimuths, as `generate_lidar_rays()` builds them (a comment there says
    // 15 840; the code gives 14 040).
    assert_eq!(rays.len(), 39 * 360);
    assert!(rays.iter().all(|r| ((r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt() - 1.0).abs() < 1e-6));
    // Pitches from −45° up to just above the lidar's 0.21 rad edge.
    let (lo, hi) = rays.iter().fold((f64::MAX, f64::MIN), |(l, h), r| (l.min(r[2]), h.max(r[2])));
    assert!((lo + std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-6 && hi > 0.2 && hi < 0.25, "{lo} {hi}");
}

/// A small world: ground (class 11) everywhere, a block of class 4 (car) and one of class 15.
fn world() -> (Vec<u8>, RayGrid) {
    let (nx, ny, nz) = (40, 40, 16);
    let mut l = vec![FREE; nx * ny * nz];
    for x in 0..nx {
        for y in 0..ny {
            l[(x * ny + y) * nz] = 11;
            for z in 1..4 {
                if (24..27).contains(&x) && (18..22).contains(&y) {
                    l[(x * ny + y) * nz + z] = 4;
                }
                if (5..9).contains(&x) && (30..34).contains(&y) {
                    l[(x * ny + y) * nz + z + 2] = 15;
                }
            }
        }
    }
    (l, RayGrid { dims: [nx, ny, nz], lower: [-40.0, -40.0, -1.0], voxel: [2.0, 2.0, 0.4] })
}

#[test]
fn a_perfect_prediction_scores_100_and_an_empty_one_0() {
    let (gt, grid) = world();
    let rays = lidar_rays();
    let o = [[0.9, 0.0, 1.8], [-6.0, 1.0, 1.8]];
    let mut perfect = RayIou::default();
    perfect.add(&gt, &gt, &grid, &o, &rays);
    assert!((perfect.mean() - 100.0).abs() < 1e-9, "{}", perfect.mean());
    // Only the classes the rays meet count (others are NaN and skipped).
    let iou = perfect.iou();
    assert!(iou[0][4] == 1.0 && iou[0][11] == 1.0 && iou[0][0].is_nan());
    let mut empty = RayIou::default();
    empty.add(&gt, &vec![FREE; gt.len()], &grid, &o, &rays);
    assert_eq!(empty.mean(), 0.0);
    // The car moved 2 m along x: its rays' distances change by about 2 m, so it scores less
    // at 1 m than at 4 m.
    let mut moved = gt.clone();
    let (ny, nz) = (40, 16);
    for x in (0..40).rev() {
        for y in 0..ny {
            for z in 1..4 {
                let (from, to) = ((x * ny + y) * nz + z, ((x + 1).min(39) * ny + y) * nz + z);
                if gt[from] == 4 {
                    moved[from] = FREE;
                    moved[to] = 4;
                }
            }
        }
    }
    let mut shifted = RayIou::default();
    shifted.add(&gt, &moved, &grid, &o, &rays);
    let iou = shifted.iou();
    assert!(iou[0][4] < iou[2][4] && iou[2][4] > 0.0, "{:?}", (iou[0][4], iou[2][4]));
}

#[test]
fn at_most_eight_origins_inside_the_grid_evenly_chosen() {
    let grid = RayGrid { dims: [200, 200, 16], lower: [-40.0, -40.0, -1.0], voxel: [0.4; 3] };
    let id = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];
    let at = |x: f64| {
        let mut m = id;
        m[0][3] = x;
        m
    };
    // Ten frames 1 m apart (the lidar 1.8 m up), reference the first; one frame 50 m away.
    let mut lidar2ego = id;
    lidar2ego[2][3] = 1.8;
    let mut scene: Vec<_> = (0..10).map(|i| (lidar2ego, at(i as f64))).collect();
    scene.push((lidar2ego, at(50.0)));
    let o = origins(&scene, 0, &grid);
    assert_eq!(o.len(), 8);
    // round(linspace(0, 9, 8)) with NumPy's half-to-even rounding: 0 1 3 4 5 6 8 9.
    let xs: Vec<f64> = o.iter().map(|p| (p[0] * 1e9).round() / 1e9).collect();
    assert_eq!(xs, [0.0, 1.0, 3.0, 4.0, 5.0, 6.0, 8.0, 9.0]);
    assert!(o.iter().all(|p| (p[2] - 1.8).abs() < 1e-9));
}
