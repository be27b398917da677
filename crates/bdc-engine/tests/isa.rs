//! The instruction-set detection against the kernel's own report (`/proc/cpuinfo`), read
//! independently of `std::arch`'s CPUID probe: where the CPU reports AVX2 + FMA, AVX-512
//! (F, BW, VPOPCNTDQ) or AMX (tile + int8), `Isa::available()` must list the path, so that a
//! broken `detect()` cannot pass every test by running only the scalar path; and a path the
//! CPU lacks is refused when a user asks for it by name.
use bdc_engine::Isa;

fn cpu_flags() -> Option<std::collections::HashSet<String>> {
    let text = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("flags"))?;
    Some(line.split(':').nth(1)?.split_whitespace().map(str::to_string).collect())
}

#[test]
fn every_path_the_cpu_reports_is_available() {
    let Some(flags) = cpu_flags() else {
        eprintln!("skipped: no /proc/cpuinfo flags on this system");
        return;
    };
    let has = |names: &[&str]| names.iter().all(|n| flags.contains(*n));
    let expect = [
        (Isa::Avx2, has(&["avx2", "fma"])),
        (Isa::Avx512, has(&["avx512f", "avx512bw", "avx512_vpopcntdq"])),
        (Isa::Amx, has(&["avx512f", "avx512bw", "avx512_vpopcntdq", "amx_tile", "amx_int8"])),
    ];
    let available = Isa::available();
    eprintln!("paths on this CPU: {available:?}");
    assert!(available.contains(&Isa::Scalar));
    for (isa, reported) in expect {
        assert_eq!(available.contains(&isa), reported, "{isa}: /proc/cpuinfo says {reported}, Isa::available() {available:?}");
        // Asked for by name: granted exactly when the CPU has it.
        let asked = Isa::require("--isa ", isa.name());
        assert_eq!(asked.is_ok(), reported, "{asked:?}");
        if let Err(e) = asked {
            assert!(e.contains("this CPU cannot run"), "{e}");
        }
    }
    assert!(Isa::require("--isa ", "avx9000").unwrap_err().contains("expected scalar, avx2, avx512 or amx"));
}

/// `/proc/cpuinfo`'s first `key : value` line for `key`.
fn cpuinfo(key: &str) -> Option<String> {
    let text = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    let line = text.lines().find(|l| l.split(':').next().is_some_and(|k| k.trim() == key))?;
    Some(line.split_once(':')?.1.trim().to_string())
}

/// CPUID as `cpu::Cpu` reads it against the kernel's report of the same CPU: vendor, family,
/// model, brand; and the data caches the blocking depends on are found on an x86 CPU.
#[test]
fn the_cpu_is_read_as_the_kernel_reports_it() {
    use bdc_engine::cpu::{Cpu, Vendor};
    let cpu = Cpu::get();
    eprintln!("{}", cpu.describe());
    let (Some(vendor), Some(family), Some(model)) = (cpuinfo("vendor_id"), cpuinfo("cpu family"), cpuinfo("model")) else {
        eprintln!("skipped: no x86 /proc/cpuinfo on this system");
        return;
    };
    let want_vendor = match vendor.as_str() {
        "GenuineIntel" => Vendor::Intel,
        "AuthenticAMD" => Vendor::Amd,
        _ => Vendor::Other,
    };
    assert_eq!(cpu.vendor, want_vendor);
    assert_eq!(cpu.family.to_string(), family, "display family");
    assert_eq!(cpu.model.to_string(), model, "display model");
    if let Some(name) = cpuinfo("model name") {
        let words = |s: &str| s.split_whitespace().collect::<Vec<_>>().join(" ");
        assert_eq!(words(&cpu.brand), words(&name), "brand string");
    }
    if want_vendor != Vendor::Other {
        assert!(cpu.l1d >= 16 * 1024 && cpu.l1d <= 256 * 1024, "L1d {} bytes", cpu.l1d);
        assert!(cpu.l2 >= cpu.l1d, "L2 {} below L1d {}", cpu.l2, cpu.l1d);
    }
}

