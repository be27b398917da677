//! The engine-only commands' allocator (`bdc_occ::alloc`): large blocks sent to the C library
//! are served from its heap and kept there after they are freed (glibc), so a frame's large
//! activations reuse memory instead of costing fresh pages each time; and the hybrid allocator
//! moves a block between its two allocators without losing its contents.
//!
//! One test binary of its own: the choice is fixed once per process.
use bdc_occ::alloc::{large_blocks_to_system, Hybrid, LARGE};

#[global_allocator]
static ALLOCATOR: Hybrid = Hybrid;

/// glibc's `struct mallinfo2` (`malloc.h`, glibc ≥ 2.33).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
#[repr(C)]
#[derive(Debug, Clone, Copy)]
struct MallInfo2 {
    arena: usize,
    ordblks: usize,
    smblks: usize,
    hblks: usize,
    hblkhd: usize,
    usmblks: usize,
    fsmblks: usize,
    uordblks: usize,
    fordblks: usize,
    keepcost: usize,
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
extern "C" {
    fn mallinfo2() -> MallInfo2;
}

/// One test function: the harness runs tests on threads at once, and the choice and the heap
/// are the process's.
#[test]
fn large_blocks_come_from_the_heap_and_stay_after_free_and_keep_contents() {
    assert!(large_blocks_to_system(), "the first call decides for the C library");
    assert!(large_blocks_to_system(), "a second call keeps the choice");

    // On a thread started after the choice, as the engine's rayon threads are (`main.rs` makes
    // it first thing): the harness's own test thread may have met the C library's allocator
    // before, and a thread keeps the arena it first got.
    std::thread::spawn(checks).join().expect("the allocator checks failed");
}

fn checks() {
    // A block the size of the BEV neck's 200 × 200 × 512 activation, written through.
    let n = 200 * 200 * 512;
    let mut big = vec![0.0f32; n];
    for (i, v) in big.iter_mut().enumerate().step_by(4096) {
        *v = i as f32;
    }
    assert_eq!(big[4096 * 7], (4096 * 7) as f32);
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: glibc's statistics call; it only reads the allocator's state.
        let live = unsafe { mallinfo2() };
        assert_eq!(live.hblkhd, 0, "a large block was mapped on its own instead of taken from the heap: {live:?}");
        assert!(live.arena >= n * 4, "the heap does not hold the {} MiB block: {live:?}", (n * 4) >> 20);
        let addr = big.as_ptr() as usize;
        drop(big);
        // SAFETY: as above.
        let freed = unsafe { mallinfo2() };
        assert!(freed.arena >= n * 4, "the freed block went back to the kernel (trimmed): {freed:?}");
        // The next frame's block of the same size reuses that memory.
        let again = vec![1.0f32; n];
        assert_eq!(again.as_ptr() as usize, addr, "the same-size block did not reuse the freed memory");
        assert!(again.iter().step_by(4096).all(|&v| v == 1.0));
    }

    // Small (mimalloc) → large (the C library, once decided) → small again, by `realloc`.
    let mut v: Vec<u8> = (0..1000u32).map(|i| (i % 251) as u8).collect();
    v.reserve_exact(LARGE + 1);
    assert!(v.capacity() > LARGE);
    assert!(v.iter().enumerate().all(|(i, &b)| b == (i % 251) as u8));
    v.shrink_to_fit();
    assert!(v.capacity() < LARGE);
    assert!(v.iter().enumerate().all(|(i, &b)| b == (i % 251) as u8));
}
