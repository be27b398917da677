//! The float multiply-add ceiling of this CPU, measured (issue 24: "a target out of physical
//! reach is reported with a measured bound"): register-only loops of independent 512-bit
//! `VFMADD231PS` (f32) and `VDPBF16PS` (bf16 pairs), 12 accumulators (more than latency ×
//! throughput on every x86 core we know), on 1 and on N threads at once. A GEMM's MAC rate is
//! compared with this, measured in the same minute (a shared VM's clock swings 1.5×).
//!
//! `cargo run --release -p bdc-engine --example fma_peak -- [threads] [rounds]`
use std::time::Instant;

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fma_f32(n: u64) {
    std::arch::asm!(
        "vxorps zmm0, zmm0, zmm0",
        "vxorps zmm1, zmm1, zmm1",
        "2:",
        "vfmadd231ps zmm2, zmm0, zmm1", "vfmadd231ps zmm3, zmm0, zmm1", "vfmadd231ps zmm4, zmm0, zmm1",
        "vfmadd231ps zmm5, zmm0, zmm1", "vfmadd231ps zmm6, zmm0, zmm1", "vfmadd231ps zmm7, zmm0, zmm1",
        "vfmadd231ps zmm8, zmm0, zmm1", "vfmadd231ps zmm9, zmm0, zmm1", "vfmadd231ps zmm10, zmm0, zmm1",
        "vfmadd231ps zmm11, zmm0, zmm1", "vfmadd231ps zmm12, zmm0, zmm1", "vfmadd231ps zmm13, zmm0, zmm1",
        "dec {n}",
        "jnz 2b",
        n = inout(reg) n => _,
        out("zmm0") _, out("zmm1") _, out("zmm2") _, out("zmm3") _, out("zmm4") _, out("zmm5") _, out("zmm6") _,
        out("zmm7") _, out("zmm8") _, out("zmm9") _, out("zmm10") _, out("zmm11") _, out("zmm12") _, out("zmm13") _,
        options(nostack, nomem),
    );
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn dp_bf16(n: u64) {
    std::arch::asm!(
        "vxorps zmm0, zmm0, zmm0",
        "vxorps zmm1, zmm1, zmm1",
        "2:",
        "vdpbf16ps zmm2, zmm0, zmm1", "vdpbf16ps zmm3, zmm0, zmm1", "vdpbf16ps zmm4, zmm0, zmm1",
        "vdpbf16ps zmm5, zmm0, zmm1", "vdpbf16ps zmm6, zmm0, zmm1", "vdpbf16ps zmm7, zmm0, zmm1",
        "vdpbf16ps zmm8, zmm0, zmm1", "vdpbf16ps zmm9, zmm0, zmm1", "vdpbf16ps zmm10, zmm0, zmm1",
        "vdpbf16ps zmm11, zmm0, zmm1", "vdpbf16ps zmm12, zmm0, zmm1", "vdpbf16ps zmm13, zmm0, zmm1",
        "dec {n}",
        "jnz 2b",
        n = inout(reg) n => _,
        out("zmm0") _, out("zmm1") _, out("zmm2") _, out("zmm3") _, out("zmm4") _, out("zmm5") _, out("zmm6") _,
        out("zmm7") _, out("zmm8") _, out("zmm9") _, out("zmm10") _, out("zmm11") _, out("zmm12") _, out("zmm13") _,
        options(nostack, nomem),
    );
}

/// G MAC/s of `threads` copies of `f` at once (`macs` per iteration).
fn rate(threads: usize, macs: u64, f: unsafe fn(u64)) -> f64 {
    let n = 20_000_000u64;
    let t = Instant::now();
    std::thread::scope(|s| {
        for _ in 0..threads {
            // SAFETY: the caller checked the CPU features of `f`.
            s.spawn(|| unsafe { f(n) });
        }
    });
    (threads as u64 * n * macs) as f64 / t.elapsed().as_secs_f64() / 1e9
}

fn main() {
    let threads: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(2);
    let rounds: usize = std::env::args().nth(2).and_then(|s| s.parse().ok()).unwrap_or(3);
    println!("{}", bdc_engine::cpu::Cpu::get().describe());
    #[cfg(target_arch = "x86_64")]
    {
        if !std::arch::is_x86_feature_detected!("avx512f") {
            println!("no AVX-512 on this CPU: nothing measured");
            return;
        }
        let bf16 = std::arch::is_x86_feature_detected!("avx512bf16");
        for round in 0..rounds {
            let f1 = rate(1, 12 * 16, fma_f32);
            let fn_ = rate(threads, 12 * 16, fma_f32);
            print!("round {round}: f32 FMA {f1:.1} G MAC/s on 1 thread, {fn_:.1} on {threads}");
            if bf16 {
                let b1 = rate(1, 12 * 32, dp_bf16);
                let bn = rate(threads, 12 * 32, dp_bf16);
                print!("; VDPBF16PS {b1:.1} on 1, {bn:.1} on {threads}");
            }
            println!();
        }
    }
}
