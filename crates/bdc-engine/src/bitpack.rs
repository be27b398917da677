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
    debug_assert_eq!(scale.len(), c);
    debug_assert_eq!(shift.len(), c);
    debug_assert_eq!(x.len() / c * words_for(c), out.len());
    match Isa::clamp(isa) {
        // SAFETY: `Isa::clamp` returned a path this CPU supports; `out` holds
        // `words_for(c)` words per row of `x` (asserted above in debug builds, and by every
        // caller's allocation).
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 | Isa::Amx => unsafe { kernels::avx512::pack(x, c, scale, shift, out) },
        // SAFETY: as above, for AVX2.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { kernels::avx2::pack(x, c, scale, shift, out) },
        _ => kernels::scalar::pack(x, c, scale, shift, out),
    }
}

/// `sign(scale·x + shift)` of a whole tensor.
pub fn pack(isa: Isa, x: &Tensor, scale: &[f32], shift: &[f32]) -> PackedTensor {
    let mut out = PackedTensor::zeros(x.n, x.h, x.w, x.c);
    pack_rows(isa, &x.data, x.c, scale, shift, &mut out.data);
    out
}
