//! The float multiply-add ceiling of this CPU, measured (issue 24: "a target out of physical
//! reach is reported with a measured bound"): register-only loops of independent 512-bit
//! `VFMADD231PS` (f32; 256-bit on a CPU without AVX-512) and `VDPBF16PS` (bf16 pairs), 12 accumulators (more than latency ×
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
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_f32_ymm(n: u64) {
    std::arch::asm!(
        "vxorps ymm0, ymm0, ymm0",
        "vxorps ymm1, ymm1, ymm1",
        "2:",
        "vfmadd231ps ymm2, ymm0, ymm1", "vfmadd231ps ymm3, ymm0, ymm1", "vfmadd231ps ymm4, ymm0, ymm1",
        "vfmadd231ps ymm5, ymm0, ymm1", "vfmadd231ps ymm6, ymm0, ymm1", "vfmadd231ps ymm7, ymm0, ymm1",
        "vfmadd231ps ymm8, ymm0, ymm1", "vfmadd231ps ymm9, ymm0, ymm1", "vfmadd231ps ymm10, ymm0, ymm1",
        "vfmadd231ps ymm11, ymm0, ymm1", "vfmadd231ps ymm12, ymm0, ymm1", "vfmadd231ps ymm13, ymm0, ymm1",
        "dec {n}",
        "jnz 2b",
        n = inout(reg) n => _,
        out("ymm0") _, out("ymm1") _, out("ymm2") _, out("ymm3") _, out("ymm4") _, out("ymm5") _, out("ymm6") _,
        out("ymm7") _, out("ymm8") _, out("ymm9") _, out("ymm10") _, out("ymm11") _, out("ymm12") _, out("ymm13") _,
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

/// The AVX2 binary-dot step of `kernels::avx2` (Muła's nibble table), registers only: per
/// 256 binary MACs one `vpxor`, two `vpand`, one `vpsrlw`, two `vpshufb`, two `vpaddb`; eight
/// independent accumulators (the kernel's 2 pixels × 4 vectors). The ceiling of that kernel's
/// instruction mix on this core, loads and the byte-counter folds left out.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn popcount_lut_ymm(n: u64) {
    macro_rules! step {
        ($acc:literal) => {
            concat!(
                "vpxor ymm8, ymm13, ymm12\n",
                "vpsrlw ymm9, ymm8, 4\n",
                "vpand ymm8, ymm8, ymm14\n",
                "vpand ymm9, ymm9, ymm14\n",
                "vpshufb ymm8, ymm15, ymm8\n",
                "vpshufb ymm9, ymm15, ymm9\n",
                "vpaddb ",
                $acc,
                ", ",
                $acc,
                ", ymm8\n",
                "vpaddb ",
                $acc,
                ", ",
                $acc,
                ", ymm9\n",
            )
        };
    }
    std::arch::asm!(
        "vpxor ymm12, ymm12, ymm12",
        "vpxor ymm13, ymm13, ymm13",
        "vpxor ymm14, ymm14, ymm14",
        "vpxor ymm15, ymm15, ymm15",
        "2:",
        step!("ymm0"), step!("ymm1"), step!("ymm2"), step!("ymm3"),
        step!("ymm4"), step!("ymm5"), step!("ymm6"), step!("ymm7"),
        "dec {n}",
        "jnz 2b",
        n = inout(reg) n => _,
        out("ymm0") _, out("ymm1") _, out("ymm2") _, out("ymm3") _, out("ymm4") _, out("ymm5") _, out("ymm6") _,
        out("ymm7") _, out("ymm8") _, out("ymm9") _, out("ymm12") _, out("ymm13") _, out("ymm14") _, out("ymm15") _,
        options(nostack, nomem),
    );
}

/// The weight-table binary-dot step of `kernels::avx2_tables`, registers only: per position
/// (16 pixels × 8 outputs × 4 bits twice = 1024 binary MACs) eight `vpshufb` of four table
/// registers by two index registers and eight `vpaddb` into eight accumulators (the kernel's
/// 2 groups × 4 channel pairs). The ceiling of that kernel's instruction mix, loads left out.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn weight_tables_ymm(n: u64) {
    macro_rules! pair {
        ($t:literal, $a0:literal, $a1:literal) => {
            concat!(
                "vpshufb ymm14, ",
                $t,
                ", ymm12\n",
                "vpaddb ",
                $a0,
                ", ",
                $a0,
                ", ymm14\n",
                "vpshufb ymm15, ",
                $t,
                ", ymm13\n",
                "vpaddb ",
                $a1,
                ", ",
                $a1,
                ", ymm15\n",
            )
        };
    }
    std::arch::asm!(
        "vpxor ymm8, ymm8, ymm8",
        "vpxor ymm9, ymm9, ymm9",
        "vpxor ymm10, ymm10, ymm10",
        "vpxor ymm11, ymm11, ymm11",
        "vpxor ymm12, ymm12, ymm12",
        "vpxor ymm13, ymm13, ymm13",
        "2:",
        pair!("ymm8", "ymm0", "ymm1"), pair!("ymm9", "ymm2", "ymm3"), pair!("ymm10", "ymm4", "ymm5"), pair!("ymm11", "ymm6", "ymm7"),
        "dec {n}",
        "jnz 2b",
        n = inout(reg) n => _,
        out("ymm0") _, out("ymm1") _, out("ymm2") _, out("ymm3") _, out("ymm4") _, out("ymm5") _, out("ymm6") _,
        out("ymm7") _, out("ymm8") _, out("ymm9") _, out("ymm10") _, out("ymm11") _, out("ymm12") _, out("ymm13") _,
        out("ymm14") _, out("ymm15") _,
        options(nostack, nomem),
    );
}

