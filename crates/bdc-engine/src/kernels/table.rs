//! The kernel table (issue 24, item 1; tract-linalg's `Ops`, BLIS's per-microarchitecture
//! configs): for each instruction-set path this CPU can run, which float GEMM, which bf16
//! GEMM and which blocking the float convs use, filled once per process from CPUID
//! ([`crate::cpu::Cpu`]) and looked up by the path, never re-detected per call.
//!
//! The path is the user's choice (`--isa`, `BDC_ENGINE_ISA`), and it now forces the float
//! kernels too: `avx2` runs the AVX2 + FMA GEMM even on an AVX-512 CPU, so an `avx2` figure is
//! what an AVX2-only CPU gets; `scalar` runs the portable GEMM (no SIMD intrinsics). Every
//! f32 GEMM rounds as `fma(a_k, w_k, …)` in k order (the portable one through `f32::mul_add`,
//! exact on any CPU), so the f32 outputs of every path stay bit-identical.
use crate::cpu::{Cpu, Uarch};
use crate::isa::Isa;
use crate::sign_lut::SignLutKernel;
use crate::winograd::Tile;
use std::sync::OnceLock;

/// Which f32 GEMM kernel (`kernels::sgemm`) runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SgemmKernel {
    /// Plain Rust, `f32::mul_add` per product, no SIMD intrinsics (what a CPU without AVX2
    /// or an ARM build runs); on x86 built with the FMA instruction where the CPU has it, as
    /// without it each product is a libm call.
    Portable,
    /// The 6 × 16 AVX2 + FMA register tile with its `asm!` inner loop.
    Avx2Fma,
    /// The 14 × 32 AVX-512 register tile with its `asm!` inner loop.
    Avx512,
}

impl SgemmKernel {
    pub fn name(self) -> &'static str {
        match self {
            SgemmKernel::Portable => "portable",
            SgemmKernel::Avx2Fma => "avx2-fma",
            SgemmKernel::Avx512 => "avx512",
        }
    }
}

/// Which kernel counts the binary convs' differing bits on the AVX2 path (`crate::bconv`;
/// the scalar path runs `kernels::scalar`, the AVX-512 paths `vpopcntq` or AMX).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Avx2Bconv {
    /// The nibble-table popcount of each XOR (`kernels::avx2`, Muła's method): eight vector
    /// operations per 256 binary MACs.
    Nibbles,
    /// `vpshufb` with the weights as tables and 16 pixels as indices
    /// (`kernels::avx2_tables`): four per 256. Measured on Zen 3, whose two shuffle pipes
    /// beside four vector ALUs leave the nibble method bound by its operation count
    /// (BENCHMARKS.md, issue 24, eighth step); on a CPU with one shuffle port both methods
    /// issue the same `vpshufb`s per MAC, and this one fewer other operations.
    WeightTables,
}

impl Avx2Bconv {
    pub fn name(self) -> &'static str {
        match self {
            Avx2Bconv::Nibbles => "nibble popcount",
            Avx2Bconv::WeightTables => "weight tables",
        }
    }
}

