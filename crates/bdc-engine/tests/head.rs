//! The occupancy head's MLP run one block of pixels through both layers (`OccHead::forward`'s
//! f32 path) against its two 1 × 1 convs run one after the other over the whole map and the
//! logits transposed afterwards: the same bits, on every ISA path, for odd map sizes, a
//! batch of two, and a block count that does not divide the pixels.
mod common;

use bdc_engine::fconv::{Epilogue, FloatConv};
use bdc_engine::net::{FinalConv, OccHead};
use bdc_engine::{ops, Isa, Tensor};
use common::Rng;

#[test]
fn the_fused_mlp_gives_the_two_convs_bits() {
    let mut rng = Rng::new(26);
    eprintln!("head paths on this CPU: {:?}", Isa::available());
    for &(b, dy, dx, c, dz, classes) in &[(1usize, 7usize, 5usize, 8usize, 2usize, 3usize), (2, 13, 11, 32, 4, 5), (1, 3, 70, 16, 1, 18)] {
        let conv = |rng: &mut Rng, co: usize, ci: usize, k: usize| {
            FloatConv::from_oihw(&rng.vec(co * ci * k * k), Some(&rng.vec(co)), None, co, ci, k, 1, k / 2)
        };
        let head = OccHead {
            final_conv: FinalConv::Float(conv(&mut rng, c, c, 3)),
            hidden: conv(&mut rng, 2 * c, c, 1),
            out: conv(&mut rng, dz * classes, 2 * c, 1),
            dz,
            num_classes: classes,
        };
        let x = Tensor::from_vec(b, dy, dx, c, rng.vec(b * dy * dx * c));
        let mut first: Option<Vec<f32>> = None;
        for isa in Isa::available() {
            let k = isa.kernels();
            let FinalConv::Float(fc) = &head.final_conv else { unreachable!() };
            let f = fc.forward(k, &x, Epilogue { residual: None, relu: true });
            let h = head.hidden.forward_then(k, &f, Epilogue::default(), &|_, rows| ops::softplus_slice(rows));
            let o = head.out.forward(k, &h, Epilogue::default());
            let n = dz * classes;
            let mut want = vec![0.0f32; o.data.len()];
            for bi in 0..b {
                for y in 0..dy {
                    for xx in 0..dx {
                        want[((bi * dx + xx) * dy + y) * n..][..n].copy_from_slice(&o.data[((bi * dy + y) * dx + xx) * n..][..n]);
                    }
                }
            }
            let got = head.forward(isa, &x);
            let what = format!("{b}×{dy}×{dx}×{c}, {dz}×{classes}, {isa:?}");
            assert_eq!(got.len(), want.len(), "{what}");
            assert!(got.iter().zip(&want).all(|(a, w)| a.to_bits() == w.to_bits()), "{what}: the fused MLP differs");
            match &first {
                None => first = Some(got),
                Some(f) => assert!(f.iter().zip(&got).all(|(a, b)| a.to_bits() == b.to_bits()), "{what}: differs from the first path"),
            }
        }
    }
}
