//! The image pipeline's post-augmentation matrices equal the reference's, on the train-style
//! fixture whose JSON records each camera's resize / crop / flip / rotation.
use bdc_data::pipeline::ImageAug;
use bdc_nn::state_dict::StateDict;

#[test]
fn augmentation_matrices_match_the_reference() {
    let dir = bdc_nn::fixtures_root();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("net_bdc_t_flipbda_trainaug.json")).unwrap()).unwrap();
    let inputs = StateDict::from_pth_key(&dir.join("net_bdc_t_flipbda_trainaug.pth"), Some("inputs")).unwrap();
    let rots = &inputs.get("post_rots").unwrap().values;
    let trans = &inputs.get("post_trans").unwrap().values;
    let augs = json["args"]["data_config"]["per_camera_aug"].as_array().unwrap();
    assert_eq!(augs.len(), 6);
    let mut flipped = 0;
    for (i, a) in augs.iter().enumerate() {
        let ints = |k: &str| -> Vec<i64> { a[k].as_array().unwrap().iter().map(|v| v.as_i64().unwrap()).collect() };
        let (crop, dims) = (ints("crop"), ints("resize_dims"));
        let aug = ImageAug {
            resize: a["resize"].as_f64().unwrap(),
            resize_dims: (dims[0] as u32, dims[1] as u32),
            crop: (crop[0], crop[1], crop[2], crop[3]),
            flip: a["flip"].as_bool().unwrap(),
            rotate: a["rotate"].as_f64().unwrap(),
        };
        flipped += aug.flip as usize;
        let (r, t) = aug.post_transform();
        for k in 0..3 {
            assert!((t[k] - trans[i * 3 + k] as f64).abs() < 1e-3, "camera {i}: post_tran {t:?}");
            for j in 0..3 {
                assert!((r[k][j] - rots[i * 9 + k * 3 + j] as f64).abs() < 1e-5, "camera {i}: post_rot {r:?}");
            }
        }
    }
    assert!(flipped > 0, "the fixture exercises the flip");
}
