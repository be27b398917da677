//! A BDC unit's channel-weight branch (spec §1.2, `SEBlock(C, reduction=1)`): its batched,
//! bit-plane mat-vecs (`ChannelWeightBranch::weights_of_images`) against the walk over the
//! expanded panels that it replaced, bit for bit, on odd channel counts, several images and
//! weights with zeros; and `FloatConv::weight_row_into` against `weight_row` for both ways a
//! conv holds its weights.
mod common;

use bdc_engine::fconv::{FloatConv, Weights};
use bdc_engine::output::RPRelu;
use bdc_engine::unit::ChannelWeightBranch;
use common::Rng;

/// `±α_o` weights (`[o][i]`, OIHW of a 1 × 1), a few exactly zero.
fn signed(rng: &mut Rng, c: usize) -> Vec<f32> {
    let alpha: Vec<f32> = (0..c).map(|_| rng.f32().abs() + 0.05).collect();
    (0..c * c)
        .map(|idx| {
            let r = rng.f32();
            if r.abs() < 0.02 {
                0.0
            } else if r < 0.0 {
                -alpha[idx / c]
            } else {
                alpha[idx / c]
            }
        })
        .collect()
}

/// The branch as the engine ran it before: per image, each conv's panels expanded, then a
/// row-by-row walk (`weight_row`).
fn reference(br: &ChannelWeightBranch, pooled: &[f32]) -> Vec<f32> {
    let c = br.channels;
    let mut z = pooled.to_vec();
    for (i, conv) in br.convs.iter().enumerate() {
        if i > 0 {
            br.acts[i - 1].apply(&mut z);
        }
        let mut acc = vec![-0.0f32; c];
        let panels = conv.panels();
        for (i, &zi) in z.iter().enumerate() {
            for (a, &wv) in acc.iter_mut().zip(conv.weight_row(&panels, i).flatten()) {
                *a += wv * zi;
            }
        }
        z = acc;
    }
    z.iter().map(|&v| bdc_engine::ops::sigmoid(v)).collect()
}

#[test]
fn branch_weights_of_all_images_at_once_are_the_per_image_walks_bits() {
    let mut rng = Rng::new(31);
    for &(c, images, convs) in &[(1usize, 1usize, 1usize), (7, 3, 2), (70, 2, 3), (130, 6, 2), (256, 1, 2)] {
        let br = ChannelWeightBranch {
            convs: (0..convs).map(|_| FloatConv::from_oihw(&signed(&mut rng, c), None, None, c, c, 1, 1, 0)).collect(),
            acts: (1..convs).map(|_| RPRelu { bias0: rng.vec(c), slope: rng.vec(c), bias1: rng.vec(c) }).collect(),
            channels: c,
        };
        assert!(br.convs.iter().all(|k| matches!(k.weights(), Weights::Signs { .. })), "{c} channels: the convs hold bit planes");
        let pooled = rng.vec(images * c);
        let got = br.weights_of_images(&pooled, images);
        assert_eq!(got.len(), images * c);
        for b in 0..images {
            let want = reference(&br, &pooled[b * c..(b + 1) * c]);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
            assert_eq!(bits(&got[b * c..(b + 1) * c]), bits(&want), "{c} channels, {convs} convs, image {b} of {images}");
        }
    }
}

#[test]
fn a_weight_row_read_in_place_is_the_panels_row_for_bit_planes_and_panels() {
    let mut rng = Rng::new(5);
    for &(ci, co, k, binary) in
        &[(3usize, 5usize, 1usize, true), (33, 70, 1, true), (9, 40, 3, false), (16, 33, 1, false), (64, 96, 3, true)]
    {
        let weight = if binary {
            let s = signed(&mut rng, co.max(ci));
            // `signed` makes a square `[o][i]`; keep the first `co × ci·k²` as OIHW with each
            // output's magnitude shared.
            (0..co * ci * k * k).map(|idx| s[(idx / (ci * k * k)) * co.max(ci) + idx % (ci * k * k) % co.max(ci)]).collect::<Vec<_>>()
        } else {
            rng.vec(co * ci * k * k)
        };
        let conv = FloatConv::from_oihw(&weight, None, None, co, ci, k, 1, k / 2);
        assert_eq!(matches!(conv.weights(), Weights::Signs { .. }), binary, "{ci} → {co} {k}×{k}: bit planes iff binary");
        let panels = conv.panels();
        for i in 0..ci * k * k {
            let want: Vec<f32> = conv.weight_row(&panels, i).flatten().copied().collect();
            for (o0, n) in [(0, co), (1, co - 1), (co / 2, co - co / 2), (co - 1, 1)] {
                let mut got = vec![f32::NAN; n];
                conv.weight_row_into(i, o0, &mut got);
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
                assert_eq!(bits(&got), bits(&want[o0..o0 + n]), "{ci} → {co} {k}×{k}, row {i}, outputs {o0}..{}", o0 + n);
            }
        }
    }
}
