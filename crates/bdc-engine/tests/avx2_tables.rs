//! The AVX2 binary conv by weight tables (`kernels::avx2_tables`) against the plain reference,
//! forced on every shape it can run (`bconv::dots_by`), whatever the kernel table's size rule:
//! odd widths (an odd last group of 16 columns, run two rows at a time), heights of 1–3 (rows
//! whose kernel rows fall outside), both strides, 1 × 1 and 3 × 3, channel counts off
//! multiples of 4 and 64, exactly-zero weights, batches; and the activation records of the
//! AVX2 transpose against the portable ones. Where the CPU lacks AVX2 each test says so and
//! checks only what runs without it.
mod common;
use bdc_engine::bconv::{self, BinaryConvWeights};
use bdc_engine::bitpack;
use bdc_engine::kernels::avx2_tables::{self as tables, NibbleImage, RECORD};
use bdc_engine::kernels::table::Avx2Bconv;
use bdc_engine::tensor::Tensor;
use bdc_engine::Isa;
use common::Rng;

fn avx2() -> bool {
    let ok = Isa::Avx2.supported();
    if !ok {
        eprintln!("this CPU has no AVX2 + FMA: the weight-table kernel cannot run here (skipped)");
    }
    ok
}

#[test]
fn weight_tables_match_the_reference_on_odd_shapes() {
    if !avx2() {
        return;
    }
    let mut rng = Rng::new(24);
    let cases = [
        // (n, h, w, ci, co, k, stride)
        (1, 5, 7, 3, 5, 3, 1),
        (1, 1, 1, 17, 9, 3, 1),
        (1, 2, 33, 64, 32, 3, 1),
        (1, 3, 47, 65, 40, 3, 1),
        (2, 6, 17, 130, 33, 3, 1),
        (1, 9, 70, 100, 70, 3, 1),
        (1, 7, 16, 128, 64, 3, 1),
        (1, 8, 49, 200, 31, 3, 2),
        (2, 5, 67, 130, 96, 3, 2),
        (1, 8, 9, 96, 50, 1, 1),
        (1, 9, 35, 67, 64, 1, 2),
        (1, 12, 100, 128, 128, 3, 1),
    ];
    for &(n, h, w, ci, co, k, stride) in &cases {
        let x = Tensor::from_vec(n, h, w, ci, rng.vec(n * h * w * ci));
        let packed = bitpack::pack(Isa::Scalar, &x, &vec![1.0; ci], &vec![0.0; ci]);
        let mut latent = rng.vec(co * ci * k * k);
        // A few exactly-zero weights: the correction pass after the kernel removes them.
        for _ in 0..3 {
            let idx = rng.below(latent.len());
            latent[idx] = 0.0;
        }
        let weights = BinaryConvWeights::from_latent(&latent, co, ci, k);
        let g = weights.geometry(h, w, stride);
        assert!(tables::fits(&g), "{ci} → {co}, k{k} s{stride}: the kernel runs this shape");
        let want = bconv::reference(&packed, &weights, stride);
        let got = bconv::dots_by(Isa::Avx2, Avx2Bconv::WeightTables, &packed, &weights, stride);
        assert_eq!(got, want, "weight tables, {n}×{h}×{w}×{ci} → {co}, k{k} s{stride}");
        let nibbles = bconv::dots_by(Isa::Avx2, Avx2Bconv::Nibbles, &packed, &weights, stride);
        assert_eq!(nibbles, want, "nibble popcount, {n}×{h}×{w}×{ci} → {co}, k{k} s{stride}");
    }
}

#[test]
fn the_largest_counts_still_fit_their_sixteen_bits() {
    if !avx2() {
        return;
    }
    // Every activation and weight −1 against +1 inputs would be one extreme; here all bits
    // differ: activations all −1 (x < 0), weights all +1, so every tap counts ci differing
    // bits and the dot is −(valid taps)·ci.
    let (h, w, ci, co) = (4, 20, 1000, 32);
    let x = Tensor::from_vec(1, h, w, ci, vec![-1.0; h * w * ci]);
    let packed = bitpack::pack(Isa::Scalar, &x, &vec![1.0; ci], &vec![0.0; ci]);
    let weights = BinaryConvWeights::from_latent(&vec![0.5; co * ci * 9], co, ci, 3);
    let got = bconv::dots_by(Isa::Avx2, Avx2Bconv::WeightTables, &packed, &weights, 1);
    assert_eq!(got, bconv::reference(&packed, &weights, 1));
    // The interior pixel (1, 1) has all 9 taps inside: 9·1000 bits, all differing.
    assert_eq!(got[(w + 1) * co], -9000);
}

