//! The fuzz targets' inputs, replayed by a plain `cargo test` on every CI run: every crash input
//! the fuzzer found (kept under `fuzz/regressions/<target>/` once fixed) and every committed
//! seed (`fuzz/seeds/<target>/`) goes through the very code of the target (`fuzz/src/lib.rs`,
//! included here by path), so a fixed crash cannot come back unnoticed even where no fuzzer is
//! installed. A global allocator recording the largest allocation turns the fuzzer's
//! out-of-memory reports into failures here too.
//!
//! `cargo test --test fuzz_regressions -- --ignored write_seeds` rewrites the seeds from the
//! example frames (after a contract change, say).

#[path = "../fuzz/src/lib.rs"]
#[allow(dead_code)]
mod harness;

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use ipc_schemas::Signal;
use vigil::examples::{corrupt, example, Corruption};

/// A target's name and body.
type Target = (&'static str, fn(&[u8]));

const TARGETS: [Target; 4] = [
    ("validate_frame", harness::validate_frame),
    ("record_frames", harness::record_frames),
    ("read_log", harness::read_log),
    ("kernels", harness::kernels),
];

/// Records the largest single allocation, so that an input the fuzzer reported out of memory
/// (`-rss_limit_mb`) fails here too once it is kept as a regression case: replaying every
/// input must never ask for more than [`MAX_ALLOCATION`] at once.
struct Largest;

static LARGEST: AtomicUsize = AtomicUsize::new(0);
const MAX_ALLOCATION: usize = 64 << 20;

// SAFETY: forwards every call unchanged to the system allocator; it only records sizes.
unsafe impl GlobalAlloc for Largest {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        // SAFETY: same contract as ours, passed through.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        // SAFETY: same contract as ours, passed through.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as ours, passed through.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LARGEST.fetch_max(new_size, Ordering::Relaxed);
        // SAFETY: same contract as ours, passed through.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Largest = Largest;

fn assert_no_blow_up() {
    let largest = LARGEST.load(Ordering::Relaxed);
    assert!(
        largest <= MAX_ALLOCATION,
        "an input made one allocation of {largest} bytes"
    );
}

fn fuzz_dir(kind: &str, target: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fuzz")
        .join(kind)
        .join(target)
}

#[test]
fn fixed_crashes_stay_fixed() {
    for (name, target) in TARGETS {
        harness::replay(&fuzz_dir("regressions", name), target);
    }
    assert_no_blow_up();
}

#[test]
fn seeds_run_clean() {
    for (name, target) in TARGETS {
        let n = harness::replay(&fuzz_dir("seeds", name), target);
        assert!(n > 0, "no seeds for {name}");
    }
    assert_no_blow_up();
}

/// The committed seeds are still the example frames of this contract: a seed that no longer
/// validates would start the fuzzer from junk. After a contract change, rewrite them with
/// `cargo test --test fuzz_regressions -- --ignored write_seeds`.
#[test]
fn seeds_match_the_contract() {
    for (target, name, data) in seeds().into_iter().filter(|s| s.0 != "read_log") {
        let path = fuzz_dir("seeds", target).join(&name);
        let kept = std::fs::read(&path).unwrap_or_default();
        assert!(
            kept == data,
            "{} is stale; run `cargo test --test fuzz_regressions -- --ignored write_seeds`",
            path.display()
        );
    }
}

/// Seeds of every target, by name.
fn seeds() -> Vec<(&'static str, String, Vec<u8>)> {
    let mut out = Vec::new();
    for &signal in Signal::ALL {
        let s = signal.as_str();
        let f = example(signal, ipc_schemas::Source::Base, 1);
        out.push((
            "validate_frame",
            format!("{s}-valid"),
            harness::validate_input(signal, &f.header, &f.payload),
        ));
        for c in Corruption::ALL {
            if let Some(bad) = corrupt(&f, c) {
                out.push((
                    "validate_frame",
                    format!("{s}-{}", format!("{c:?}").to_lowercase()),
                    harness::validate_input(signal, &bad.header, &bad.payload),
                ));
            }
        }
    }
    // Every signal from both sources for a few steps, one monitor trigger: window policy,
    // all tensors, pooled, none; LZ4 with rotation.
    let runs = [
        ("window", 0x10, 6, 2),
        ("all", 0x01, 2, 0),
        ("pooled", 0x02, 2, 9),
        ("none", 0x03, 2, 9),
        ("lz4-rotate", 0x0c, 3, 1),
    ];
    for (name, config, steps, trigger) in runs {
        let run = harness::example_run(config, steps, trigger);
        out.push(("record_frames", format!("examples-{name}"), run));
    }
    // Logs the recorder wrote (a few steps of every signal), schema data elided: indexed,
    // LZ4-chunked, and cut short as a killed recorder leaves it.
    let log = harness::record_to_bytes(&harness::example_run(0x10, 2, 1));
    let plain = harness::small_log(&log, 4096, None);
    let lz4 = harness::small_log(&log, 16384, Some(mcap::Compression::Lz4));
    let killed = plain[..plain.len() * 2 / 3].to_vec();
    out.push(("read_log", "recorded".into(), plain));
    out.push(("read_log", "recorded-lz4".into(), lz4));
    out.push(("read_log", "killed".into(), killed));
    for (op, name) in [
        (0u8, "mean_pool"),
        (1, "to_f32"),
        (2, "accumulate_rows"),
        (3, "rope"),
        (4, "transpose_keys"),
        (5, "prepare_keys"),
        (6, "targeted_attention"),
        (7, "scale_q_kt"),
        (8, "softmax_accumulate"),
        (9, "decode"),
        (10, "project"),
        (11, "consistency"),
    ] {
        // Small shapes: every length byte 3 (or 4 for head dims, which RoPE needs even).
        let operands: Vec<u8> = (0..64).map(|i| if i % 2 == 0 { 4 } else { 3 }).collect();
        out.push((
            "kernels",
            name.into(),
            harness::kernels_input(op, &operands),
        ));
    }
    out
}

#[test]
#[ignore = "writes fuzz/seeds/; run by hand after a contract change"]
fn write_seeds() {
    for (target, _) in TARGETS {
        let dir = fuzz_dir("seeds", target);
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("seed directory");
    }
    for (target, name, data) in seeds() {
        std::fs::write(fuzz_dir("seeds", target).join(name), data).expect("write a seed");
    }
}
