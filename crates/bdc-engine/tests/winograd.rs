//! Winograd 3 × 3 convs (`bdc_engine::winograd`) against the direct f64 reference and the
//! im2col path: odd heights and widths (tiles cut by the edge), paddings 0 / 1 / 2, channel
//! counts off the eight-lane steps and the 32-wide panels, several images, with and without
//! the residual and the ReLU; the same bits on every ISA path; `then` on every output once.
mod common;
use bdc_engine::fconv::{Epilogue, FloatConv};
use bdc_engine::winograd::{self, Tile};
use bdc_engine::{Isa, Tensor};
use common::Rng;

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|v| v.to_bits()).collect()
}

/// `(n, h, w, ci, co, pad)`. `(3, 7, 9, …)` cuts every image's last tile row for both tile
/// sizes, so blocks cross cut image bottoms.
const SHAPES: [(usize, usize, usize, usize, usize, usize); 9] = [
    (3, 7, 9, 10, 12, 1),
    (1, 4, 4, 1, 1, 0),
    (1, 5, 7, 3, 5, 1),
    (2, 9, 6, 8, 8, 1),
    (1, 8, 22, 17, 33, 1),
    (3, 6, 11, 16, 40, 2),
    (1, 13, 13, 64, 64, 1),
    (2, 7, 10, 9, 70, 0),
    (1, 16, 44, 40, 24, 1),
];

/// Largest error of `got` against `want` in units of the output's scale
/// (`1 + |want|`, the tolerance's form in the fixtures), over the outputs.
fn worst(got: &[f32], want: &[f32]) -> f32 {
    got.iter().zip(want).map(|(g, w)| (g - w).abs() / (1.0 + w.abs())).fold(0.0, f32::max)
}

#[test]
fn winograd_convs_match_the_direct_reference() {
    let mut rng = Rng::new(24);
    for &(n, h, w, ci, co, pad) in &SHAPES {
        let weight = rng.vec(co * ci * 9).iter().map(|v| v * 0.3).collect::<Vec<_>>();
        let bias = rng.vec(co);
        let conv = FloatConv::from_oihw(&weight, Some(&bias), None, co, ci, 3, 1, pad);
        let x = Tensor::from_vec(n, h, w, ci, rng.vec(n * h * w * ci));
        let (ho, wo) = conv.out_size(h, w);
        let residual = rng.vec(n * ho * wo * co);
        for (with_residual, relu) in [(false, false), (true, false), (false, true), (true, true)] {
            let epi = Epilogue { residual: with_residual.then_some(&residual[..]), relu };
            let want = conv.reference(&x, epi);
            let what = format!("n {n} {h}×{w} ci {ci} co {co} pad {pad} residual {with_residual} relu {relu}");
            for tile in [Tile::F2, Tile::F4] {
                let k = Isa::best().kernels();
                let got = winograd::forward(&conv, k, tile, &x, epi, &|_, _| {});
                assert_eq!(got.shape(), want.shape(), "{what}");
                // Rounding: sums of 9·ci products of magnitude ≤ 0.3 in f32, plus the
                // transforms' (F(4, 3)'s constants reach 8 and 1/24): a few 1e-6 here; a wrong
                // tap, edge or lane is off by a whole product (≥ 1e-3 typically).
                let err = worst(&got.data, &want.data);
                let bound = match tile {
                    Tile::F2 => 5e-7,
                    Tile::F4 => 1e-5,
                } * (ci as f32 * 9.0).sqrt();
                assert!(err <= bound, "{} {what}: error {err:e} above {bound:e}", tile.name());
                // The im2col path is within the same bound of the reference: the two agree
                // to rounding, not bit for bit.
                let direct = conv.forward_im2col(k, &x, epi, &|_, _| {});
                assert!(worst(&direct.data, &want.data) <= 1e-6 * (ci as f32 * 9.0).sqrt(), "im2col {what}");
            }
        }
    }
}

#[test]
fn winograd_gives_the_same_bits_on_every_path_and_runs_then_once_per_output() {
    let mut rng = Rng::new(7);
    let paths = Isa::available();
    println!("paths: {paths:?}");
    for &(n, h, w, ci, co, pad) in &SHAPES {
        let weight = rng.vec(co * ci * 9);
        let conv = FloatConv::from_oihw(&weight, Some(&rng.vec(co)), None, co, ci, 3, 1, pad);
        let x = Tensor::from_vec(n, h, w, ci, rng.vec(n * h * w * ci));
        let (ho, wo) = conv.out_size(h, w);
        let residual = rng.vec(n * ho * wo * co);
        let epi = Epilogue { residual: Some(&residual), relu: true };
        for tile in [Tile::F2, Tile::F4] {
            let first = winograd::forward(&conv, paths[0].kernels(), tile, &x, epi, &|_, _| {});
            for &isa in &paths {
                let k = isa.kernels();
                // `then` sees each output pixel once, in whole-pixel blocks, after its store:
                // doubling there must double exactly the outputs.
                let seen = std::sync::Mutex::new(vec![0u32; n * ho * wo]);
                let got = winograd::forward(&conv, k, tile, &x, epi, &|p0, rows: &mut [f32]| {
                    assert_eq!(rows.len() % co, 0, "then gets whole pixels");
                    let mut s = seen.lock().unwrap();
                    for p in p0..p0 + rows.len() / co {
                        s[p] += 1;
                    }
                    rows.iter_mut().for_each(|v| *v *= 2.0);
                });
                assert!(seen.into_inner().unwrap().iter().all(|&c| c == 1), "{isa}: then once per pixel");
                let doubled: Vec<f32> = first.data.iter().map(|v| v * 2.0).collect();
                assert_eq!(bits(&got.data), bits(&doubled), "{isa} {} n {n} {h}×{w} ci {ci} co {co}", tile.name());
            }
        }
    }
}

