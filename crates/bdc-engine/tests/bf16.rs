//! The bf16 float path (the default bf16 kernel: AMX-BF16 products where the CPU has them, f32
//! accumulation) against the f64 direct reference, within bf16's rounding: its own test binary,
//! because the precision is process-wide (`bf16_pairs.rs` runs the AVX512-BF16 kernel).
mod common;
use bdc_engine::fconv::{Bf16Kernel, Precision};

#[test]
fn bf16_convs_match_the_reference_within_bf16_rounding() {
    // Every conv through the bf16 kernels, small ones included (the table keeps convs with
    // few K values in f32 by default: `tests/bf16_choice.rs`); before the table is built.
    std::env::set_var("BDC_ENGINE_BF16_MIN_K", "0");
    if Precision::Bf16.set().is_err() {
        eprintln!("no AMX-BF16 on this CPU: the bf16 path is refused, as it must be");
        assert!(!Precision::Bf16.supported());
        return;
    }
    assert_eq!(Bf16Kernel::current(), if Bf16Kernel::Amx.supported() { Bf16Kernel::Amx } else { Bf16Kernel::Avx512Bf16 });
    common::check_bf16_convs();
    Precision::F32.set().unwrap();
}
