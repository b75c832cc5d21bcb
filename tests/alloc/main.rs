//! The tests that prove a path allocates nothing, as one binary with the counting allocator
//! (a global allocator is per binary). Counting is process-wide, so each test holds
//! [`counting::serial`] while it counts: tests of one binary may run on parallel threads.

mod counting;
#[path = "../suite/router_support/mod.rs"]
mod router_support;

#[global_allocator]
static GLOBAL: counting::Counting = counting::Counting;

mod heads_keep_nothing;
mod no_alloc;
mod no_alloc_kernels;
mod no_alloc_record;
mod router_no_alloc;
mod sidecar_no_alloc;