/// The microarchitecture classes and their blocking: the CPUs the kernel table names, and the
/// rule for the others (a weight slice of half the L1d).
#[test]
fn microarchitectures_and_their_blocking() {
    use bdc_engine::cpu::{Cpu, Uarch, Vendor};
    use bdc_engine::kernels::table::Blocking;
    for (vendor, family, model, want) in [
        (Vendor::Amd, 0x17, 0x31, Uarch::Zen2),
        (Vendor::Amd, 0x17, 0x71, Uarch::Zen2),
        (Vendor::Amd, 0x17, 0x01, Uarch::Other),
        (Vendor::Amd, 0x19, 0x11, Uarch::Zen4),
        (Vendor::Amd, 0x19, 0x61, Uarch::Zen4),
        (Vendor::Amd, 0x19, 0x01, Uarch::Zen3),
        (Vendor::Amd, 0x19, 0x21, Uarch::Zen3),
        (Vendor::Amd, 0x1A, 0x02, Uarch::Zen5),
        (Vendor::Intel, 6, 0x8F, Uarch::SapphireRapids),
        (Vendor::Intel, 6, 0xCF, Uarch::SapphireRapids),
        (Vendor::Intel, 6, 0x6A, Uarch::IntelAvx512),
        (Vendor::Intel, 6, 0x9A, Uarch::Other),
        (Vendor::Other, 6, 0x8F, Uarch::Other),
    ] {
        assert_eq!(Uarch::classify(vendor, family, model), want, "{vendor:?} family {family:#x} model {model:#x}");
    }
    let cpu = |uarch, l1d| Cpu { vendor: Vendor::Amd, family: 0, model: 0, brand: String::new(), l1d, l2: 1 << 20, l3: 0, uarch };
    assert_eq!(Blocking::for_cpu(&cpu(Uarch::Zen4, 32 * 1024)).f32_kc, 256, "measured on Zen 4");
    assert_eq!(Blocking::for_cpu(&cpu(Uarch::Zen3, 32 * 1024)).f32_kc, 128, "half of a 32 KiB L1d");
    assert_eq!(Blocking::for_cpu(&cpu(Uarch::Zen5, 48 * 1024)).f32_kc, 192);
    assert_eq!(Blocking::for_cpu(&cpu(Uarch::SapphireRapids, 48 * 1024)).f32_kc, 256, "measured on Sapphire Rapids");
    assert_eq!(Blocking::for_cpu(&cpu(Uarch::Other, 0)).f32_kc, 128, "unknown L1d: 32 KiB assumed");
    assert_eq!(Blocking::for_cpu(&cpu(Uarch::Other, 1 << 20)).f32_kc, 256, "never above the largest block");
    for l1d in [8 * 1024, 32 * 1024, 48 * 1024, 64 * 1024] {
        let b = Blocking::for_cpu(&cpu(Uarch::Other, l1d));
        assert!(b.f32_kc * 128 <= (l1d / 2).max(64 * 128), "L1d {l1d}: a {}-K slice does not fit half of it", b.f32_kc);
        assert_eq!(b.tile_rows % 14, 0, "tiles are whole 14-row register tiles");
    }
}

/// Each path's table row names the float GEMM of that path (so `--isa avx2` times the AVX2
/// GEMM, not the AVX-512 one), is built once (the same row on every lookup), and a path the
/// CPU lacks falls back to one it has.
#[test]
fn the_kernel_table_forces_the_float_gemm_with_the_path() {
    use bdc_engine::kernels::table::{Kernels, SgemmKernel};
    for isa in Isa::available() {
        let k = Kernels::for_isa(isa);
        assert_eq!(k.isa, isa);
        let want = match isa {
            Isa::Scalar => SgemmKernel::Portable,
            Isa::Avx2 => SgemmKernel::Avx2Fma,
            Isa::Avx512 | Isa::Amx => SgemmKernel::Avx512,
        };
        assert_eq!(k.sgemm, want, "{isa}");
        assert!(std::ptr::eq(k, Kernels::for_isa(isa)), "{isa}: the row is built once");
        assert!(std::ptr::eq(k, isa.kernels()));
        assert_eq!(k.bf16, isa.has_avx512() && bdc_engine::fconv::Precision::Bf16.supported(), "{isa}");
        eprintln!("{}", k.describe());
    }
    for isa in [Isa::Avx2, Isa::Avx512, Isa::Amx] {
        if !isa.supported() {
            assert_eq!(Kernels::for_isa(isa).isa, Isa::clamp(isa), "{isa} is clamped to what the CPU has");
        }
    }
}
