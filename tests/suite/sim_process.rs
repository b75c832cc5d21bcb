//! `vigil sim` as a process: `vigil inspect` sees every service at the openvla shapes (and no
//! attention services with `--without-attention`), re-run requests are answered with the
//! right semantics, the stronger model answers on its own source, and bad arguments are
//! refused.

use crate::common;

use core::time::Duration;

use common::Env;
use ipc_schemas::*;
use vigil::ipc::{create_node, IpcEnv, SignalPublisher, SignalSubscriber};

fn ipc_env(env: &Env) -> IpcEnv {
    IpcEnv {
        config_file: None,
        prefix: Some(env.iox_prefix.clone()),
        root: Some(env.root.clone()),
    }
}

#[test]
fn inspect_sees_every_simulated_service_with_openvla_sizes() {
    let env = Env::new("sim_inspect");
    let mut sim = env.spawn(&["sim", "--profile", "openvla", "--hz", "20"]);
    sim.wait_event("ready");
    let mut inspect = env.spawn(&["inspect", "--duration", "3", "--json"]);
    let summary = inspect.wait_event("summary");
    assert!(inspect.wait().success(), "{}", inspect.stderr_text());
    sim.signal("TERM");
    assert!(sim.wait().success(), "{}", sim.stderr_text());

    let services = summary["services"].as_array().expect("services");
    let find = |n: &str| {
        services
            .iter()
            .find(|s| s["name"] == format!("{}/robot0/{n}", env.prefix))
            .unwrap_or_else(|| panic!("{n} missing: {summary}"))
    };
    let (n_vis, d, heads, hd, n_act) = (256u64, 4096u64, 32u64, 128u64, 7u64);
    let expected = [
        ("base/hidden/8", d * 4),
        ("base/hidden/16", d * 4),
        ("base/hidden/31", d * 4),
        ("base/k_vis/8", n_vis * heads * hd * 4 + n_vis * 4),
        ("base/k_vis/16", n_vis * heads * hd * 4 + n_vis * 4),
        // Q, the positions and the log-sum-exp per (row, head).
        (
            "base/q_act/8",
            n_act * heads * hd * 4 + n_act * 4 + n_act * heads * 4,
        ),
        (
            "base/q_act/16",
            n_act * heads * hd * 4 + n_act * 4 + n_act * heads * 4,
        ),
        ("base/action", 7 * 4),
        ("base/truth", 0),
        ("shared/robot_state", 0),
    ];
    for (n, bytes) in expected {
        let s = find(n);
        assert_eq!(s["payload_bytes_last"].as_u64(), Some(bytes), "{n}");
        assert!(s["frames"].as_u64().expect("frames") > 2, "{n}: {s}");
        assert!(s["rate_hz"].as_f64().expect("rate") > 0.0, "{n}");
        assert_eq!(s["rejected"], serde_json::json!({}), "{n}: {s}");
    }
    assert!(find("base/context")["frames"].as_u64().expect("frames") >= 1);
    assert!(find("shared/episode")["frames"].as_u64().expect("frames") >= 1);
    assert_eq!(find("base/k_vis/16")["last_header"]["n_cameras"], 1);
}

/// `--without-attention` offers no `k_vis`/`q_act` services and publishes everything else.
#[test]
fn without_attention_offers_no_attention_services() {
    let env = Env::new("sim_noatt");
    let mut sim = env.spawn(&[
        "sim",
        "--profile",
        "tiny",
        "--hz",
        "20",
        "--without-attention",
    ]);
    sim.wait_event("ready");
    let mut inspect = env.spawn(&["inspect", "--duration", "2", "--json"]);
    let summary = inspect.wait_event("summary");
    assert!(inspect.wait().success(), "{}", inspect.stderr_text());
    sim.signal("TERM");
    assert!(sim.wait().success(), "{}", sim.stderr_text());
    let names: Vec<&str> = summary["services"]
        .as_array()
        .expect("services")
        .iter()
        .filter_map(|s| s["name"].as_str())
        .collect();
    let has = |n: &str| names.iter().any(|x| x.ends_with(n));
    assert!(
        has("/base/hidden/1") && has("/base/action") && has("/base/truth"),
        "{names:?}"
    );
    assert!(
        !names
            .iter()
            .any(|x| x.contains("/k_vis/") || x.contains("/q_act/")),
        "{names:?}"
    );
}

/// Waits for the next `action` frame, or None.
fn next_action(sub: &SignalSubscriber<ActionHeader>) -> Option<(ActionHeader, Vec<u8>)> {
    let deadline = std::time::Instant::now() + common::HANG_GUARD;
    while std::time::Instant::now() < deadline {
        sub.wait(Duration::from_millis(100));
        if let Ok(Some(s)) = sub.receive() {
            return Some((*s.header(), s.payload().to_vec()));
        }
    }
    None
}

fn rerun(common: Common, observation: ObservationMode) -> RerunHeader {
    RerunHeader {
        common,
        observation: observation.into(),
        sampling: Sampling::Greedy.into(),
        deadline_ns: u64::MAX,
        ..Default::default()
    }
}