/// Cache blocking of the float GEMMs, per microarchitecture.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Blocking {
    /// K per block of the f32 GEMM: a `kc × 32` f32 weight-panel slice stays in L1d while
    /// the row tiles stream past it.
    pub f32_kc: usize,
    /// K pairs per block of the AVX512-BF16 GEMM (a `kc2 × 32 × 2` bf16 slice, same bytes
    /// per K pair as f32 per K).
    pub bf16_kc2: usize,
    /// Output pixels per GEMM task at most (a multiple of the 14-row register tile): one
    /// task's im2col rows times a K block stay in L2.
    pub tile_rows: usize,
    /// Output tiles per Winograd block (`crate::winograd`): one transformed value's
    /// `tiles × ci` inputs and `tiles × co` products stay in L2 while its weight panels pass.
    pub winograd_tiles: usize,
    /// Under `--precision bf16` on the AVX512-BF16 kernel, a conv runs bf16 only with at least
    /// this many K values (`k·k·ci`) per output; below, f32 (`fconv::runs_bf16`). Measured on
    /// Zen 5 (`sgemm_probe convs [bf16]`, BENCHMARKS.md "Issue 24, fifth step"): a 1 × 1 over 64
    /// channels 92 G MAC/s in bf16 against 175 in f32, over 256 channels 309 against 163.
    pub bf16_min_k: usize,
    /// … and a 3 × 3 that f32 would run by Winograd runs bf16 only from this many input
    /// channels (64 → 64 at 64 × 176: bf16 im2col 140 G MAC/s against Winograd's 196; 256 → 256:
    /// 248 against 199).
    pub bf16_min_winograd_ci: usize,
    /// The AVX2 binary convs run by weight tables only with at least this many output pixels
    /// over a run's images (`kernels::avx2_tables::pays`, which also caps their tables at 16
    /// MiB). 8192: the BEV part's 100 × 100 and 200 × 200 convs, not the image neck's six
    /// 16 × 44 cameras (4224 pixels), although their 256- and 512-channel convs gain
    /// 1.13–1.28× (`tables_probe`, Zen 3): run there, the tables' pooled scratch, made during
    /// the image branch, raised a BDC-T frame's peak memory from 450–454 to 487 MiB
    /// (`bench-peak`, twice each; issue 24's target is 480), by where it sits in the heap.
    /// `BDC_ENGINE_TABLES_MIN_PIXELS=0` runs every conv it can by tables (the tests of the
    /// kernel on small shapes).
    pub tables_min_pixels: usize,
}

impl Blocking {
    /// The blocking for a CPU: measured values for the classes we ran on (Sapphire Rapids,
    /// Zen 4: 256), else derived from the L1d size (a weight slice of at most half of it; 32 KiB
    /// L1d cores take 128, 48 KiB ones 192, none below 64 or above 256).
    pub fn for_cpu(cpu: &Cpu) -> Blocking {
        let from_l1 = |l1d: usize| {
            let l1d = if l1d == 0 { 32 * 1024 } else { l1d };
            // Bytes per K of one 32-channel f32 panel: 128.
            ((l1d / 2 / 128) / 32 * 32).clamp(64, 256)
        };
        let kc = match cpu.uarch {
            // Measured: on the shared Sapphire Rapids VM (BENCHMARKS.md, issue 11), and on the
            // 2-core Zen 4 VM (issue 24: 256 against 128, side by side, twice: the BEV parts
            // 2–4 % faster, ResNet-50 within the run-to-run spread). Zen 4's 32 KiB L1d then
            // holds nothing but the 32 KiB weight slice; the A rows arrive by broadcast
            // loads from L2, which its load pipes hide.
            Uarch::SapphireRapids | Uarch::Zen4 => 256,
            _ => from_l1(cpu.l1d),
        };
        // `BDC_ENGINE_BF16_MIN_K=0` runs every conv bf16 (the tests of the bf16 kernels on
        // small shapes), read once when the row is built.
        let bf16_min_k = std::env::var("BDC_ENGINE_BF16_MIN_K").ok().and_then(|v| v.trim().parse().ok()).unwrap_or(256);
        let bf16_min_winograd_ci = if bf16_min_k == 0 { 0 } else { 128 };
        let tables_min_pixels = std::env::var("BDC_ENGINE_TABLES_MIN_PIXELS").ok().and_then(|v| v.trim().parse().ok()).unwrap_or(8192);
        Blocking { f32_kc: kc, bf16_kc2: kc, tile_rows: 252, winograd_tiles: 64, bf16_min_k, bf16_min_winograd_ci, tables_min_pixels }
    }
}

/// The kernels one path runs on this CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Kernels {
    /// The binary-conv, output-step and packing path (`bconv`, `output`, `bitpack`).
    pub isa: Isa,
    pub sgemm: SgemmKernel,
    /// Whether this path can run the bf16 precision (it needs AVX-512 for the rounding and
    /// AVX512-BF16 or AMX-BF16 for the products; which of the two is `fconv::Bf16Kernel`).
    pub bf16: bool,
    pub blocking: Blocking,
    /// The Winograd transform the f32 3 × 3, stride-1 convs run (`crate::winograd`), or
    /// none (im2col + GEMM). `BDC_ENGINE_WINOGRAD=off|f2|f4` overrides it, read once when
    /// the row is built (to measure one against the other).
    pub winograd: Option<Tile>,
    /// The kernel of the binary-weight 1 × 1s on real activations (`crate::sign_lut`), or none
    /// (their GEMM). Every path runs lookups, so that their f32 outputs stay bit-identical:
    /// the portable loops on `scalar`, the AVX2 kernel on the others.
    /// `BDC_ENGINE_SIGN_LUT=off` runs the GEMM instead (to measure one against the other),
    /// read once when the row is built.
    pub sign_lut: Option<SignLutKernel>,
    /// The AVX2 binary conv (`Avx2Bconv`); only the `avx2` path reads it.
    /// `BDC_ENGINE_BCONV=nibbles|tables` overrides it, read once when the row is built.
    pub avx2_bconv: Avx2Bconv,
    pub cpu: &'static Cpu,
}

