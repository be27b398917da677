//! The four module shapes and both residual blocks exist for every family and give the
//! shapes of spec §1.3 (basic C→C, down C→2C H/2, up H→2H, channel reduction C→C/2).
use bdc_nn::burn::tensor::{Device, Distribution, Tensor};
use bdc_nn::spec::{build, ModuleSpec};
use bdc_nn::units::Forward;
use serde_json::json;

fn run(family: &str, kind: &str, args: serde_json::Value, input: [usize; 4]) -> [usize; 4] {
    let d = Device::flex();
    let spec = ModuleSpec { family: family.into(), kind: kind.into(), args };
    let m = build(&spec, &d).unwrap_or_else(|e| panic!("{family} {kind}: {e}"));
    m.forward(Tensor::random(input, Distribution::Normal(0.0, 1.0), &d)).dims()
}

/// The constructor arguments each family's code names.
fn unit_args(family: &str, ci: usize, co: usize) -> serde_json::Value {
    match family {
        "BBCU" | "BiMatting" => json!({"inplanes": ci, "planes": co, "kernel_size": 3, "stride": 1}),
        _ => json!({"in_channels": ci, "out_channels": co, "kernel_size": 3, "stride": 1, "padding": 1, "with_bn": true}),
    }
}

#[test]
fn four_shapes_for_every_family() {
    let x = [2, 16, 6, 10];
    for family in ["BDC", "BiSRNet", "BBCU", "ReActNet", "BiMatting"] {
        let unit = format!("BinaryConv2d{family}");
        assert_eq!(run(family, &unit, unit_args(family, 16, 16), x), [2, 16, 6, 10], "{family} basic");
        assert_eq!(run(family, &format!("{unit}_Down"), unit_args(family, 16, 32), x), [2, 32, 3, 5], "{family} down");
        assert_eq!(run(family, &format!("{unit}_Up"), unit_args(family, 16, 16), x), [2, 16, 12, 20], "{family} up");
        let reduce = if family == "BBCU" { unit_args(family, 16, 8) } else { unit_args(family, 32, 8) };
        assert_eq!(run(family, &format!("{unit}_Fusion_Decrease"), reduce, x), [2, 8, 6, 10], "{family} reduction");
        // A stride-2 doubling unit (the first unit of a BEV stage).
        let mut s2 = unit_args(family, 16, 32);
        s2["stride"] = json!(2);
        assert_eq!(run(family, &unit, s2, x), [2, 32, 3, 5], "{family} stride 2");
    }
}

#[test]
fn residual_blocks_for_every_family() {
    let x = [1, 8, 6, 10];
    for family in ["BDC", "BiSRNet", "BBCU", "ReActNet", "BiMatting"] {
        let unit = format!("BinaryConv2d{family}");
        let mut ds = unit_args(family, 8, 16);
        ds["stride"] = json!(2);
        let basic = json!({"channels_in": 8, "channels_out": 16, "stride": 2, "with_bn": false,
                           "downsample": {"family": family, "kind": unit, "args": ds}});
        assert_eq!(run(family, &format!("BasicBinaryBlock{family}"), basic, x), [1, 16, 3, 5], "{family} basic block");
        let down_kind = format!("{unit}_Down");
        let down = json!({"channels_in": 8, "channels_out": 16, "stride": 1,
                          "downsample": {"family": family, "kind": down_kind, "args": unit_args(family, 8, 16)}});
        assert_eq!(run(family, &format!("DownsampleBinaryBlock{family}"), down, x), [1, 16, 3, 5], "{family} downsample block");
    }
}

#[test]
fn reactnet_halving_unit_works_where_the_authors_crash() {
    // spec §2 known bug: C → C/2 adds a C-channel identity; ours averages the channel halves.
    assert_eq!(run("ReActNet", "BinaryConv2dReActNet", unit_args("ReActNet", 16, 8), [1, 16, 4, 4]), [1, 8, 4, 4]);
}

