//! The IPC layer with real processes and real shared memory: every signal round-trips bit for
//! bit, subscribers wake on events, malformed frames are rejected with their reason while the
//! receiver keeps running, publishers are exclusive, and dead or stopped processes leave
//! nothing behind that blocks a restart.

use crate::common;

use std::collections::BTreeMap;

use common::Env;
use ipc_schemas::Signal;
use serde_json::Value;
use vigil::examples::{example_model_id, Corruption};

fn model() -> String {
    format!("{:x}", example_model_id())
}

fn by_service(frames: &[Value]) -> BTreeMap<String, (String, String)> {
    frames
        .iter()
        .map(|f| {
            (
                f["service"].as_str().expect("service").to_string(),
                (
                    f["header_hex"].as_str().expect("hex").to_string(),
                    f["payload_hex"].as_str().expect("hex").to_string(),
                ),
            )
        })
        .collect()
}

#[test]
fn every_signal_round_trips_bit_exact_between_processes() {
    for source in ["base", "strong"] {
        let env = Env::new("roundtrip");
        let n = Signal::ALL.len().to_string();
        let mut echo = env.spawn(&[
            "ipc",
            "echo",
            "--all",
            "--source",
            source,
            "--model-id",
            &model(),
            "--count",
            &n,
        ]);
        echo.wait_event("ready");
        let mut send = env.spawn(&["ipc", "send", "--all", "--source", source]);
        send.wait_event("summary");
        assert!(send.wait().success());
        echo.wait_event("summary");
        assert!(echo.wait().success(), "{}", echo.stderr_text());

        let sent = by_service(&send.frames());
        let got = by_service(&echo.frames());
        assert_eq!(sent.len(), Signal::ALL.len());
        assert_eq!(got, sent, "received frames differ from sent frames");
        for f in echo.frames() {
            assert_eq!(f["valid"], true, "{f}");
        }
        // Per-source services carry the source in their name; robot-wide ones do not.
        assert!(sent
            .keys()
            .any(|k| k.ends_with(&format!("/{source}/hidden/8"))));
        assert!(sent.keys().any(|k| k.ends_with("/shared/command")));
    }
}

#[test]
fn a_blocked_subscriber_wakes_on_each_send() {
    let env = Env::new("wake");
    let mut echo = env.spawn(&["ipc", "echo", "--signal", "action", "--count", "5"]);
    echo.wait_event("ready");
    let mut send = env.spawn(&[
        "ipc",
        "send",
        "--signal",
        "action",
        "--count",
        "5",
        "--interval-ms",
        "100",
    ]);
    let summary = echo.wait_event("summary");
    assert!(echo.wait().success());
    assert!(send.wait().success());
    // The echo waits only on the event service (no timer, no polling): it wakes only when
    // something was sent, so at most once per send, plus the notifier-created and -dropped
    // events of the publisher coming and going. On a loaded machine two sends may fall into
    // one wake-up; never does a wake-up find nothing new, and every event is counted.
    assert_eq!(summary["received"], 5);
    assert_eq!(summary["sent_events"], 5, "{summary}");
    let data = summary["data_wakeups"].as_u64().expect("data_wakeups");
    assert!((1..=5).contains(&data), "{summary}");
    let all = summary["wakeups"].as_u64().expect("wakeups");
    assert!(all <= data + 2, "woken without events: {summary}");
    let wakes: Vec<u64> = echo
        .frames()
        .iter()
        .map(|f| f["wake"].as_u64().expect("wake"))
        .collect();
    assert_eq!(wakes.len(), 5);
    assert!(wakes.windows(2).all(|w| w[0] <= w[1]), "{wakes:?}");
    assert_eq!(
        wakes.last().copied(),
        Some(data - 1),
        "the last frame came in the last data wake-up"
    );
}

