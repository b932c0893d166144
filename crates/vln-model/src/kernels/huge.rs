//! Packed weights in transparent huge pages where the system allows them.
//!
//! A product at few rows (a language pass or a batch-1 step of a large model) streams its
//! weights from memory once, and at that point the read bandwidth bounds it. On 4 KiB pages the
//! hardware prefetchers stop at every page boundary and every page costs a TLB entry; on 2 MiB
//! pages a sequential read runs faster (on the development machine, two threads: 18-25 GB/s on
//! 4 KiB pages against 24-30 GB/s here, the baseline line of `cargo bench -p vln-model --bench
//! throughput`; `crates/vln-model/README.md`, issue 14 seventh round). Buffers of at
//! least [`HUGE_MIN_BYTES`] are aligned to 2 MiB and advised with `MADV_HUGEPAGE` before their
//! first write, so the kernel backs them with huge pages when transparent huge pages are set to
//! `always` or `madvise`; elsewhere (or when the kernel has none to give) they are ordinary
//! memory with the same contents. Nothing depends on it but speed.

use std::alloc::{self, Layout};
use std::ptr::NonNull;

/// Buffers at least this large go to huge pages (smaller ones stay in the heap: rounding them up
/// to 2 MiB would waste more memory than their reads could gain).
pub const HUGE_MIN_BYTES: usize = 2 << 20;
const HUGE_PAGE: usize = 2 << 20;

/// A fixed-length buffer of `T`, 2 MiB-aligned and advised for huge pages when large.
pub struct WeightBuf<T: Copy> {
    ptr: NonNull<T>,
    len: usize,
    layout: Option<Layout>,
}

// SAFETY: WeightBuf owns its elements like a Vec<T>.
unsafe impl<T: Copy + Send> Send for WeightBuf<T> {}
// SAFETY: shared access only reads the elements.
unsafe impl<T: Copy + Sync> Sync for WeightBuf<T> {}

impl<T: Copy> WeightBuf<T> {
    /// A copy of `src`.
    pub fn copy_of(src: &[T]) -> Self {
        let bytes = std::mem::size_of_val(src);
        if src.is_empty() || std::mem::size_of::<T>() == 0 {
            return WeightBuf {
                ptr: NonNull::dangling(),
                len: src.len(),
                layout: None,
            };
        }
        let huge = bytes >= HUGE_MIN_BYTES;
        let align = if huge {
            HUGE_PAGE
        } else {
            std::mem::align_of::<T>().max(64)
        };
        let size = if huge {
            bytes.div_ceil(HUGE_PAGE) * HUGE_PAGE
        } else {
            bytes
        };
        let layout = match Layout::from_size_align(size, align) {
            Ok(l) => l,
            Err(_) => alloc::handle_alloc_error(Layout::new::<T>()),
        };
        // SAFETY: the layout has a non-zero size.
        let raw = unsafe { alloc::alloc(layout) };
        let Some(ptr) = NonNull::new(raw.cast::<T>()) else {
            alloc::handle_alloc_error(layout)
        };
        if huge {
            advise_huge(raw, size);
        }
        // SAFETY: the allocation holds `src.len()` elements of T (size >= bytes, aligned for T)
        // and does not overlap `src`.
        unsafe { std::ptr::copy_nonoverlapping(src.as_ptr(), ptr.as_ptr(), src.len()) };
        WeightBuf {
            ptr,
            len: src.len(),
            layout: Some(layout),
        }
    }

    /// Whether the buffer is 2 MiB-aligned and was advised for huge pages.
    pub fn is_huge_aligned(&self) -> bool {
        self.layout.is_some_and(|l| l.align() == HUGE_PAGE)
    }
}

/// Asks the kernel for huge pages over `[at, at + size)` (a hint: failure changes nothing).
fn advise_huge(at: *mut u8, size: usize) {
    #[cfg(target_os = "linux")]
    // SAFETY: the range is one allocation of ours, aligned to 2 MiB; madvise only sets a hint.
    unsafe {
        libc::madvise(at.cast(), size, libc::MADV_HUGEPAGE);
    }
    #[cfg(not(target_os = "linux"))]
    let _ = (at, size);
}

impl<T: Copy> std::ops::Deref for WeightBuf<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        // SAFETY: `ptr` holds `len` initialised elements (or is dangling with len 0 / ZST).
        unsafe { std::slice::from_raw_parts(self.ptr.as_ptr(), self.len) }
    }
}

impl<T: Copy> Drop for WeightBuf<T> {
    fn drop(&mut self) {
        if let Some(layout) = self.layout {
            // SAFETY: allocated in `copy_of` with this layout.
            unsafe { alloc::dealloc(self.ptr.as_ptr().cast(), layout) };
        }
    }
}

impl<T: Copy> std::fmt::Debug for WeightBuf<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WeightBuf")
            .field("len", &self.len)
            .field("huge_aligned", &self.is_huge_aligned())
            .finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_copy_holds_the_same_elements_small_and_large() {
        let small: Vec<u16> = (0..1000u16).collect();
        let s = WeightBuf::copy_of(&small);
        assert_eq!(&s[..], &small[..]);
        assert!(!s.is_huge_aligned());
        // Just over 2 MiB of f32, so the rounding to whole huge pages is exercised.
        let large: Vec<f32> = (0..(HUGE_MIN_BYTES / 4 + 17))
            .map(|i| i as f32 * 0.5)
            .collect();
        let l = WeightBuf::copy_of(&large);
        assert_eq!(&l[..], &large[..]);
        assert!(l.is_huge_aligned());
        assert_eq!(l.as_ptr() as usize % HUGE_PAGE, 0);
        let empty = WeightBuf::<f32>::copy_of(&[]);
        assert!(empty.is_empty());
    }
}
