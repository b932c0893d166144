//! Run-time CPU feature detection for the dense kernels: AVX-512F, AVX512-BF16 and AMX-BF16
//! (the AMX tile state also needs the operating system's permission, requested once per
//! process with `arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)` on Linux).
//!
//! Detection runs once ([`CpuFeatures::get`]) and is cached for the process. Features can be
//! hidden, so the fallback paths of a machine without them can be run and tested on one that
//! has them (hiding `avx512f` hides all three, hiding `avx512bf16` hides AMX too): explicitly,
//! before the first use, with [`CpuFeatures::init_hiding`] (the server's
//! `--disable-cpu-features`), or else from `VLN_MODEL_DISABLE_CPU_FEATURES=amx,avx512bf16,avx512f`
//! (any subset; what tests and benchmarks use).

use std::sync::OnceLock;

/// What the dense kernels may use on this machine.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CpuFeatures {
    /// AVX-512 Foundation (the packed f32 kernel).
    pub avx512f: bool,
    /// AVX512-BF16 (`vdpbf16ps`, `vcvtneps2bf16`), together with AVX-512F.
    pub avx512bf16: bool,
    /// AMX-TILE and AMX-BF16 in CPUID *and* tile-data permission granted by the OS. The AMX
    /// kernel also converts activations with AVX512-BF16, so this implies `avx512bf16`.
    pub amx_bf16: bool,
}

static FEATURES: OnceLock<CpuFeatures> = OnceLock::new();

impl CpuFeatures {
    /// `self` with the comma-separated features of `list` (`amx`, `avx512bf16`, `avx512f`)
    /// turned off, and those that depend on them; unknown names are ignored.
    pub fn without(self, list: &str) -> CpuFeatures {
        let mut f = self;
        for name in list.split(',').map(|s| s.trim().to_ascii_lowercase()) {
            match name.as_str() {
                "avx512f" => {
                    f.avx512f = false;
                    f.avx512bf16 = false;
                    f.amx_bf16 = false;
                }
                "avx512bf16" => {
                    f.avx512bf16 = false;
                    f.amx_bf16 = false;
                }
                "amx" | "amx_bf16" | "amx-bf16" => f.amx_bf16 = false,
                _ => {}
            }
        }
        f
    }

    /// The features of this machine (detected on first use, then cached); without an earlier
    /// [`CpuFeatures::init_hiding`], those `VLN_MODEL_DISABLE_CPU_FEATURES` names are hidden.
    pub fn get() -> CpuFeatures {
        *FEATURES.get_or_init(|| {
            let f = detect();
            let f = match std::env::var("VLN_MODEL_DISABLE_CPU_FEATURES") {
                Ok(list) => f.without(&list),
                Err(_) => f,
            };
            log(f)
        })
    }

    /// Makes this machine's features with those of `list` hidden (see
    /// [`CpuFeatures::without`]) the process's answer of [`CpuFeatures::get`], ignoring the
    /// environment. Call it before the first model is built: once detection has run, it only
    /// succeeds if it gives the same features, and otherwise returns those in use as the error.
    pub fn init_hiding(list: &str) -> Result<CpuFeatures, CpuFeatures> {
        let wanted = detect().without(list);
        let got = *FEATURES.get_or_init(|| log(wanted));
        if got == wanted {
            Ok(got)
        } else {
            Err(got)
        }
    }
}

fn log(f: CpuFeatures) -> CpuFeatures {
    tracing::debug!(
        avx512f = f.avx512f,
        avx512bf16 = f.avx512bf16,
        amx_bf16 = f.amx_bf16,
        "CPU features for the dense kernels"
    );
    f
}

#[cfg(target_arch = "x86_64")]
fn detect() -> CpuFeatures {
    let avx512f = std::arch::is_x86_feature_detected!("avx512f");
    // The bf16 kernels' conversions store 16-bit lanes under a mask (AVX512-BW/VL), which every
    // CPU with AVX512-BF16 also has; required so the kernels may be compiled for them.
    let avx512bf16 = avx512f
        && std::arch::is_x86_feature_detected!("avx512bf16")
        && std::arch::is_x86_feature_detected!("avx512bw")
        && std::arch::is_x86_feature_detected!("avx512vl");
    // `is_x86_feature_detected!("amx-tile")` is not stable yet: read CPUID leaf 7 directly
    // (EDX bit 22 = AMX-BF16, bit 24 = AMX-TILE).
    // CPUID leaf 7 exists on every x86-64 CPU that reports AVX-512.
    let leaf7 = if avx512f {
        std::arch::x86_64::__cpuid_count(7, 0).edx
    } else {
        0
    };
    let amx_cpu = (leaf7 >> 22) & 1 == 1 && (leaf7 >> 24) & 1 == 1;
    let amx_bf16 = avx512bf16 && amx_cpu && request_amx_permission();
    CpuFeatures {
        avx512f,
        avx512bf16,
        amx_bf16,
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn detect() -> CpuFeatures {
    CpuFeatures {
        avx512f: false,
        avx512bf16: false,
        amx_bf16: false,
    }
}

/// Asks Linux for permission to use the AMX tile data state (process-wide, all threads).
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn request_amx_permission() -> bool {
    const ARCH_GET_XCOMP_PERM: libc::c_long = 0x1022;
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;
    // SAFETY: arch_prctl with these codes only reads/updates the process's xstate permission
    // mask; the out-pointer of GET is a valid u64.
    unsafe {
        if libc::syscall(
            libc::SYS_arch_prctl,
            ARCH_REQ_XCOMP_PERM,
            XFEATURE_XTILEDATA,
        ) != 0
        {
            tracing::info!("AMX present but the kernel refused tile permission (arch_prctl)");
            return false;
        }
        let mut mask: u64 = 0;
        if libc::syscall(
            libc::SYS_arch_prctl,
            ARCH_GET_XCOMP_PERM,
            &mut mask as *mut u64,
        ) != 0
        {
            return false;
        }
        mask & (1 << XFEATURE_XTILEDATA) != 0
    }
}

/// Other operating systems: AMX is not used (no portable way to request the tile state here).
#[cfg(all(target_arch = "x86_64", not(target_os = "linux")))]
fn request_amx_permission() -> bool {
    false
}
