//! `vigil demo` end to end: every process runs through, the log is complete, and the summary
//! says what the log holds (decisions, steps) and what the simulator reported.

use crate::common;

use common::Env;

#[test]
fn the_demo_runs_the_closed_loop_and_its_summary_matches_the_log() {
    let env = Env::new("demo");
    let out = format!("{}/demo-out", env.root);
    let mut demo = env.spawn(&[
        "demo",
        "--json",
        "--episodes",
        "4",
        "--seed",
        "8080",
        "--out",
        &out,
    ]);
    assert!(demo.wait().success(), "{}", demo.stderr_text());
    let s = demo.seen.last().expect("a summary line").clone();
    assert_eq!(s["ok"], true, "{s}");
    assert_eq!(s["processes_ok"], true, "{s}");
    assert_eq!(s["episodes"], 4);
    assert_eq!(s["log"]["complete"], true, "{s}");
    assert_eq!(s["log"]["dropped"], 0, "{s}");
    assert_eq!(
        s["log"]["rejected"], 0,
        "every frame vigil published is valid: {s}"
    );
    // Every episode's outcome, with vigil and without, in the table.
    let total: u64 = s["outcomes"]
        .as_object()
        .expect("outcomes")
        .values()
        .map(|m| m["episodes"].as_u64().expect("episodes"))
        .sum();
    assert_eq!(total, 4, "{s}");
    // The decisions the summary counts are the log's.
    let steps = s["steps"].as_u64().expect("steps");
    assert!(steps > 0);
    let by_kind: u64 = s["decisions"]
        .as_object()
        .expect("decisions")
        .values()
        .map(|v| v.as_u64().expect("count"))
        .sum();
    assert_eq!(by_kind, steps, "{s}");
    assert!(s["decisions"]["approve"].as_u64() > Some(0), "{s}");
    assert!(std::path::Path::new(&format!("{out}/demo.mcap")).exists());
    assert!(std::path::Path::new(&format!("{out}/cost.json")).exists());
    assert!(
        s["latency"]["router_step"]["count"].as_u64() > Some(0),
        "{s}"
    );
}
