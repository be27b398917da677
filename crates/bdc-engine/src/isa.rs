//! Which instruction set the kernels use, chosen at run time (ARCHITECTURE.md "Engine layout").
//!
//! `BDC_ENGINE_ISA=scalar|avx2|avx512|amx` forces a path (tests and benchmarks run every path
//! side by side); asking for one the CPU lacks falls back to the best it has, so a forced
//! path can never execute an illegal instruction.
use std::sync::OnceLock;

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Isa {
    /// Portable Rust: `u64::count_ones`, plain f32 loops. Also what ARM builds run.
    Scalar,
    /// AVX2 + FMA: nibble-table popcount (`vpshufb`), 8-wide FMA.
    Avx2,
    /// AVX-512 F/BW + VPOPCNTDQ: 8 × 64-bit popcounts per instruction, 16-wide FMA.
    Avx512,
    /// AVX-512 as above, with the binary convs as AMX-INT8 tile products of ±1 int8 values
    /// (exact, bit-identical to the other paths).
    Amx,
}

impl Isa {
    pub fn name(self) -> &'static str {
        match self {
            Isa::Scalar => "scalar",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
            Isa::Amx => "amx",
        }
    }

    pub fn parse(s: &str) -> Option<Isa> {
        match s.trim().to_ascii_lowercase().as_str() {
            "scalar" | "generic" => Some(Isa::Scalar),
            "avx2" => Some(Isa::Avx2),
            "avx512" | "avx-512" | "avx512vpopcntdq" => Some(Isa::Avx512),
            "amx" | "amx-int8" => Some(Isa::Amx),
            _ => None,
        }
    }

    /// Whether this CPU can run the path.
    pub fn supported(self) -> bool {
        match self {
            Isa::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma"),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => {
                std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512bw")
                    && std::arch::is_x86_feature_detected!("avx512vpopcntdq")
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Amx => Isa::Avx512.supported() && crate::kernels::amx::detect(),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// Every path this CPU can run, slowest first.
    pub fn available() -> Vec<Isa> {
        [Isa::Scalar, Isa::Avx2, Isa::Avx512, Isa::Amx].into_iter().filter(|i| i.supported()).collect()
    }

    /// Whether the path's float and packing kernels are the AVX-512 ones (AMX changes only the
    /// binary conv).
    pub fn has_avx512(self) -> bool {
        matches!(self, Isa::Avx512 | Isa::Amx)
    }

    /// The fastest supported path: AVX-512 where the CPU also has AMX, because the AMX binary
    /// conv measured no faster than the VPOPCNTDQ one on this machine class (BENCHMARKS.md;
    /// `kernels::amx`). `BDC_ENGINE_ISA=amx` or `--isa amx` still selects it.
    pub fn best() -> Isa {
        let available = Isa::available();
        if available.contains(&Isa::Avx512) {
            Isa::Avx512
        } else {
            *available.last().unwrap_or(&Isa::Scalar)
        }
    }

    /// `isa` if the CPU has it, else the best it has below.
    pub fn clamp(isa: Isa) -> Isa {
        Isa::available().into_iter().rfind(|&i| i <= isa).unwrap_or(Isa::Scalar)
    }

    /// The process-wide default: `BDC_ENGINE_ISA` if set, else the best path.
    pub fn current() -> Isa {
        static CURRENT: OnceLock<Isa> = OnceLock::new();
        *CURRENT.get_or_init(|| match std::env::var("BDC_ENGINE_ISA").ok().as_deref().and_then(Isa::parse) {
            Some(forced) => Isa::clamp(forced),
            None => Isa::best(),
        })
    }
}

impl std::fmt::Display for Isa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}
