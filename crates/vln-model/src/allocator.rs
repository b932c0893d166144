//! Process-wide allocator settings for inference and training binaries.
//!
//! A step allocates activation buffers of several MiB (a batch-32 two-stream step's feed-forward
//! input alone is 1216 x 3072 f32, 15 MiB). glibc's malloc serves blocks that large with `mmap`
//! until its adaptive threshold has grown, and gives the free top of the heap back to the system
//! above its trim threshold; either way the next step's buffers are fresh pages that the kernel
//! faults in and zeroes (`clear_page_erms` was 10-14% of a batch-32 step under `perf`). Raising
//! both thresholds keeps freed buffers in the heap for reuse.

/// The mmap threshold: blocks up to this size come from the heap (glibc's maximum, 32 MiB).
pub const MMAP_THRESHOLD: usize = 32 << 20;
/// Free heap top kept rather than returned to the system.
pub const TRIM_THRESHOLD: usize = 256 << 20;

/// Keeps freed activation buffers for reuse (see the module docs). Call once at start-up from a
/// binary (it changes the whole process's malloc); a no-op off glibc. Returns true when both
/// settings took effect.
pub fn keep_freed_buffers() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only changes malloc's tuning parameters; both values are in range.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD as libc::c_int) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD as libc::c_int) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}