/// Neither the thread count (it sets the blocks) nor the blocking of the table (block and
/// sub-block sizes, L2) changes a bit: each output's sums run in one fixed order.
#[test]
fn winograd_bits_do_not_depend_on_threads_or_blocking() {
    let mut rng = Rng::new(9);
    let k = Isa::best().kernels();
    let small_l2: &'static bdc_engine::cpu::Cpu = Box::leak(Box::new(bdc_engine::cpu::Cpu { l2: 32 * 1024, ..k.cpu.clone() }));
    for &(n, h, w, ci, co, pad) in &[(3usize, 7usize, 9usize, 10usize, 12usize, 1usize), (2, 13, 30, 24, 40, 1), (1, 16, 44, 40, 24, 1)] {
        let conv = FloatConv::from_oihw(&rng.vec(co * ci * 9), Some(&rng.vec(co)), None, co, ci, 3, 1, pad);
        let x = Tensor::from_vec(n, h, w, ci, rng.vec(n * h * w * ci));
        for tile in [Tile::F2, Tile::F4] {
            let want = winograd::forward(&conv, k, tile, &x, Epilogue::default(), &|_, _| {});
            for threads in [1, 3, 7] {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                for (tiles, cpu) in [(1, k.cpu), (1000, k.cpu), (64, small_l2), (5, small_l2)] {
                    let mut kt = *k;
                    kt.blocking.winograd_tiles = tiles;
                    kt.cpu = cpu;
                    let got = pool.install(|| winograd::forward(&conv, &kt, tile, &x, Epilogue::default(), &|_, _| {}));
                    assert_eq!(
                        bits(&got.data),
                        bits(&want.data),
                        "{} n {n} {h}×{w}: {threads} threads, {tiles} tiles a block, L2 {}",
                        tile.name(),
                        cpu.l2
                    );
                }
            }
        }
    }
}

#[test]
fn the_kernel_table_runs_3x3_convs_as_winograd_and_others_as_im2col() {
    let mut rng = Rng::new(3);
    let k = Isa::best().kernels();
    let (ci, co) = (12, 20);
    let x = Tensor::from_vec(1, 9, 10, ci, rng.vec(9 * 10 * ci));
    let three = FloatConv::from_oihw(&rng.vec(co * ci * 9), Some(&rng.vec(co)), None, co, ci, 3, 1, 1);
    let got = three.forward(k, &x, Epilogue::default());
    match k.winograd {
        Some(tile) => {
            let want = winograd::forward(&three, k, tile, &x, Epilogue::default(), &|_, _| {});
            assert_eq!(bits(&got.data), bits(&want.data), "the table's transform runs");
            assert_ne!(bits(&got.data), bits(&three.forward_im2col(k, &x, Epilogue::default(), &|_, _| {}).data));
        }
        None => assert_eq!(bits(&got.data), bits(&three.forward_im2col(k, &x, Epilogue::default(), &|_, _| {}).data)),
    }
    // Stride 2, dilation, other kernel sizes, and too small an input stay on im2col.
    let strided = FloatConv::from_oihw(&rng.vec(co * ci * 9), None, None, co, ci, 3, 2, 1);
    let dilated = FloatConv::from_oihw(&rng.vec(co * ci * 9), None, None, co, ci, 3, 1, 2).with_dilation(2);
    let five = FloatConv::from_oihw(&rng.vec(co * ci * 25), None, None, co, ci, 5, 1, 2);
    for conv in [&strided, &dilated, &five] {
        assert!(!winograd::applies(conv, x.h, x.w));
        let got = conv.forward(k, &x, Epilogue::default());
        assert_eq!(bits(&got.data), bits(&conv.forward_im2col(k, &x, Epilogue::default(), &|_, _| {}).data));
    }
    let tiny = FloatConv::from_oihw(&rng.vec(co * ci * 9), None, None, co, ci, 3, 1, 0);
    assert!(!winograd::applies(&tiny, 3, 3) && winograd::applies(&tiny, 4, 4));
}
