//! `vigil demo` end to end: every process runs through, the log is complete, and the summary
//! says what the log holds (decisions, steps) and what the simulator reported.

use crate::common;

use common::Env;

/// `vigil demo --json` with its output in the test's root; the process and that directory.
fn spawn_demo(env: &Env, episodes: &str, seed: &str) -> (common::Proc, String) {
    let out = format!("{}/demo-out", env.root);
    let demo = env.spawn(&[
        "demo",
        "--json",
        "--episodes",
        episodes,
        "--seed",
        seed,
        "--out",
        &out,
    ]);
    (demo, out)
}

/// The summary's decisions of every kind, added up.
fn decisions(s: &serde_json::Value) -> u64 {
    s["decisions"]
        .as_object()
        .expect("decisions")
        .values()
        .map(|v| v.as_u64().expect("count"))
        .sum()
}

#[test]
fn the_demo_runs_the_closed_loop_and_its_summary_matches_the_log() {
    let env = Env::new("demo");
    let (mut demo, out) = spawn_demo(&env, "4", "8080");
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
    let by_kind = decisions(&s);
    assert_eq!(by_kind, steps, "{s}");
    assert!(s["decisions"]["approve"].as_u64() > Some(0), "{s}");
    assert!(std::path::Path::new(&format!("{out}/demo.mcap")).exists());
    assert!(std::path::Path::new(&format!("{out}/cost.json")).exists());
    assert!(
        s["latency"]["router_step"]["count"].as_u64() > Some(0),
        "{s}"
    );
}

/// Ctrl-C on the demo ends its episodes early and shuts everything down in order: a clean
/// exit that says it was interrupted, a whole log, every step's decision in it.
#[test]
fn an_interrupted_demo_ends_early_and_cleanly() {
    let env = Env::new("demo_interrupted");
    let (mut demo, out) = spawn_demo(&env, "500", "8081");
    // Interrupt once the log holds steps' frames (start-up writes ≈ 40 KB of schemas and
    // stats), so the loop is running: an interrupt during start-up is a failed start.
    let log = std::path::PathBuf::from(format!("{out}/demo.mcap"));
    let begun = std::time::Instant::now();
    while std::fs::metadata(&log).map_or(0, |m| m.len()) < 256 * 1024 {
        assert!(
            begun.elapsed() < std::time::Duration::from_secs(300),
            "no log after 300 s: {}",
            demo.stderr_text()
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    demo.signal("INT");
    assert!(demo.wait().success(), "{}", demo.stderr_text());
    let s = demo.seen.last().expect("a summary line").clone();
    assert_eq!(s["interrupted"], true, "{s}");
    assert_eq!(s["ok"], true, "{s}");
    assert_eq!(s["log"]["complete"], true, "{s}");
    let episodes = s["episodes"].as_u64().expect("episodes");
    assert!(episodes < 500, "{s}");
    let by_kind = decisions(&s);
    assert_eq!(by_kind, s["steps"].as_u64().expect("steps"), "{s}");
}
