//! A global allocator that counts allocations while counting is switched on, for tests that
//! prove a path allocates nothing (each such test is its own binary, with one test in it).

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

pub struct Counting;

static COUNTING: AtomicBool = AtomicBool::new(false);
static ALLOCS: AtomicU64 = AtomicU64::new(0);

/// Allocations counted so far.
pub fn allocs() -> u64 {
    ALLOCS.load(Ordering::SeqCst)
}

/// Switches counting on or off.
pub fn count(on: bool) {
    COUNTING.store(on, Ordering::SeqCst);
}

/// The instrument's own check, so a zero count means nothing was allocated and not that the
/// counter is broken: one allocation made with counting on is counted. Leaves counting off
/// and the count at zero.
pub fn counts_allocations() -> bool {
    ALLOCS.store(0, Ordering::SeqCst);
    count(true);
    drop(std::hint::black_box(Vec::<u8>::with_capacity(64)));
    count(false);
    let counted = allocs() == 1;
    ALLOCS.store(0, Ordering::SeqCst);
    counted
}

// SAFETY: forwards every call unchanged to the system allocator; it only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as ours, passed through.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as ours, passed through.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as ours, passed through.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}
