//! Bit-packing of `sign(k·x + b)` along channels (the unit's redistribution + sign, paper
//! §3.2 eq. 3; spec §1.2). The packer is what a producer calls on its output rows, so the
//! sign is fused into the layer that makes the activations.
//!
//! `sign(0)` packs as +1: the training graph's `sign(0) = 0` (a zero tap) has no place in one
//! bit. It matters only where `k·x + b` is exactly zero, which trained redistribution biases
//! avoid; the agreement tests measure what it costs.
use crate::isa::Isa;
use crate::kernels;
use crate::tensor::{words_for, PackedTensor, Tensor};
use rayon::prelude::*;

/// Plain reference: one bit at a time.
pub fn pack_reference(x: &[f32], c: usize, scale: &[f32], shift: &[f32], out: &mut [u64]) {
    let words = words_for(c);
    for (p, px) in x.chunks_exact(c).enumerate() {
        let dst = &mut out[p * words..(p + 1) * words];
        dst.fill(0);
        for (ch, &v) in px.iter().enumerate() {
            if scale[ch] * v + shift[ch] < 0.0 {
                dst[ch / 64] |= 1 << (ch % 64);
            }
        }
    }
}

/// Packs pixels `x` (`c` channels each) with the chosen ISA.
pub fn pack_rows(isa: Isa, x: &[f32], c: usize, scale: &[f32], shift: &[f32], out: &mut [u64]) {
    debug_assert_eq!(x.len() / c.max(1) * words_for(c), out.len());
    pack_strided(isa, x, c, c, scale, shift, out)
}

/// Packs `out.len() / words_for(c)` pixels, pixel `p` being `x[p·stride..][..c]`.
///
/// # Panics
/// If `x` is shorter than the last pixel's end (a caller's bug: every caller sizes both).
pub fn pack_strided(isa: Isa, x: &[f32], stride: usize, c: usize, scale: &[f32], shift: &[f32], out: &mut [u64]) {
    debug_assert_eq!(scale.len(), c);
    debug_assert_eq!(shift.len(), c);
    let pixels = out.len() / words_for(c).max(1);
    assert!(
        stride >= c && (pixels == 0 || x.len() >= (pixels - 1) * stride + c),
        "pack: {pixels} pixels of {c} channels (stride {stride}) need more than {} values",
        x.len()
    );
    match Isa::clamp(isa) {
        // SAFETY: `Isa::clamp` returned a path this CPU supports; every pixel lies in `x`
        // (asserted above) and `out` holds `words_for(c)` words per pixel.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 | Isa::Amx => unsafe { kernels::avx512::pack(x, stride, c, scale, shift, out) },
        // SAFETY: as above, for AVX2.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { kernels::avx2::pack(x, stride, c, scale, shift, out) },
        _ => kernels::scalar::pack(x, stride, c, scale, shift, out),
    }
}

/// `sign(scale·x + shift)` of a whole tensor.
pub fn pack(isa: Isa, x: &Tensor, scale: &[f32], shift: &[f32]) -> PackedTensor {
    pack_channels(isa, x, 0, x.c, scale, shift)
}

/// `sign(scale·x + shift)` of channels `c0..c0 + c` of `x`, in parallel over blocks of pixels:
/// a pair's unit packs its channel half straight from the pair's input (`unit::ChannelView`),
/// with no copy of the half, and a 41 MiB activation at the BEV neck's 200 × 200 is not
/// packed on one core while the other waits.
pub fn pack_channels(isa: Isa, x: &Tensor, c0: usize, c: usize, scale: &[f32], shift: &[f32]) -> PackedTensor {
    assert!(c0 + c <= x.c, "pack: channels {c0}..{} of a {}-channel tensor", c0 + c, x.c);
    let mut out = PackedTensor::zeros(x.n, x.h, x.w, c);
    let words = words_for(c);
    if words == 0 || x.pixels() == 0 {
        return out;
    }
    const PIXELS: usize = 512;
    out.data.par_chunks_mut(PIXELS * words).enumerate().for_each(|(i, dst)| {
        let first = i * PIXELS * x.c + c0;
        let pixels = dst.len() / words;
        pack_strided(isa, &x.data[first..first + (pixels - 1) * x.c + c], x.c, c, scale, shift, dst);
    });
    out
}
