//! A counting global allocator for the tests that prove allocation properties: the number of allocations (the
//! allocation-free forward pass) and the peak of live heap bytes (bounded memory on hostile input). Included with
//! `#[path]` by each test binary that needs it. The process-wide counters need a binary with one test function;
//! [`thread_allocations`] counts the calling thread's allocations only, for binaries with several tests.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

pub struct Counting;

static ALLOCS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    // Const-initialised: reading it never allocates.
    static THREAD_ALLOCS: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

fn count() {
    ALLOCS.fetch_add(1, Ordering::Relaxed);
    // `try_with`: no counting (and no panic) while the thread's locals are being torn down.
    let _ = THREAD_ALLOCS.try_with(|c| c.set(c.get() + 1));
}
static CURRENT: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

fn grow(by: usize) {
    let now = CURRENT.fetch_add(by, Ordering::Relaxed) + by;
    PEAK.fetch_max(now, Ordering::Relaxed);
}

// SAFETY: forwards every call to the system allocator unchanged and only adds bookkeeping.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            count();
            grow(layout.size());
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) };
        CURRENT.fetch_sub(layout.size(), Ordering::Relaxed);
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            count();
            if new_size >= layout.size() {
                grow(new_size - layout.size());
            } else {
                CURRENT.fetch_sub(layout.size() - new_size, Ordering::Relaxed);
            }
        }
        p
    }
}

/// Allocations (and reallocations) so far.
#[allow(dead_code)]
pub fn allocations() -> usize {
    ALLOCS.load(Ordering::Relaxed)
}

/// Allocations (and reallocations) of the calling thread so far.
#[allow(dead_code)]
pub fn thread_allocations() -> usize {
    THREAD_ALLOCS.with(|c| c.get())
}

/// Starts a peak measurement: returns the live bytes now.
#[allow(dead_code)]
pub fn start_peak() -> usize {
    let base = CURRENT.load(Ordering::Relaxed);
    PEAK.store(base, Ordering::Relaxed);
    base
}

/// Peak growth of live heap bytes since `start_peak` returned `base`.
#[allow(dead_code)]
pub fn peak_since(base: usize) -> usize {
    PEAK.load(Ordering::Relaxed).saturating_sub(base)
}