#[test]
fn malformed_frames_are_rejected_with_their_reason_and_the_receiver_keeps_running() {
    let env = Env::new("malformed");
    let signals = ["hidden", "k_vis", "q_act", "action"];
    let corruptions = Corruption::ALL;
    let per_signal: Vec<String> = signals
        .iter()
        .flat_map(|s| ["--signal".to_string(), s.to_string()])
        .collect();
    let expected = (corruptions.len() + 1) * signals.len();
    let mut args = vec!["ipc", "echo", "--model-id"];
    let m = model();
    args.push(&m);
    let count = expected.to_string();
    args.extend(["--count", &count]);
    args.extend(per_signal.iter().map(String::as_str));
    let mut echo = env.spawn(&args);
    echo.wait_event("ready");

    // One sender for every corruption (in order), then one valid frame per signal: after every
    // kind of bad frame, a good one is still received and accepted.
    let names: Vec<String> = corruptions
        .iter()
        .map(|c| {
            serde_json::to_value(c)
                .expect("json")
                .as_str()
                .expect("name")
                .replace('_', "-")
        })
        .collect();
    let mut a = vec!["ipc", "send", "--then-valid", "--interval-ms", "50"];
    for n in &names {
        a.extend(["--corrupt", n]);
    }
    a.extend(per_signal.iter().map(String::as_str));
    let mut send = env.spawn(&a);
    assert!(send.wait().success(), "{}", send.stderr_text());

    let summary = echo.wait_event("summary");
    assert!(echo.wait().success(), "{}", echo.stderr_text());
    let frames = echo.frames();
    assert_eq!(frames.len(), expected);
    for (i, c) in corruptions.iter().enumerate() {
        for f in &frames[i * signals.len()..(i + 1) * signals.len()] {
            assert_eq!(f["valid"], false, "{c:?}: {f}");
            assert_eq!(f["error_kind"], c.expected_kind(), "{c:?}: {}", f["error"]);
        }
    }
    for f in &frames[corruptions.len() * signals.len()..] {
        assert_eq!(f["valid"], true, "{f}");
    }
    let rejected: u64 = summary["rejected"]
        .as_object()
        .expect("map")
        .values()
        .map(|v| v.as_u64().unwrap_or(0))
        .sum();
    assert_eq!(rejected as usize, corruptions.len() * signals.len());
}

#[test]
fn a_second_publisher_on_a_signal_is_refused() {
    let env = Env::new("exclusive");
    let mut first = env.spawn(&["ipc", "send", "--signal", "hidden", "--hold"]);
    first.wait_event("ready");
    let mut second = env.spawn(&["ipc", "send", "--signal", "hidden"]);
    let status = second.wait();
    assert_eq!(status.code(), Some(1));
    let err = second.stderr_text();
    assert!(
        err.contains("cannot create a publisher") && err.contains("ExceedsMaxSupportedPublishers"),
        "{err}"
    );
    // The first publisher is unaffected and still delivers.
    first.signal("TERM");
    assert!(first.wait().success());
}

fn nodes(env: &Env) -> Vec<Value> {
    let out = env
        .vigil(&["ipc", "nodes", "--json"])
        .output()
        .expect("nodes");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str::<Value>(text.trim())
        .expect("json")
        .as_array()
        .expect("array")
        .clone()
}

fn count_state(nodes: &[Value], state: &str) -> usize {
    nodes.iter().filter(|n| n["state"] == state).count()
}

