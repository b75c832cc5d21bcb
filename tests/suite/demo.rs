//! `vigil demo` end to end: both stages pass, the run's log is complete and read back, and the
//! JSON summary says what ran.

use crate::common;

use common::Env;

#[test]
fn the_demo_runs_both_stages() {
    let env = Env::new("demo");
    let out = format!("{}/demo-out", env.root);
    let mut demo = env.spawn(&["demo", "--json", "--episodes", "2", "--out", &out]);
    assert!(demo.wait().success(), "{}", demo.stderr_text());
    let last = demo.seen.last().expect("a summary line").clone();
    assert_eq!(last["ok"], true, "{last}");
    assert_eq!(
        last["ipc_round_trip"]["received_bit_exact"],
        ipc_schemas::Signal::ALL.len()
    );
    let episodes = last["simulation"]["episodes"].as_array().expect("episodes");
    assert_eq!(episodes.len(), 2);
    assert!(
        last["simulation"]["services"]
            .as_array()
            .expect("services")
            .len()
            >= 10
    );
    let log = &last["simulation"]["log"];
    assert_eq!(log["ok"], true, "{log}");
    assert_eq!(log["read_back"]["complete"], true);
    let topics = log["read_back"]["topics"].as_object().expect("topics");
    assert!(
        topics.keys().any(|t| t.starts_with("/base/hidden_pooled/")),
        "{log}"
    );
    // The start of the run is not lost: every step of every episode is in the log.
    assert_eq!(log["every_step"], true, "{log}");
    assert_eq!(log["recorder"]["steps_missed"], 0, "{log}");
    assert_eq!(
        log["recorder"]["rejected"], 0,
        "every frame vigil published is valid: {log}"
    );
    for e in episodes {
        let got = &log["read_back"]["action_steps"][e["episode"].to_string()];
        assert_eq!(got["steps"], e["steps"], "{log}");
        assert_eq!(got["from_step_0_without_gaps"], true, "{log}");
    }
    assert!(std::path::Path::new(&format!("{out}/demo.mcap")).exists());
    // The sidecar judged every step once, and every result is in the log.
    let m = &last["simulation"]["monitor"];
    assert_eq!(m["ok"], true, "{m}");
    let steps: u64 = episodes
        .iter()
        .map(|e| e["steps"].as_u64().expect("steps"))
        .sum();
    assert_eq!(m["sidecar"]["published"].as_u64(), Some(steps), "{m}");
    assert_eq!(m["results_logged"].as_u64(), Some(steps), "{m}");
}
