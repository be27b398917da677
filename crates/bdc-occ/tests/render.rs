//! The pictures: the training curve is drawn from a run's metric log with its two axes (loss on
//! the left, learning rate on the right) and refuses a log it cannot read; the smoothing is a
//! debiased moving average; a sample's mIoU in a render's title is the metric's own.
#[path = "../../../test-support/scratch.rs"]
mod scratch;
use bdc_occ::render::{plot_losses, sample_miou, smoothed};

#[test]
fn the_training_curve_is_drawn_with_its_axes_and_a_bad_log_is_refused() {
    let dir = scratch::scratch("curve");
    std::fs::create_dir_all(&dir).unwrap();
    let metrics = dir.join("metrics.jsonl");
    let lines: Vec<String> = (1..=200)
        .map(|i| serde_json::json!({"iter": i, "loss": 3.0 / (1.0 + i as f64 * 0.05) + 0.1 * ((i * 7919) % 13) as f64 / 13.0, "lr": 2e-3 * (1.0 - i as f64 / 200.0)}).to_string())
        .collect();
    std::fs::write(&metrics, lines.join("\n") + "\n").unwrap();
    let png = dir.join("curve.png");
    plot_losses(&metrics, &png).unwrap();
    let img = image::open(&png).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (900, 480));
    // Ink in the left label band (the loss axis), in the right one (the learning-rate axis)
    // and in the plot: axes and lines were drawn, not a blank canvas.
    let ink = |x0: u32, x1: u32| {
        (x0..x1).flat_map(|x| (60..420).map(move |y| (x, y))).filter(|&(x, y)| img.get_pixel(x, y).0.iter().any(|&c| c < 128)).count()
    };
    assert!(ink(0, 70) > 50, "no loss axis labels");
    assert!(ink(830, 900) > 50, "no learning-rate axis labels");
    assert!(ink(200, 700) > 200, "no curve");
    // A log line without a loss, or no line at all: named errors.
    std::fs::write(&metrics, "{\"iter\": 1, \"lr\": 0.1}\n").unwrap();
    let e = format!("{:#}", plot_losses(&metrics, &dir.join("x.png")).unwrap_err());
    assert!(e.contains("line 1") && e.contains("loss"), "{e}");
    std::fs::write(&metrics, "").unwrap();
    assert!(format!("{:#}", plot_losses(&metrics, &dir.join("x.png")).unwrap_err()).contains("no iteration"));
}

#[test]
fn smoothing_is_a_debiased_moving_average() {
    assert_eq!(smoothed(&[2.0; 50]), vec![2.0; 50], "a constant stays constant (debiased from the first value)");
    let v: Vec<f64> = (0..400).map(|i| if i % 2 == 0 { 1.0 } else { 3.0 }).collect();
    let s = smoothed(&v);
    assert_eq!(s.len(), v.len());
    assert!(s[399] > 1.8 && s[399] < 2.2, "the average of an alternating series is near its mean: {}", s[399]);
}

#[test]
fn a_renders_miou_is_the_metric_of_that_sample() {
    use bdc_data::occ3d::Occ3dLabels;
    let dims = [2, 2, 1];
    let gt = Occ3dLabels { dims, semantics: vec![4, 4, 11, 17], mask_lidar: vec![1; 4], mask_camera: vec![1, 1, 1, 0] };
    let mut pred = gt.clone();
    assert_eq!(sample_miou(&gt, &pred).unwrap(), 100.0);
    // One of the two car voxels missed (predicted as road): car 1/2, road 1/2.
    pred.semantics[1] = 11;
    assert!((sample_miou(&gt, &pred).unwrap() - 50.0).abs() < 1e-9);
}