/// Sends a re-run request for `c` and returns its answer, or None when the sim moved on to
/// a later step first (a request that arrives after its step ended is ignored, by design).
fn ask(
    reruns: &SignalPublisher<RerunHeader>,
    actions: &SignalSubscriber<ActionHeader>,
    c: Common,
    observation: ObservationMode,
) -> Option<(ActionHeader, Vec<u8>)> {
    reruns.send(&rerun(c, observation), &[]).expect("send");
    loop {
        let (h, p) = next_action(actions).expect("an action");
        if h.common.step > c.step || h.common.episode != c.episode {
            return None;
        }
        if (h.common.step, h.common.attempt) == (c.step, c.attempt) {
            return Some((h, p));
        }
    }
}

#[test]
fn reruns_are_answered_with_their_semantics() {
    let env = Env::new("sim_rerun");
    let mut sim = env.spawn(&["sim", "--profile", "pi0", "--hz", "2"]);
    sim.wait_event("ready");
    let node = create_node("test-router", &ipc_env(&env))
        .expect("node")
        .node;
    let base = |s| service_name(&env.prefix, "robot0", Some(Source::Base), s, None).expect("name");
    let actions =
        SignalSubscriber::<ActionHeader>::open(&node, &base(Signal::Action)).expect("sub");
    let reruns = SignalPublisher::<RerunHeader>::open(&node, &base(Signal::Rerun), 0).expect("pub");
    // On a loaded machine a request can miss its step's period: try on later steps, without
    // any assumption about time.
    let mut answered = false;
    for _ in 0..20 {
        let (first, payload) = next_action(&actions).expect("a first attempt");
        if first.common.attempt != 0 {
            continue;
        }
        let mut c = first.common;
        c.attempt = 1;
        let Some((_, same)) = ask(&reruns, &actions, c, ObservationMode::Same) else {
            continue;
        };
        assert_eq!(
            same, payload,
            "same observation + greedy reproduces the chunk bit for bit"
        );
        c.attempt = 2;
        let Some((_, other)) = ask(&reruns, &actions, c, ObservationMode::Fresh) else {
            continue;
        };
        assert_ne!(other, payload, "a fresh observation draws a new chunk");
        answered = true;
        break;
    }
    assert!(answered, "no step had both re-runs answered in 20 tries");
    sim.signal("INT");
    assert!(sim.wait().success());
}

#[test]
fn the_stronger_model_answers_on_its_own_source() {
    let env = Env::new("sim_strong");
    let mut base = env.spawn(&["sim", "--profile", "tiny", "--hz", "5"]);
    base.wait_event("ready");
    let mut strong = env.spawn(&["sim", "--profile", "tiny", "--role", "strong"]);
    strong.wait_event("ready");
    let node = create_node("test-router", &ipc_env(&env))
        .expect("node")
        .node;
    let name = |src, s| service_name(&env.prefix, "robot0", Some(src), s, None).expect("name");
    let base_actions =
        SignalSubscriber::<ActionHeader>::open(&node, &name(Source::Base, Signal::Action))
            .expect("sub");
    let strong_actions =
        SignalSubscriber::<ActionHeader>::open(&node, &name(Source::Strong, Signal::Action))
            .expect("sub");
    let reruns =
        SignalPublisher::<RerunHeader>::open(&node, &name(Source::Strong, Signal::Rerun), 0)
            .expect("pub");
    let (first, _) = next_action(&base_actions).expect("a base attempt");
    let mut c = first.common;
    c.source = Source::Strong.into();
    c.attempt = 1;
    // The stronger model may not have seen the episode start yet: ask until it answers.
    let mut answer = None;
    for _ in 0..50 {
        reruns
            .send(&rerun(c, ObservationMode::Fresh), &[])
            .expect("send");
        if let Some(a) = next_action_within(&strong_actions, Duration::from_millis(300)) {
            answer = Some(a);
            break;
        }
    }
    let (h, _) = answer.expect("the stronger model answered");
    assert_eq!(
        (h.common.source, h.common.episode, h.common.step),
        (
            u32::from(Source::Strong),
            first.common.episode,
            first.common.step
        )
    );
    for p in [&mut base, &mut strong] {
        p.signal("TERM");
        assert!(p.wait().success(), "{}", p.stderr_text());
    }
}

fn next_action_within(
    sub: &SignalSubscriber<ActionHeader>,
    t: Duration,
) -> Option<(ActionHeader, Vec<u8>)> {
    sub.wait(t);
    sub.receive()
        .ok()
        .flatten()
        .map(|s| (*s.header(), s.payload().to_vec()))
}

#[test]
fn bad_arguments_are_refused() {
    let env = Env::new("sim_bad");
    let out = env
        .vigil(&["sim", "--profile", "gpt4"])
        .output()
        .expect("run");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown profile \"gpt4\""));
    let out = env.vigil(&["sim", "--hz", "0"]).output().expect("run");
    assert_eq!(out.status.code(), Some(2));
    let out = env
        .vigil(&["sim", "--policy", "/nonexistent/policy.toml"])
        .output()
        .expect("run");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/policy.toml"));
}
