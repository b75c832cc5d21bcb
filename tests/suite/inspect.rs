//! `vigil inspect` against live publishers: every service found with its rate, payload size,
//! header type and last header; malformed frames counted by reason.

use crate::common;

use common::Env;
use ipc_schemas::{Signal, Source};
use serde_json::Value;
use vigil::examples::example;

fn inspect(env: &Env, seconds: &str) -> Value {
    let mut p = env.spawn(&["inspect", "--duration", seconds, "--json"]);
    let summary = p.wait_event("summary");
    assert!(p.wait().success(), "{}", p.stderr_text());
    summary
}

#[test]
fn inspect_reports_every_live_service() {
    let env = Env::new("inspect");
    let mut send = env.spawn(&[
        "ipc",
        "send",
        "--all",
        "--count",
        "200",
        "--interval-ms",
        "20",
        "--hold",
    ]);
    send.wait_event("frame");
    let summary = inspect(&env, "1.5");
    send.signal("TERM");
    assert!(send.wait().success());

    let services = summary["services"].as_array().expect("services");
    assert_eq!(services.len(), Signal::ALL.len(), "{summary}");
    for &sig in Signal::ALL {
        let s = services
            .iter()
            .find(|s| s["signal"] == sig.as_str())
            .unwrap_or_else(|| panic!("{sig:?} missing"));
        assert_eq!(s["header_type"], sig.header_type_name());
        assert!(s["frames"].as_u64().expect("frames") > 1, "{s}");
        assert!(s["rate_hz"].as_f64().expect("rate") > 0.0, "{s}");
        assert_eq!(
            s["payload_bytes_last"].as_u64().expect("bytes") as usize,
            example(sig, Source::Base, 0).payload.len(),
            "{sig:?}"
        );
        assert_eq!(s["rejected"], serde_json::json!({}), "{s}");
        assert_eq!(
            s["last_header"]["common"]["schema_version"],
            ipc_schemas::SCHEMA_VERSION
        );
    }
    let nodes = summary["nodes"].as_array().expect("nodes");
    assert!(
        nodes
            .iter()
            .any(|n| n["name"] == "vigil-send" && n["state"] == "alive"),
        "{nodes:?}"
    );
}

#[test]
fn inspect_counts_rejected_frames_by_reason() {
    let env = Env::new("inspect_bad");
    let mut send = env.spawn(&[
        "ipc",
        "send",
        "--signal",
        "hidden",
        "--corrupt",
        "zero-dim",
        "--count",
        "200",
        "--interval-ms",
        "20",
        "--hold",
    ]);
    send.wait_event("frame");
    let summary = inspect(&env, "1");
    send.signal("TERM");
    assert!(send.wait().success());
    let s = &summary["services"][0];
    assert_eq!(s["signal"], "hidden");
    let frames = s["frames"].as_u64().expect("frames");
    assert!(frames > 0);
    assert_eq!(s["rejected"]["zero_dim"].as_u64(), Some(frames), "{s}");
}