#[test]
fn a_killed_publisher_is_cleaned_up_and_a_restarted_one_works() {
    let env = Env::new("sigkill");
    let mut echo = env.spawn(&["ipc", "echo", "--signal", "action", "--count", "2"]);
    echo.wait_event("ready");
    let mut victim = env.spawn(&["ipc", "send", "--signal", "action", "--hold"]);
    victim.wait_event("frame");
    victim.signal("KILL");
    let _ = victim.wait();
    let before = nodes(&env);
    assert_eq!(count_state(&before, "dead"), 1, "{before:?}");

    // A new publisher on the same exclusive service: its start-up removes the dead node's
    // resources, or it would be refused as a second publisher.
    let mut restarted = env.spawn(&["ipc", "send", "--signal", "action", "--seed", "5"]);
    assert!(restarted.wait().success(), "{}", restarted.stderr_text());
    assert!(restarted
        .stderr_text()
        .contains("removed the stale resources of 1 dead node"));
    let summary = echo.wait_event("summary");
    assert!(echo.wait().success());
    assert_eq!(summary["received"], 2);
    assert_eq!(
        summary["dead_publishers"], 1,
        "the listener learned of the dead publisher: {summary}"
    );
    let after = nodes(&env);
    assert_eq!(count_state(&after, "dead"), 0, "{after:?}");

    // Every vigil process logs the clean-up its start-up did, not only the IPC tools.
    let mut victim = env.spawn(&["ipc", "send", "--signal", "action", "--hold"]);
    victim.wait_event("frame");
    victim.signal("KILL");
    let _ = victim.wait();
    let mut inspect = env.spawn(&["inspect", "--duration", "0.1", "--json"]);
    assert!(inspect.wait().success(), "{}", inspect.stderr_text());
    assert!(
        inspect
            .stderr_text()
            .contains("vigil-inspect: removed the stale resources of 1 dead node"),
        "{}",
        inspect.stderr_text()
    );
}