impl Kernels {
    /// The table row of `isa` (clamped to what the CPU has), built once per process. Called
    /// per conv, so the lookup is an index and an atomic load: the clamp (a feature probe
    /// and a list) runs once, when the row is built.
    pub fn for_isa(isa: Isa) -> &'static Kernels {
        static TABLE: [OnceLock<Kernels>; 4] = [OnceLock::new(), OnceLock::new(), OnceLock::new(), OnceLock::new()];
        let slot = match isa {
            Isa::Scalar => 0,
            Isa::Avx2 => 1,
            Isa::Avx512 => 2,
            Isa::Amx => 3,
        };
        TABLE[slot].get_or_init(|| Kernels::build(Isa::clamp(isa), Cpu::get()))
    }

    fn build(isa: Isa, cpu: &'static Cpu) -> Kernels {
        let sgemm = match isa {
            Isa::Scalar => SgemmKernel::Portable,
            Isa::Avx2 => SgemmKernel::Avx2Fma,
            Isa::Avx512 | Isa::Amx => SgemmKernel::Avx512,
        };
        let bf16 = isa.has_avx512() && crate::fconv::Precision::Bf16.supported();
        let winograd = match std::env::var("BDC_ENGINE_WINOGRAD").ok().map(|v| v.trim().to_ascii_lowercase()).as_deref() {
            Some("off" | "0" | "none") => None,
            Some("f2") => Some(Tile::F2),
            Some("f4") => Some(Tile::F4),
            _ => Some(Tile::F2),
        };
        let sign_lut = match std::env::var("BDC_ENGINE_SIGN_LUT").ok().map(|v| v.trim().to_ascii_lowercase()).as_deref() {
            Some("off" | "0" | "none") => None,
            _ => Some(match isa {
                Isa::Scalar => SignLutKernel::Portable,
                Isa::Avx2 | Isa::Avx512 | Isa::Amx => SignLutKernel::Avx2,
            }),
        };
        let avx2_bconv = match std::env::var("BDC_ENGINE_BCONV").ok().map(|v| v.trim().to_ascii_lowercase()).as_deref() {
            Some("nibbles" | "nibble") => Avx2Bconv::Nibbles,
            _ => Avx2Bconv::WeightTables,
        };
        Kernels { isa, sgemm, bf16, blocking: Blocking::for_cpu(cpu), winograd, sign_lut, avx2_bconv, cpu }
    }

    /// One line for logs and benchmark records (the CPU itself: [`Cpu::describe`]).
    pub fn describe(&self) -> String {
        format!(
            "{} path: f32 GEMM {}, 3x3 convs {}, binary-weight 1x1s {},{} bf16 {} (from K {}, Winograd 3x3s from {} channels), K blocks of {} (f32) / {} pairs (bf16), tiles of up to {} pixels ({} blocking)",
            self.isa,
            self.sgemm.name(),
            self.winograd.map_or("im2col", |t| t.name()),
            self.sign_lut.map_or("GEMM", |l| l.name()),
            if self.isa == Isa::Avx2 { format!(" binary convs by {},", self.avx2_bconv.name()) } else { String::new() },
            if self.bf16 { crate::fconv::Bf16Kernel::current().name() } else { "unavailable" },
            self.blocking.bf16_min_k,
            self.blocking.bf16_min_winograd_ci,
            self.blocking.f32_kc,
            self.blocking.bf16_kc2,
            self.blocking.tile_rows,
            self.cpu.uarch.name()
        )
    }
}
