//! A global allocator that counts allocations, and the bytes allocated less the bytes freed,
//! while counting is switched on, for tests that prove a path allocates nothing or keeps
//! nothing. Counting is switched on per thread — the test's own, where
//! every path under test runs — so the test harness printing another test's result on its
//! thread is not counted; the count itself is shared, so a test holds [`serial`] for its whole
//! length.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard};

pub struct Counting;

thread_local! {
    // `const`-initialised: reading it never allocates, as an allocator requires.
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}
static ALLOCS: AtomicU64 = AtomicU64::new(0);
static LIVE: AtomicI64 = AtomicI64::new(0);

static SERIAL: Mutex<()> = Mutex::new(());

/// Holds the counter for one test (a test that panicked while holding it leaves it usable).
pub fn serial() -> MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// Allocations counted so far.
pub fn allocs() -> u64 {
    ALLOCS.load(Ordering::SeqCst)
}

/// Bytes allocated less bytes freed, with counting on, so far (a path that frees what it
/// allocates leaves it where it was).
pub fn live_bytes() -> i64 {
    LIVE.load(Ordering::SeqCst)
}

/// Switches counting on or off for the calling thread.
pub fn count(on: bool) {
    COUNTING.with(|c| c.set(on));
}

fn counting() -> bool {
    // A thread being torn down has no thread-locals left: it is not counted.
    COUNTING.try_with(Cell::get).unwrap_or(false)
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
        if counting() {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
            LIVE.fetch_add(layout.size() as i64, Ordering::Relaxed);
        }
        // SAFETY: same contract as ours, passed through.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if counting() {
            LIVE.fetch_sub(layout.size() as i64, Ordering::Relaxed);
        }
        // SAFETY: same contract as ours, passed through.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if counting() {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
            LIVE.fetch_add(new_size as i64 - layout.size() as i64, Ordering::Relaxed);
        }
        // SAFETY: same contract as ours, passed through.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}