#[test]
fn the_kernel_takes_the_shapes_it_can_count() {
    let geom = |ci: usize, k: usize, stride: usize, h: usize| {
        BinaryConvWeights::from_signs(&vec![false; 32 * ci * k * k], vec![1.0; 32], 32, ci, k).geometry(h, h, stride)
    };
    // 16-bit counts: k²·ci ≤ 65 535.
    assert!(tables::fits(&geom(7281, 3, 1, 4)));
    assert!(!tables::fits(&geom(7282, 3, 1, 4)));
    // Register tiles for 1 × 1 and 3 × 3 only.
    assert!(tables::fits(&geom(64, 1, 1, 4)));
    assert!(!tables::fits(&geom(64, 5, 1, 8)));
    // The size rule: large stride-1 convs only (measured on Zen 3, see `pays`).
    assert!(tables::pays(&geom(512, 3, 1, 100), 1, 4096));
    assert!(!tables::pays(&geom(512, 3, 1, 25), 1, 4096));
    assert!(tables::pays(&geom(512, 3, 1, 25), 7, 4096), "six cameras' worth of pixels");
    assert!(!tables::pays(&geom(128, 3, 2, 200), 1, 4096));
    // Tables above 16 MiB stay with the nibble kernel where the table chooses (a 1024 → 1024
    // 3 × 3's are 38 MB), not where every fitting conv is asked for (`min_pixels` 0).
    let wide = |c: usize, h: usize| BinaryConvWeights::from_signs(&vec![false; c * c * 9], vec![1.0; c], c, c, 3).geometry(h, h, 1);
    assert_eq!(tables::table_bytes(&wide(1024, 8)), 1024 * 9 * 256 * 16);
    assert!(tables::table_bytes(&wide(512, 8)) <= tables::MAX_TABLE_BYTES);
    assert!(tables::pays(&wide(512, 100), 1, 4096), "512 → 512: 9.4 MB of tables");
    assert!(!tables::pays(&wide(1024, 100), 1, 4096), "1024 → 1024: 38 MB of tables");
    assert!(tables::pays(&wide(1024, 100), 1, 0), "every fitting conv when asked");
}

#[test]
#[cfg(target_arch = "x86_64")]
fn the_avx2_records_are_the_portable_ones() {
    if !avx2() {
        return;
    }
    let mut rng = Rng::new(3);
    for &(ci, outside) in &[(4usize, 0usize), (17, 5), (64, 32), (100, 1), (130, 0), (256, 12)] {
        let words = ci.div_ceil(64);
        let positions = ci.div_ceil(4);
        let pixels: Vec<Vec<u64>> = (0..RECORD)
            .map(|_| {
                (0..words)
                    .map(|j| {
                        let bits = rng.next_u64();
                        // Bits past `ci` are clear, as the packing leaves them.
                        let valid = (ci - 64 * j).min(64);
                        if valid == 64 {
                            bits
                        } else {
                            bits & ((1u64 << valid) - 1)
                        }
                    })
                    .collect()
            })
            .collect();
        // The last `outside` columns are outside the image.
        let column = |b: usize| (b < RECORD - outside).then(|| pixels[b].as_slice());
        let mut want = vec![0u8; positions * RECORD];
        tables::records_portable(column, positions, &mut want);
        let mut got = vec![0u8; positions * RECORD];
        // SAFETY: AVX2 was checked above.
        unsafe { tables::records_avx2(column, words, positions, &mut got) };
        assert_eq!(got, want, "{ci} channels, {outside} columns outside");
        assert!(want[RECORD - outside..RECORD].iter().all(|&b| b == 0x80), "an outside column counts no bits");
        assert!(NibbleImage::default().data().is_empty());
    }
}

#[test]
fn the_kernel_table_chooses_the_weight_tables_on_avx2() {
    if !avx2() {
        return;
    }
    let row = Isa::Avx2.kernels();
    match std::env::var("BDC_ENGINE_BCONV").as_deref() {
        Ok("nibbles" | "nibble") => assert_eq!(row.avx2_bconv, Avx2Bconv::Nibbles),
        _ => assert_eq!(row.avx2_bconv, Avx2Bconv::WeightTables),
    }
    assert!(row.describe().contains("binary convs by"), "{}", row.describe());
}
