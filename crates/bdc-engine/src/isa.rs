//! Which instruction set the kernels use, chosen at run time (ARCHITECTURE.md "Engine layout").
//!
//! `BDC_ENGINE_ISA=scalar|avx2|avx512|amx` forces a path (tests and benchmarks run every path
//! side by side). A user's request goes through [`Isa::require`]: an unknown name or a path
//! this CPU lacks is an error, not a silent fallback (an `--isa amx` figure on a CPU without
//! AMX was once an AVX-512 one). Inside the library every kernel still clamps the path it is
//! given to what the CPU has, so no call can execute an illegal instruction.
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

    /// The kernel table's row of this path on this CPU (`kernels::table`), built once.
    pub fn kernels(self) -> &'static crate::kernels::table::Kernels {
        crate::kernels::table::Kernels::for_isa(self)
    }

    /// `isa` if the CPU has it, else the best it has below.
    pub fn clamp(isa: Isa) -> Isa {
        Isa::available().into_iter().rfind(|&i| i <= isa).unwrap_or(Isa::Scalar)
    }

    /// A path a user asked for (`what` names where: `--isa`, `BDC_ENGINE_ISA=`): an unknown
    /// name, or a path this CPU cannot run, is an error naming what the CPU can run.
    pub fn require(what: &str, value: &str) -> Result<Isa, String> {
        let isa = Isa::parse(value).ok_or_else(|| format!("{what}{value}: expected scalar, avx2, avx512 or amx"))?;
        if !isa.supported() {
            let can: Vec<&str> = Isa::available().iter().map(|i| i.name()).collect();
            return Err(format!("{what}{value}: this CPU cannot run the {isa} path (it can run {})", can.join(", ")));
        }
        Ok(isa)
    }

    /// `BDC_ENGINE_ISA`, checked as [`Isa::require`] checks; `None` when unset or empty.
    pub fn from_env() -> Result<Option<Isa>, String> {
        match std::env::var("BDC_ENGINE_ISA") {
            Ok(v) if !v.trim().is_empty() => Isa::require("BDC_ENGINE_ISA=", &v).map(Some),
            Ok(_) | Err(std::env::VarError::NotPresent) => Ok(None),
            Err(std::env::VarError::NotUnicode(v)) => Err(format!("BDC_ENGINE_ISA={v:?}: not text")),
        }
    }

    /// The process-wide default: `BDC_ENGINE_ISA` if set (the command checks it with
    /// [`Isa::from_env`] before anything runs), else the best path.
    pub fn current() -> Isa {
        static CURRENT: OnceLock<Isa> = OnceLock::new();
        *CURRENT.get_or_init(|| match Isa::from_env() {
            Ok(Some(forced)) => forced,
            _ => Isa::best(),
        })
    }
}

impl std::fmt::Display for Isa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}
