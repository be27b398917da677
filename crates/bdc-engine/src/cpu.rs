//! What the CPU is, read once from CPUID (issue 24, item 1): vendor, family and model, the
//! brand string, the data-cache sizes, and the microarchitecture class the kernel table
//! (`kernels::table`) picks its blocking from. `bench` prints the brand beside every figure.
//!
//! Why CPUID and not `/proc/cpuinfo`: it is the same on every OS, needs no parsing of a
//! kernel's text format, and gives the cache sizes per level (leaf 4 on Intel, 0x8000_001D on
//! AMD) that the blocking depends on (Zen 4's 32 KiB L1d against Sapphire Rapids' 48 KiB).
use std::sync::OnceLock;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Vendor {
    Intel,
    Amd,
    Other,
}

/// The microarchitecture classes the kernel table has blocking for. A CPU not named here
/// gets [`Uarch::Other`], whose blocking is derived from its cache sizes alone.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Uarch {
    /// AMD family 0x17, models 0x30–0x3F, 0x47, 0x60–0x7F, 0x84, 0x90–0xAF (Rome, Renoir,
    /// Matisse, Lucienne, Van Gogh, Mendocino): AVX2 only, two 256-bit FMA pipes, 32 KiB L1d,
    /// 512 KiB L2.
    Zen2,
    /// AMD family 0x19, models 0x00–0x0F and 0x20–0x5F: AVX2 only, 32 KiB L1d.
    Zen3,
    /// AMD family 0x19, models 0x10–0x1F, 0x60–0x7F, 0xA0–0xAF: AVX-512 on 256-bit units
    /// (one 512-bit FMA per cycle), `VDPBF16PS`, 32 KiB L1d, 1 MiB L2.
    Zen4,
    /// AMD family 0x1A: full-width AVX-512, 48 KiB L1d.
    Zen5,
    /// Intel Sapphire / Emerald / Granite Rapids: AVX-512, AMX, 48 KiB L1d, 2 MiB L2.
    SapphireRapids,
    /// Other Intel server cores with AVX-512 (Skylake-X, Cascade / Cooper / Ice Lake).
    IntelAvx512,
    Other,
}

impl Uarch {
    pub fn name(self) -> &'static str {
        match self {
            Uarch::Zen2 => "zen2",
            Uarch::Zen3 => "zen3",
            Uarch::Zen4 => "zen4",
            Uarch::Zen5 => "zen5",
            Uarch::SapphireRapids => "sapphire-rapids",
            Uarch::IntelAvx512 => "intel-avx512",
            Uarch::Other => "other",
        }
    }

    /// From CPUID's vendor and display family / model.
    pub fn classify(vendor: Vendor, family: u32, model: u32) -> Uarch {
        match (vendor, family) {
            (Vendor::Amd, 0x17) => match model {
                0x30..=0x3F | 0x47 | 0x60..=0x7F | 0x84 | 0x90..=0xAF => Uarch::Zen2,
                _ => Uarch::Other,
            },
            (Vendor::Amd, 0x19) => match model {
                0x10..=0x1F | 0x60..=0x7F | 0xA0..=0xAF => Uarch::Zen4,
                _ => Uarch::Zen3,
            },
            (Vendor::Amd, 0x1A) => Uarch::Zen5,
            (Vendor::Intel, 6) => match model {
                0x8F | 0xCF | 0xAD | 0xAE => Uarch::SapphireRapids,
                0x55 | 0x6A | 0x6C | 0x7D | 0x7E | 0x8C | 0x8D | 0xA7 => Uarch::IntelAvx512,
                _ => Uarch::Other,
            },
            _ => Uarch::Other,
        }
    }
}

/// The CPU this process runs on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Cpu {
    pub vendor: Vendor,
    /// Display family and model (base + extended, as the vendors' manuals define them).
    pub family: u32,
    pub model: u32,
    /// The brand string (`AMD EPYC 9R14 96-Core Processor`); empty where CPUID has none.
    pub brand: String,
    /// Data-cache bytes per core: L1d, L2; L3 as reported (shared).
    pub l1d: usize,
    pub l2: usize,
    pub l3: usize,
    pub uarch: Uarch,
}

