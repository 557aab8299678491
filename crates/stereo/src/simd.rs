//! Run-time choice of instruction set for the hot loops.
//!
//! The loops are plain Rust written so that LLVM vectorises them; compiling them once more
//! inside a `#[target_feature]` function lets the same source use AVX2 or AVX-512 where the
//! CPU has them, without a build for each machine. Results do not depend on the choice
//! (integer arithmetic and exact comparisons only).

use crate::sgm::Kernel;

/// True where the CPU has everything the AVX-512 variants are compiled for.
#[cfg(all(target_arch = "x86_64", stereo_avx512))]
pub(crate) fn avx512_available() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512bw")
        && std::arch::is_x86_feature_detected!("avx512vl")
        && std::arch::is_x86_feature_detected!("avx512vpopcntdq")
        && std::arch::is_x86_feature_detected!("avx2")
        && std::arch::is_x86_feature_detected!("popcnt")
}

#[cfg(target_arch = "x86_64")]
pub(crate) fn avx2_available() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("popcnt")
}

#[cfg(all(target_arch = "x86_64", stereo_avx512))]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vpopcntdq,avx2,popcnt")]
unsafe fn with_avx512<R>(f: impl FnOnce() -> R) -> R {
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,popcnt")]
unsafe fn with_avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}

/// Calls `f` compiled for the widest instruction set that `kernel` allows and the CPU has.
/// `f` must be an `#[inline(always)]` closure so that it is compiled into the wrapper.
#[inline(always)]
pub(crate) fn dispatch<R>(kernel: Kernel, f: impl FnOnce() -> R) -> R {
    #[cfg(all(target_arch = "x86_64", stereo_avx512))]
    {
        if kernel == Kernel::Auto && avx512_available() {
            // SAFETY: the features `with_avx512` is compiled for were detected just above.
            return unsafe { with_avx512(f) };
        }
    }
    #[cfg(target_arch = "x86_64")]
    {
        if kernel != Kernel::Portable && avx2_available() {
            // SAFETY: the features `with_avx2` is compiled for were detected just above.
            return unsafe { with_avx2(f) };
        }
    }
    let _ = kernel;
    f()
}
