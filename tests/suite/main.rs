//! vigil's integration tests as one binary: one link of tract, ort, iceoryx2 and mcap instead
//! of one per file (the suite's build time was mostly those links). Each module is one area —
//! real processes over real shared memory, logs read back, the router core on a manual clock,
//! the simulator's statistics — and the helpers they share come first. The counting-allocator
//! tests (`tests/alloc`) and the fuzz regressions (their own allocator) are binaries of their
//! own, since a global allocator is per binary.

// Helpers.
mod common;
mod logs;
mod mlp;
mod router_support;
mod safe_oracle;
mod simkit;
mod stats;

mod attn_select;
mod calibrate;
mod cards;
mod cli;
mod closed_loop;
mod defaults;
mod demo;
mod footprint;
mod heads_state;
mod inspect;
mod ipc;
mod kernel_refs;
mod kernels;
mod layering;
mod live;
mod logfile;
mod outlet;
mod policy;
mod record;
mod record_faults;
mod record_pipeline;
mod record_start;
mod replay;
mod router;
mod router_adapter;
mod router_cost;
mod router_deadlines;
mod router_fallback;
mod router_inputs;
mod router_live;
mod router_liveness;
mod router_monitor;
mod router_props;
mod router_rows;
mod shutdown;
mod sidecar;
mod sidecar_rerun;
mod sim;
mod sim_attention;
mod sim_leaks;
mod sim_offline;
mod sim_probe;
mod sim_process;
mod validation;
mod watch;