#[test]
fn unknown_kinds_and_bad_arguments_are_errors() {
    let d = Device::flex();
    for (family, kind, args) in [
        ("BDC", "BinaryConv2dBDC_Sideways", json!({"in_channels": 8, "out_channels": 8})),
        ("BDC", "BinaryConv2dBDC", json!({"in_channels": 8})),
        ("BDC", "BinaryConv2dBDC", json!({"in_channels": 8, "out_channels": 8, "bias": true})),
        ("Nope", "BinaryConv2dBDC", json!({})),
        ("BiSRNet", "BinaryConv2dBiSRNet", json!({"in_channels": 8, "out_channels": 8, "kernel_size": 3, "padding": 0})),
    ] {
        let spec = ModuleSpec { family: family.into(), kind: kind.into(), args };
        assert!(build(&spec, &d).is_err(), "{family} {kind} must be refused");
    }
}

/// The portable bilinear resize (two matmuls with interpolation matrices, what wgpu and CUDA
/// train with: burn's JIT backends have no bilinear backward) equals burn's kernel, forward and
/// backward, on odd sizes, in both corner conventions and at the neck's ×2 and ×4.
#[test]
fn bilinear_resize_by_matmul_equals_the_kernel_forward_and_back() {
    use bdc_nn::burn::tensor::module::interpolate;
    use bdc_nn::burn::tensor::{Device, Distribution, Tensor};
    use bdc_nn::layers::ops::{bilinear, resize_bilinear_by_matmul};
    let device = Device::flex().autodiff();
    for (h, w, ho, wo) in [(5, 7, 10, 14), (3, 4, 12, 16), (6, 5, 12, 10), (1, 3, 2, 6), (4, 4, 7, 9)] {
        for align in [false, true] {
            let x = Tensor::<4>::random([2, 3, h, w], Distribution::Normal(0.0, 1.0), &device).require_grad();
            let g = Tensor::<4>::random([2, 3, ho, wo], Distribution::Normal(0.0, 1.0), &device);
            let a = interpolate(x.clone(), bilinear(align, [ho, wo]));
            let b = resize_bilinear_by_matmul(x.clone(), [ho, wo], align);
            let fwd = (a.clone() - b.clone()).abs().max().into_scalar::<f32>();
            assert!(fwd < 1e-5, "{h}x{w} -> {ho}x{wo} align {align}: forward differs by {fwd}");
            let ga = x.grad(&(a * g.clone()).sum().backward()).unwrap();
            let gb = x.grad(&(b * g).sum().backward()).unwrap();
            let back = (ga - gb).abs().max().into_scalar::<f32>();
            assert!(back < 1e-4, "{h}x{w} -> {ho}x{wo} align {align}: gradient differs by {back}");
        }
    }
}

/// `nn.Upsample(mode = 'trilinear', align_corners = True)` as separable matmuls: the corners
/// are kept, a linear ramp stays linear (trilinear interpolation is exact on it), shapes ×s.
#[test]
fn trilinear_upsample_keeps_corners_and_ramps() {
    use bdc_nn::burn::tensor::{Device, Tensor, TensorData};
    use bdc_nn::net::bevdet_occ3d::trilinear_align_corners;
    let d = Device::flex();
    let (dd, hh, ww) = (2, 3, 4);
    let ramp = |z: f32, y: f32, x: f32| 1.0 + 2.0 * z - 0.5 * y + 0.25 * x;
    let mut v = Vec::new();
    for c in 0..2 {
        for z in 0..dd {
            for y in 0..hh {
                for x in 0..ww {
                    v.push(ramp(z as f32, y as f32, x as f32) * (c + 1) as f32);
                }
            }
        }
    }
    let x = Tensor::<5>::from_data(TensorData::new(v, [1, 2, dd, hh, ww]), &d);
    let y = trilinear_align_corners(x, 2);
    assert_eq!(y.dims(), [1, 2, 4, 6, 8]);
    let out = y.into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
    for c in 0..2 {
        for z in 0..4 {
            for yy in 0..6 {
                for xx in 0..8 {
                    // align_corners: output i samples input i·(n − 1)/(2n − 1).
                    let s = |i: usize, n: usize| i as f32 * (n - 1) as f32 / (2 * n - 1) as f32;
                    let want = ramp(s(z, dd), s(yy, hh), s(xx, ww)) * (c + 1) as f32;
                    let got = out[((c * 4 + z) * 6 + yy) * 8 + xx];
                    assert!((got - want).abs() < 1e-5, "({c}, {z}, {yy}, {xx}): {got} vs {want}");
                }
            }
        }
    }
}
