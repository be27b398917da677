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