/// The scalar binary-dot step: `xor`, `popcnt`, `add` per 64 binary MACs, eight independent
/// accumulators, registers only.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "popcnt")]
unsafe fn popcount_scalar(n: u64) {
    macro_rules! step {
        ($acc:literal, $t:literal) => {
            concat!("mov ", $t, ", {w}\n", "xor ", $t, ", {x}\n", "popcnt ", $t, ", ", $t, "\n", "add ", $acc, ", ", $t, "\n")
        };
    }
    std::arch::asm!(
        "2:",
        step!("{a0}", "{t0}"), step!("{a1}", "{t1}"), step!("{a2}", "{t0}"), step!("{a3}", "{t1}"),
        step!("{a0}", "{t0}"), step!("{a1}", "{t1}"), step!("{a2}", "{t0}"), step!("{a3}", "{t1}"),
        "dec {n}",
        "jnz 2b",
        n = inout(reg) n => _,
        w = in(reg) 0x5555_5555_5555_5555u64,
        x = in(reg) 0x0f0f_0f0f_0f0f_0f0fu64,
        a0 = inout(reg) 0u64 => _, a1 = inout(reg) 0u64 => _, a2 = inout(reg) 0u64 => _, a3 = inout(reg) 0u64 => _,
        t0 = out(reg) _, t1 = out(reg) _,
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
            if !(std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")) {
                println!("neither AVX-512 nor AVX2 + FMA on this CPU: nothing measured");
                return;
            }
            // An AVX2-only CPU (Zen 2, Zen 3, Haswell …): the 256-bit FMA is its ceiling.
            for round in 0..rounds {
                let f1 = rate(1, 12 * 8, fma_f32_ymm);
                let fn_ = rate(threads, 12 * 8, fma_f32_ymm);
                println!("round {round}: f32 FMA (AVX2, 256-bit) {f1:.1} G MAC/s on 1 thread, {fn_:.1} on {threads}");
                let l1 = rate(1, 8 * 256, popcount_lut_ymm);
                let ln = rate(threads, 8 * 256, popcount_lut_ymm);
                let t1 = rate(1, 1024, weight_tables_ymm);
                let tn = rate(threads, 1024, weight_tables_ymm);
                let s1 = rate(1, 8 * 64, popcount_scalar);
                let sn = rate(threads, 8 * 64, popcount_scalar);
                println!(
                    "round {round}: binary MACs, nibble-table vpshufb {l1:.0} G/s on 1 thread, {ln:.0} on {threads}; weight tables {t1:.0} on 1, {tn:.0} on {threads}; scalar popcnt {s1:.0} on 1, {sn:.0} on {threads}"
                );
            }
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