impl Cpu {
    /// The CPU, read once per process.
    pub fn get() -> &'static Cpu {
        static CPU: OnceLock<Cpu> = OnceLock::new();
        CPU.get_or_init(Cpu::read)
    }

    /// A line for benchmark records: brand, class, family/model, caches.
    pub fn describe(&self) -> String {
        let brand = if self.brand.is_empty() { "unknown CPU" } else { &self.brand };
        format!(
            "{brand} ({}, family {:#x} model {:#x}, L1d {} KiB, L2 {} KiB, L3 {} MiB)",
            self.uarch.name(),
            self.family,
            self.model,
            self.l1d / 1024,
            self.l2 / 1024,
            self.l3 / (1024 * 1024)
        )
    }

    #[cfg(target_arch = "x86_64")]
    fn read() -> Cpu {
        use std::arch::x86_64::__cpuid_count;
        // SAFETY: CPUID exists on every x86-64 CPU; leaves above the reported maximum are
        // not queried.
        let leaf = |l: u32, s: u32| __cpuid_count(l, s);
        let l0 = leaf(0, 0);
        let mut v = [0u8; 12];
        v[..4].copy_from_slice(&l0.ebx.to_le_bytes());
        v[4..8].copy_from_slice(&l0.edx.to_le_bytes());
        v[8..].copy_from_slice(&l0.ecx.to_le_bytes());
        let vendor = match &v {
            b"GenuineIntel" => Vendor::Intel,
            b"AuthenticAMD" => Vendor::Amd,
            _ => Vendor::Other,
        };
        let l1 = leaf(1, 0);
        let base_family = (l1.eax >> 8) & 0xF;
        let base_model = (l1.eax >> 4) & 0xF;
        let family = if base_family == 0xF { base_family + ((l1.eax >> 20) & 0xFF) } else { base_family };
        let model = if base_family == 0xF || base_family == 6 { base_model | (((l1.eax >> 16) & 0xF) << 4) } else { base_model };
        let max_ext = leaf(0x8000_0000, 0).eax;
        let mut brand = String::new();
        if max_ext >= 0x8000_0004 {
            let mut b = Vec::with_capacity(48);
            for l in 0x8000_0002..=0x8000_0004u32 {
                let r = leaf(l, 0);
                for w in [r.eax, r.ebx, r.ecx, r.edx] {
                    b.extend_from_slice(&w.to_le_bytes());
                }
            }
            brand = String::from_utf8_lossy(&b).trim_matches(char::from(0)).trim().to_string();
        }
        // Deterministic cache parameters: leaf 4 (Intel), 0x8000_001D (AMD with TOPOEXT);
        // same register layout.
        let cache_leaf = match vendor {
            Vendor::Amd if max_ext >= 0x8000_001D => Some(0x8000_001D),
            Vendor::Intel if l0.eax >= 4 => Some(4),
            _ => None,
        };
        let (mut l1d, mut l2, mut l3) = (0, 0, 0);
        if let Some(cl) = cache_leaf {
            for sub in 0..16 {
                let r = leaf(cl, sub);
                let kind = r.eax & 0x1F;
                if kind == 0 {
                    break;
                }
                let level = (r.eax >> 5) & 0x7;
                let ways = ((r.ebx >> 22) & 0x3FF) as usize + 1;
                let parts = ((r.ebx >> 12) & 0x3FF) as usize + 1;
                let line = (r.ebx & 0xFFF) as usize + 1;
                let sets = r.ecx as usize + 1;
                let bytes = ways * parts * line * sets;
                match (level, kind) {
                    (1, 1) | (1, 3) => l1d = bytes,
                    (2, _) => l2 = bytes,
                    (3, _) => l3 = bytes,
                    _ => {}
                }
            }
        }
        Cpu { vendor, family, model, brand, l1d, l2, l3, uarch: Uarch::classify(vendor, family, model) }
    }

    #[cfg(not(target_arch = "x86_64"))]
    fn read() -> Cpu {
        Cpu { vendor: Vendor::Other, family: 0, model: 0, brand: String::new(), l1d: 0, l2: 0, l3: 0, uarch: Uarch::Other }
    }
}
