//! Per-call latency and heap use of every head in a model directory on one ONNX backend:
//! p50 / p99 / p99.9 in an HdrHistogram, beside the floor of reading the same features once
//! (a copy of D floats), and the allocations and bytes each call asks the heap for, counted by
//! this binary's global allocator. One backend per process (`ort` holds one runtime).
//!
//! `cargo run --release -p vigil-perf --bin heads_latency -- --dir DIR [--backend tract|onnxruntime]
//!  [--ort-lib PATH] [--calls N] [--json]`

use std::alloc::{GlobalAlloc, Layout, System};
use std::hint::black_box;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

use hdrhistogram::Histogram;
use vigil::heads::{Backend, ModelDir};

struct Metered;

static ON: AtomicBool = AtomicBool::new(false);
static CALLS: AtomicU64 = AtomicU64::new(0);
static BYTES: AtomicU64 = AtomicU64::new(0);

fn meter(layout: &Layout) {
    if ON.load(Ordering::Relaxed) {
        CALLS.fetch_add(1, Ordering::Relaxed);
        BYTES.fetch_add(layout.size() as u64, Ordering::Relaxed);
    }
}

// SAFETY: every call goes unchanged to the system allocator; this only counts requests.
unsafe impl GlobalAlloc for Metered {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        meter(&layout);
        // SAFETY: our caller's contract, passed through.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: our caller's contract, passed through.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        meter(&Layout::from_size_align(new_size, layout.align()).unwrap_or(layout));
        // SAFETY: our caller's contract, passed through.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Metered = Metered;

fn arg(args: &[String], name: &str) -> Option<String> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .cloned()
}

fn histogram() -> Histogram<u64> {
    match Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3) {
        Ok(h) => h,
        Err(e) => {
            eprintln!("cannot create a histogram: {e}");
            std::process::exit(1);
        }
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let Some(dir) = arg(&args, "--dir").map(PathBuf::from) else {
        eprintln!("usage: heads_latency --dir DIR [--backend tract|onnxruntime] [--ort-lib PATH] [--calls N] [--json]");
        std::process::exit(2);
    };
    let calls: u64 = arg(&args, "--calls")
        .and_then(|v| v.parse().ok())
        .unwrap_or(2000);
    let json = args.iter().any(|a| a == "--json");
    let backend = match arg(&args, "--backend").as_deref() {
        None | Some("tract") => Backend::Tract,
        Some("onnxruntime") => {
            match arg(&args, "--ort-lib").or_else(|| std::env::var("ORT_DYLIB_PATH").ok()) {
                Some(p) => Backend::OnnxRuntime(p.into()),
                None => {
                    eprintln!("--backend onnxruntime needs --ort-lib PATH or ORT_DYLIB_PATH");
                    std::process::exit(2);
                }
            }
        }
        Some(other) => {
            eprintln!("unknown backend {other:?}");
            std::process::exit(2);
        }
    };
    let mut models = match ModelDir::load(&dir, &backend) {
        Ok(m) => m,
        Err(e) => {
            eprintln!("{e}");
            std::process::exit(2);
        }
    };
    for head in &mut models.heads {
        // Deterministic finite features in the range pooled hidden states take.
        let x: Vec<f32> = (0..head.dim())
            .map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0)
            .collect();
        let mut copy = vec![0.0f32; x.len()];
        let (mut h, mut floor) = (histogram(), histogram());
        for _ in 0..calls / 10 {
            if let Err(e) = head.run(&x) {
                eprintln!("{e}");
                std::process::exit(1);
            }
        }
        CALLS.store(0, Ordering::SeqCst);
        BYTES.store(0, Ordering::SeqCst);
        for _ in 0..calls {
            let t = Instant::now();
            ON.store(true, Ordering::SeqCst);
            let r = head.run(black_box(&x)).map(|y| black_box(y[0]));
            ON.store(false, Ordering::SeqCst);
            h.saturating_record(t.elapsed().as_nanos() as u64);
            if let Err(e) = r {
                eprintln!("{e}");
                std::process::exit(1);
            }
            let t = Instant::now();
            copy.copy_from_slice(black_box(&x));
            black_box(&copy);
            floor.saturating_record(t.elapsed().as_nanos() as u64);
        }
        let (allocs, bytes) = (
            CALLS.load(Ordering::SeqCst) as f64 / calls as f64,
            BYTES.load(Ordering::SeqCst) as f64 / calls as f64,
        );
        let us = |h: &Histogram<u64>, q: f64| h.value_at_quantile(q) as f64 / 1e3;
        if json {
            println!(
                "{}",
                serde_json::json!({
                    "head": head.kind(), "backend": backend.name(), "dim": head.dim(), "calls": calls,
                    "p50_us": us(&h, 0.5), "p99_us": us(&h, 0.99), "p999_us": us(&h, 0.999), "max_us": h.max() as f64 / 1e3,
                    "floor_p50_us": us(&floor, 0.5), "allocs_per_call": allocs, "bytes_per_call": bytes,
                })
            );
        } else {
            println!(
                "{:<10} {:<12} D={:<5} p50 {:>8.1} µs  p99 {:>8.1} µs  p99.9 {:>8.1} µs  floor p50 {:>6.2} µs  {:>6.1} allocs/call  {:>8.0} B/call",
                head.kind(), backend.name(), head.dim(), us(&h, 0.5), us(&h, 0.99), us(&h, 0.999), us(&floor, 0.5), allocs, bytes
            );
        }
    }
}
