//! A head keeps nothing from a call: the bytes allocated during `Head::run` less those freed
//! stay where they were, call after call, for each shipped head on tract. Found by the
//! 62-minute soak (the sidecar's RSS grew ≈ 600 B per call, 49.5 → 95.7 MB): `ort` 2.0.0-rc.14
//! leaks the type information it fetches for each output tensor of `Session::run`, which vigil
//! therefore no longer calls (`vigil::heads` runs the graph through the API table itself).

use std::path::PathBuf;

use vigil::heads::{Backend, Head};

use crate::counting;

const CALLS: usize = 400;

fn kept_per_call(kind: &str) -> f64 {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("monitor-models/tiny");
    let mut head = Head::load(&dir.join(format!("{kind}.json")), &Backend::Tract).expect("load");
    let x: Vec<f32> = (0..head.dim())
        .map(|i| (i % 7) as f32 * 0.1 - 0.3)
        .collect();
    // Warm-up: whatever the backend builds once (plans, scratch) is built here.
    for _ in 0..20 {
        head.run(&x).expect("warm");
    }
    let before = counting::live_bytes();
    counting::count(true);
    // Every call must score: a head that fails each call would keep nothing, and pass.
    let scored = (0..CALLS).filter(|_| head.run(&x).is_ok()).count();
    counting::count(false);
    assert_eq!(
        scored, CALLS,
        "{kind}: only {scored} of {CALLS} calls scored"
    );
    (counting::live_bytes() - before) as f64 / CALLS as f64
}

#[test]
fn a_head_run_keeps_no_memory() {
    let _serial = counting::serial();
    let mut kept = Vec::new();
    for kind in ["probe", "safe_lstm", "safe_mlp"] {
        kept.push((kind, kept_per_call(kind)));
    }
    println!("bytes kept per Head::run: {kept:?}");
    assert!(
        kept.iter().all(|(_, bytes)| *bytes == 0.0),
        "a head keeps memory call after call: {kept:?} bytes per call"
    );
}
