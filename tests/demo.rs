//! `vigil demo` end to end: both stages pass and the JSON summary says what ran.

mod common;

use common::Env;

#[test]
fn the_demo_runs_both_stages() {
    let env = Env::new("demo");
    let mut demo = env.spawn(&["demo", "--json", "--episodes", "2"]);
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
}
