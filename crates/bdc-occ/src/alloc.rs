//! The process's allocator: mimalloc for everything, except that a command which only runs
//! the engine may send its large blocks (≥ [`LARGE`]) to the C library's allocator instead.
//!
//! Why two: training frees and re-allocates the same large tensors every step, and mimalloc
//! keeping freed memory (no purge, `main.rs`) saves the kernel zeroing fresh pages each time
//! (6 % of the demo's step, BENCHMARKS.md "The demo now"). An engine frame's large
//! activations have many sizes and short, overlapping lives; mimalloc keeps each freed one
//! where it was, so a BDC-T frame's resident peak was 548–630 MiB for a live set of ~375 MiB,
//! while glibc's allocator coalesces freed neighbours and hands back to the kernel what it
//! maps for the largest (≥ 32 MiB) blocks: 470 MiB, the same frame time within the VM's
//! noise, where purging mimalloc at once (`purge_delay = 0`) gave ~400 MiB but 12 % slower
//! frames (measured side by side, Zen 2, 2026-12-22; issue 24's peak-memory target).
//!
//! Which allocator a large block belongs to is decided once per process, before the first
//! large block: a block is always freed by the allocator that made it.
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU8, Ordering};

/// Blocks of at least this many bytes are "large": activations and im2col buffers, not the
/// small short-lived values that mimalloc's thread-local pages serve best.
pub const LARGE: usize = 1 << 20;

const UNDECIDED: u8 = 0;
const MIMALLOC: u8 = 1;
const SYSTEM: u8 = 2;
static LARGE_BLOCKS: AtomicU8 = AtomicU8::new(UNDECIDED);

/// Sends this process's large blocks to the C library's allocator. Takes effect only before
/// the first large block (after it, the choice is fixed and this returns `false`).
pub fn large_blocks_to_system() -> bool {
    let now = LARGE_BLOCKS.compare_exchange(UNDECIDED, SYSTEM, Ordering::AcqRel, Ordering::Acquire).is_ok();
    if now {
        keep_large_blocks_resident();
    }
    now || LARGE_BLOCKS.load(Ordering::Acquire) == SYSTEM
}

/// glibc: large blocks from the heap instead of one `mmap` each, and freed heap memory kept
/// instead of trimmed back to the kernel. glibc maps every block over its mmap threshold
/// (at most 32 MiB) by itself and unmaps it on free, so each frame's 82 MiB BEV-neck
/// activations (200 × 200 × 512 f32) and every block above the threshold came back as fresh
/// pages that the kernel zeroed on first touch: 15–20 % of a BDC-T frame's BEV part was page
/// faults and `munmap` (`perf`, Zen 5, 2026-12-24). From the heap, a freed block coalesces
/// with its neighbours and the next frame's blocks reuse it; the resident peak rises by what
/// fragmentation leaves (BENCHMARKS.md, "Issue 24, fifth step"). Other C libraries: nothing.
/// Called once, before the first large block (`tests/alloc.rs` checks it on glibc).
fn keep_large_blocks_resident() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // glibc's `malloc.h`.
        const M_TRIM_THRESHOLD: std::ffi::c_int = -1;
        const M_MMAP_MAX: std::ffi::c_int = -4;
        const M_ARENA_MAX: std::ffi::c_int = -8;
        extern "C" {
            fn mallopt(param: std::ffi::c_int, value: std::ffi::c_int) -> std::ffi::c_int;
        }
        // SAFETY: glibc's documented tuning call with two of its documented parameters; it
        // takes the allocator's own lock, and changes no block already made.
        unsafe {
            // One arena: a thread's own arena grows by heaps of at most 64 MiB and maps any
            // larger block by itself whatever `M_MMAP_MAX` says (glibc's `sysmalloc`), and the
            // network runs on rayon's threads. Only large blocks come here (mimalloc serves
            // the rest), so the one lock is taken a few hundred times a frame.
            mallopt(M_ARENA_MAX, 1);
            mallopt(M_MMAP_MAX, 0);
            mallopt(M_TRIM_THRESHOLD, std::ffi::c_int::MAX);
        }
    }
}

/// Whether a block of `size` bytes is (or was) made by the C library's allocator. The first
/// large block fixes an undecided process on mimalloc.
#[inline]
fn system(size: usize) -> bool {
    if size < LARGE {
        return false;
    }
    match LARGE_BLOCKS.load(Ordering::Acquire) {
        SYSTEM => true,
        MIMALLOC => false,
        _ => {
            let _ = LARGE_BLOCKS.compare_exchange(UNDECIDED, MIMALLOC, Ordering::AcqRel, Ordering::Acquire);
            LARGE_BLOCKS.load(Ordering::Acquire) == SYSTEM
        }
    }
}

/// mimalloc, with large blocks optionally served by the system allocator (module doc).
pub struct Hybrid;

// SAFETY: each call is forwarded to one of two allocators chosen by the block's size and the
// process's fixed choice, so a block is freed or resized by the allocator that made it.
unsafe impl GlobalAlloc for Hybrid {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: forwarded with the caller's layout.
        unsafe {
            if system(layout.size()) {
                System.alloc(layout)
            } else {
                mimalloc::MiMalloc.alloc(layout)
            }
        }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        // SAFETY: forwarded with the caller's layout.
        unsafe {
            if system(layout.size()) {
                System.alloc_zeroed(layout)
            } else {
                mimalloc::MiMalloc.alloc_zeroed(layout)
            }
        }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` was made by the allocator `system` names for this size.
        unsafe {
            if system(layout.size()) {
                System.dealloc(ptr, layout)
            } else {
                mimalloc::MiMalloc.dealloc(ptr, layout)
            }
        }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let (from, to) = (system(layout.size()), system(new_size));
        // SAFETY: within one allocator, forwarded; across the two, a new block of the new
        // size (same alignment, which `GlobalAlloc::realloc` requires to be valid), the
        // common prefix copied, the old block freed by its own allocator.
        unsafe {
            match (from, to) {
                (true, true) => System.realloc(ptr, layout, new_size),
                (false, false) => mimalloc::MiMalloc.realloc(ptr, layout, new_size),
                _ => {
                    let new_layout = Layout::from_size_align_unchecked(new_size, layout.align());
                    let new = self.alloc(new_layout);
                    if !new.is_null() {
                        std::ptr::copy_nonoverlapping(ptr, new, layout.size().min(new_size));
                        self.dealloc(ptr, layout);
                    }
                    new
                }
            }
        }
    }
}