#[test]
fn sigterm_and_sigint_end_processes_cleanly() {
    let env = Env::new("sigterm");
    let mut echo = env.spawn(&["ipc", "echo", "--signal", "rerun"]);
    echo.wait_event("ready");
    let mut send = env.spawn(&["ipc", "send", "--signal", "rerun", "--hold"]);
    send.wait_event("frame");
    assert_eq!(count_state(&nodes(&env), "alive"), 2);
    send.signal("TERM");
    assert!(send.wait().success(), "{}", send.stderr_text());
    assert_eq!(
        send.seen.last().map(|v| v["event"].clone()),
        Some("summary".into())
    );
    echo.signal("INT");
    assert!(echo.wait().success(), "{}", echo.stderr_text());
    assert_eq!(
        echo.seen.last().map(|v| v["event"].clone()),
        Some("summary".into())
    );
    // Both dropped their ports and nodes: no node is left, alive or dead, and the only shared
    // memory left is iceoryx2's global management segment.
    assert!(nodes(&env).is_empty());
    let left: Vec<String> = env
        .shm_files()
        .into_iter()
        .filter(|f| !f.ends_with(".global_mgmt"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

#[test]
fn another_unix_user_cannot_open_the_services() {
    if !common::needs_root(
        "another_unix_user_cannot_open_the_services",
        "creating a throwaway user",
    ) {
        return;
    }
    let user = "vigil-intruder";
    let exists = std::process::Command::new("id")
        .arg(user)
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if !exists {
        let ok = std::process::Command::new("useradd")
            .args([
                "--system",
                "--no-create-home",
                "--shell",
                "/usr/sbin/nologin",
                user,
            ])
            .status()
            .map(|s| s.success())
            .unwrap_or(false);
        assert!(ok, "useradd failed");
    }
    let env = Env::new("intruder");
    let mut owner = env.spawn(&["ipc", "send", "--signal", "action", "--hold"]);
    owner.wait_event("ready");

    // A copy of the binary the other user may execute.
    let dir = format!("{}-bin", env.root);
    std::fs::create_dir_all(&dir).expect("dir");
    let exe = format!("{dir}/vigil");
    std::fs::copy(env!("CARGO_BIN_EXE_vigil"), &exe).expect("copy");
    let _ = std::process::Command::new("chmod")
        .args(["755", &dir, &exe])
        .status();
    let out = std::process::Command::new("runuser")
        .args([
            "-u",
            user,
            "--",
            &exe,
            "ipc",
            "echo",
            "--signal",
            "action",
            "--count",
            "1",
            "--timeout-s",
            "2",
            "--prefix",
            &env.prefix,
        ])
        .env("VIGIL_IOX2_ROOT", &env.root)
        .env("VIGIL_IOX2_PREFIX", &env.iox_prefix)
        .output()
        .expect("runuser");
    let _ = std::fs::remove_dir_all(&dir);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        out.status.code(),
        Some(1),
        "the other user got in: {stderr}"
    );
    assert!(
        stderr.contains("cannot create the iceoryx2 node") || stderr.contains("cannot open"),
        "{stderr}"
    );
    assert!(!String::from_utf8_lossy(&out.stdout).contains("\"ready\""));
    owner.signal("TERM");
    assert!(owner.wait().success());
}

#[test]
fn a_late_subscriber_gets_the_kept_history_of_an_idle_publisher() {
    let env = Env::new("history");
    let mut send = env.spawn(&["ipc", "send", "--signal", "context", "--hold"]);
    // Sent before any subscriber exists: only the kept history can deliver it.
    let sent = send.wait_event("frame");
    assert_eq!(sent["subscribers"], 0, "{sent}");
    let mut echo = env.spawn(&[
        "ipc",
        "echo",
        "--signal",
        "context",
        "--count",
        "1",
        "--timeout-s",
        "30",
    ]);
    let summary = echo.wait_event("summary");
    assert!(echo.wait().success(), "{}", echo.stderr_text());
    assert_eq!(summary["received"], 1, "{summary}");
    let got = &echo.frames()[0];
    assert_eq!(got["header_hex"], sent["header_hex"]);
    assert_eq!(got["valid"], true, "{got}");
    send.signal("TERM");
    assert!(send.wait().success());
}

/// `SignalSubscriber::wait` returns for every timeout with nothing coming, the sub-microsecond
/// ones included (iceoryx2's listener truncates to whole microseconds and blocks for ever on
/// zero). Each wait runs on a thread the test only waits for within the hang guard.
#[test]
fn a_listener_wait_returns_for_every_timeout() {
    use std::time::{Duration, Instant};
    let env = Env::new("wait_timeouts");
    let ipc = vigil::ipc::IpcEnv {
        config_file: None,
        prefix: Some(env.iox_prefix.clone()),
        root: Some(env.root.clone()),
    };
    let name = ipc_schemas::service_name(&env.prefix, "robot0", None, Signal::Operator, None)
        .expect("name");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let node = vigil::ipc::create_node("wait-test", &ipc)
            .expect("node")
            .node;
        let sub = vigil::ipc::SignalSubscriber::<ipc_schemas::OperatorHeader>::open(&node, &name)
            .expect("subscriber");
        for nanos in [0u64, 1, 999, 1_000, 1_001, 1_500, 20_000_000] {
            let t = Instant::now();
            let w = sub.wait(Duration::from_nanos(nanos));
            let _ = tx.send((nanos, t.elapsed(), w.sent));
        }
    });
    for want in [0u64, 1, 999, 1_000, 1_001, 1_500, 20_000_000] {
        let (nanos, took, sent) = rx
            .recv_timeout(common::HANG_GUARD)
            .unwrap_or_else(|_| panic!("a wait after {want} ns never returned"));
        assert_eq!((nanos, sent), (want, 0));
        if nanos >= 20_000_000 {
            // Slept, not skipped (a lower bound: no scheduler makes it shorter).
            assert!(took >= Duration::from_millis(19), "{took:?}");
        }
    }
    assert_eq!(vigil::ipc::ports::listener_timeout(Duration::ZERO), None);
    assert_eq!(
        vigil::ipc::ports::listener_timeout(Duration::from_nanos(999)),
        Some(Duration::from_micros(1))
    );
    assert_eq!(
        vigil::ipc::ports::listener_timeout(Duration::from_nanos(1_001)),
        Some(Duration::from_micros(2))
    );
}
