//! `vigil sidecar` as a process beside `vigil sim`, over real iceoryx2 shared memory: every
//! attempt gets exactly one `monitor` result carrying its chunk's digest, with M_t on
//! `attention_map` and latency histograms on `stats`; a flood of garbage and oversized frames
//! from a raw publisher is counted, never scored `safe`, and does not stop it; a publisher
//! killed with SIGKILL is reported dead; bad model directories and thresholds exit 2.

use crate::common;

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use common::{Env, HANG_GUARD};
use ipc_schemas::*;
use vigil::ipc::{create_node, IpcEnv, SignalPublisher, SignalSubscriber};

const MODELS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/monitor-models/tiny");

fn ipc_env(env: &Env) -> IpcEnv {
    IpcEnv {
        config_file: None,
        prefix: Some(env.iox_prefix.clone()),
        root: Some(env.root.clone()),
    }
}

fn name(env: &Env, source: Option<Source>, signal: Signal, layer: Option<u32>) -> String {
    service_name(&env.prefix, "robot0", source, signal, layer).expect("name")
}

type Key = (u64, u64, u32);

fn key(c: &Common) -> Key {
    (c.episode, c.step, c.attempt)
}

fn sidecar(env: &Env, extra: &[&str]) -> common::Proc {
    let mut args = vec!["sidecar", "--models", MODELS, "--stats-ms", "200", "--json"];
    args.extend_from_slice(extra);
    let mut p = env.spawn(&args);
    p.wait_event("sidecar");
    p
}

#[test]
fn every_attempt_gets_one_result_with_its_chunks_digest() {
    let env = Env::new("sidecar_e2e");
    let node = create_node("test", &ipc_env(&env)).expect("node").node;
    let actions = SignalSubscriber::<ActionHeader>::open(
        &node,
        &name(&env, Some(Source::Base), Signal::Action, None),
    )
    .expect("action");
    let results = SignalSubscriber::<MonitorHeader>::open(
        &node,
        &name(&env, Some(Source::Base), Signal::Monitor, None),
    )
    .expect("monitor");
    let maps = SignalSubscriber::<AttentionMapHeader>::open(
        &node,
        &name(&env, Some(Source::Base), Signal::AttentionMap, None),
    )
    .expect("attention_map");
    let stats =
        SignalSubscriber::<StatsHeader>::open(&node, &name(&env, None, Signal::Stats, None))
            .expect("stats");
    let hist = std::path::PathBuf::from(&env.root).join("sidecar.hlog");
    std::fs::create_dir_all(&env.root).expect("root");
    let mut side = sidecar(&env, &["--hist-log", hist.to_str().expect("utf-8")]);
    let mut sim = env.spawn(&[
        "sim",
        "--profile",
        "tiny",
        "--hz",
        "40",
        "--episodes",
        "2",
        "--seed",
        "3",
    ]);

    let mut digests: BTreeMap<Key, u64> = BTreeMap::new();
    let mut got: BTreeMap<Key, Vec<MonitorHeader>> = BTreeMap::new();
    let (mut n_maps, mut n_stats, mut stage_latencies) = (0, 0, 0);
    let mut sim_done = false;
    let start = Instant::now();
    loop {
        while let Some(a) = actions.receive().expect("receive") {
            let d = hash::chunk_digest(&a.header().common, a.payload());
            digests.insert(key(&a.header().common), d);
        }
        while let Some(m) = results.receive().expect("receive") {
            got.entry(key(&m.header().common))
                .or_default()
                .push(*m.header());
        }
        while let Some(m) = maps.receive().expect("receive") {
            let v = validate::validate_attention_map(
                m.header(),
                m.payload(),
                &validate::Limits::default(),
                &validate::Expect {
                    source: None,
                    model_id: None,
                },
            );
            assert_eq!(v, Ok(()), "an attention_map frame validates");
            let sum: f32 = m
                .payload()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .sum();
            assert!((sum - 1.0).abs() < 1e-3, "M_t sums to 1: {sum}");
            n_maps += 1;
        }
        while let Some(s) = stats.receive().expect("receive") {
            if s.header().process == ProcessKind::Sidecar as u32 {
                n_stats += 1;
                stage_latencies += vigil::logfile::stats::stage_latencies(s.header(), s.payload())
                    .iter()
                    .filter(|r| r.is_ok())
                    .count();
            }
        }
        if !sim_done && sim.child.try_wait().expect("try_wait").is_some() {
            sim_done = true;
        }
        // Once the sim is gone its last frames are read; done when every chunk is judged.
        if sim_done && digests.keys().all(|k| got.contains_key(k)) {
            break;
        }
        assert!(
            start.elapsed() < HANG_GUARD,
            "not every chunk was judged: {} chunks, {} results",
            digests.len(),
            got.len()
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    assert!(sim.wait().success(), "{}", sim.stderr_text());
    side.signal("TERM");
    let summary = side.wait_event("summary");
    assert!(side.wait().success(), "{}", side.stderr_text());

    assert!(digests.len() > 10, "{} chunks", digests.len());
    for (k, d) in &digests {
        let r = got
            .get(k)
            .unwrap_or_else(|| panic!("no result for {k:?}: {summary}"));
        assert_eq!(r.len(), 1, "{k:?}: {} results", r.len());
        let m = &r[0];
        assert_eq!(m.chunk_digest, *d, "{k:?}");
        assert_eq!(m.thresholds_version, 1);
        assert_eq!(
            m.reasons & (Reason::MISSING_INPUT | Reason::DEADLINE_MISSED | Reason::REJECTED_INPUT),
            0,
            "{k:?}: {m:?}"
        );
        let want = Validity::DISTANCE | Validity::SAFE;
        assert_eq!(m.valid & want, want, "{k:?}: {m:?}");
        assert!(m.compute_ns[3] > 0, "compute time is measured");
    }
    assert_eq!(got.len(), digests.len(), "no result without its chunk");
    assert!(
        n_maps * 10 >= digests.len() * 9,
        "{n_maps} maps for {} chunks",
        digests.len()
    );
    assert!(
        n_stats >= 2 && stage_latencies >= 6,
        "{n_stats} stats, {stage_latencies} histograms"
    );
    assert_eq!(summary["join"]["holes"], 0, "{summary}");
    assert_eq!(
        summary["published"].as_u64(),
        Some(digests.len() as u64),
        "{summary}"
    );
    let critical = &summary["latency"]["critical_path"];
    assert_eq!(
        critical["count"].as_u64(),
        Some(digests.len() as u64),
        "{summary}"
    );
    let log = std::fs::read_to_string(&hist).expect("histogram log");
    assert!(
        log.lines().any(|l| l.starts_with("Tag=critical_path,")),
        "{log}"
    );
}

#[test]
fn a_flood_of_garbage_is_counted_never_safe_and_the_sidecar_goes_on() {
    let env = Env::new("sidecar_flood");
    let node = create_node("test", &ipc_env(&env)).expect("node").node;
    let results = SignalSubscriber::<MonitorHeader>::open(
        &node,
        &name(&env, Some(Source::Base), Signal::Monitor, None),
    )
    .expect("monitor");
    let mut side = sidecar(&env, &["--deadline-ms", "50"]);
    {
        let hidden = SignalPublisher::<HiddenHeader>::open(
            &node,
            &name(&env, Some(Source::Base), Signal::Hidden, Some(2)),
            1 << 16,
        )
        .expect("hidden");
        let action = SignalPublisher::<ActionHeader>::open(
            &node,
            &name(&env, Some(Source::Base), Signal::Action, None),
            1 << 12,
        )
        .expect("action");
        let id = vigil::sim::signals::sim_model_id("tiny", 2);
        for k in 0..400u64 {
            let mut h = HiddenHeader {
                common: Common::new(Source::Base, 7, k, 0),
                layer: 2,
                dtype: Dtype::F32 as u32,
                n_tokens: 1,
                dim: 64,
                pooled: 1,
                ..Default::default()
            };
            h.common.model_id = id;
            let mut payload = vec![0u8; 256];
            match k % 5 {
                // A NaN among the features.
                0 => payload[..4].copy_from_slice(&f32::NAN.to_le_bytes()),
                // A length the header does not state.
                1 => payload.resize(1 << 15, 7),
                // Dims above every limit.
                2 => h.dim = u32::MAX,
                // Another schema.
                3 => h.common.schema_version = 99,
                // Another model.
                _ => h.common.model_id ^= 1,
            }
            hidden.send(&h, &payload).expect("send");
            // Random bytes as an action header.
            let mut a = ActionHeader {
                common: Common::new(Source::Base, 7, k, 0),
                chunk_len: (k as u32).wrapping_mul(2654435761),
                action_dim: 9999,
                ..Default::default()
            };
            a.common.payload_len = 3;
            action.send_verbatim(&a, &[1, 2, 3]).expect("send");
            if k % 8 == 7 {
                std::thread::sleep(Duration::from_millis(2));
            }
        }
    }
    // Waits for the judged garbage itself, not for a time (the guard is against a hang only).
    let mut bad = Vec::new();
    let guard = Instant::now() + HANG_GUARD;
    while bad.is_empty() && Instant::now() < guard {
        while let Some(m) = results.receive().expect("receive") {
            bad.push(*m.header());
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(!bad.is_empty(), "the attributable garbage is judged");
    for m in &bad {
        assert_ne!(
            m.reasons & (Reason::REJECTED_INPUT | Reason::MODEL_MISMATCH | Reason::MISSING_INPUT),
            0,
            "{m:?}"
        );
        let clean = Validity::DISTANCE | Validity::ATTENTION;
        assert_ne!(
            m.valid & clean,
            clean,
            "garbage never has every score: {m:?}"
        );
    }
    // Still alive: a real run is judged.
    let mut sim = env.spawn(&[
        "sim",
        "--profile",
        "tiny",
        "--hz",
        "40",
        "--episodes",
        "1",
        "--seed",
        "5",
    ]);
    assert!(sim.wait().success(), "{}", sim.stderr_text());
    // Results of the real run, read as they come until six arrived (or the hang guard).
    let mut good = 0;
    let guard = Instant::now() + HANG_GUARD;
    while good <= 5 && Instant::now() < guard {
        while let Some(m) = results.receive().expect("receive") {
            if m.header().common.episode != 7 && m.header().reasons & Reason::REJECTED_INPUT == 0 {
                good += 1;
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    side.signal("TERM");
    let summary = side.wait_event("summary");
    assert!(side.wait().success(), "{}", side.stderr_text());
    assert!(good > 5, "{good} results after the flood: {summary}");
    let faults = &summary["counters"]["faults"];
    for kind in [
        "non_finite",
        "payload_length",
        "above_limit",
        "schema_version",
        "model_mismatch",
    ] {
        assert!(faults[kind].as_u64().unwrap_or(0) > 0, "{kind}: {summary}");
        // Counted, and logged with its reason: a `fault` event, a stderr line, the summary.
        let event = side
            .seen
            .iter()
            .find(|v| v["event"] == "fault" && v["kind"] == kind)
            .unwrap_or_else(|| panic!("no fault event for {kind}: {:?}", side.seen));
        assert!(
            event["text"].as_str().is_some_and(|t| t.len() > 10),
            "{event}"
        );
        let reason = summary["fault_reasons"][kind].as_str().unwrap_or("");
        assert!(reason.len() > 10, "{kind}: {summary}");
    }
    assert!(side.stderr_text().contains("base lane: non_finite"));
}

#[test]
fn a_killed_publisher_is_reported_dead() {
    let env = Env::new("sidecar_dead");
    let mut side = sidecar(&env, &[]);
    let mut sim = env.spawn(&["sim", "--profile", "tiny", "--hz", "20"]);
    sim.wait_event("ready");
    std::thread::sleep(Duration::from_millis(400));
    sim.signal("KILL");
    let _ = sim.wait();
    let dead = side.wait_event("publisher_dead");
    assert!(
        dead["service"]
            .as_str()
            .is_some_and(|s| s.starts_with(&env.prefix)),
        "{dead}"
    );
    side.signal("TERM");
    let summary = side.wait_event("summary");
    assert!(side.wait().success(), "{}", side.stderr_text());
    assert!(
        !summary["dead_publishers"]
            .as_array()
            .expect("list")
            .is_empty(),
        "{summary}"
    );
}

#[test]
fn bad_models_and_thresholds_exit_2_naming_the_problem() {
    let env = Env::new("sidecar_bad");
    std::fs::create_dir_all(&env.root).expect("root");
    let refused = |args: &[&str], names: &str| {
        let o = env.vigil(args).output().expect("run");
        assert_eq!(o.status.code(), Some(2), "{args:?}: {o:?}");
        assert!(
            String::from_utf8_lossy(&o.stderr).contains(names),
            "{args:?} should name {names:?}: {o:?}"
        );
    };
    let empty = format!("{}/empty", env.root);
    std::fs::create_dir_all(&empty).expect("dir");
    refused(&["sidecar", "--models", &empty], "no head manifest");

    let th = format!("{}/th.toml", env.root);
    let text = std::fs::read_to_string(format!("{MODELS}/thresholds.toml")).expect("shipped");
    let section = "\n[thresholds]\n";
    for (edited, names) in [
        (
            text.replace("be9ece0495d8c5de", "0123456789abcdef"),
            "calibrated for model_id 0123456789abcdef",
        ),
        (
            text.replace("\nlift_window = 1\n", "\nlift_window = 0\n"),
            "lift_window = 0 must be 1 to 32",
        ),
        (text.replace(section, "\n[thresholds]\ntypo = 1\n"), "typo"),
    ] {
        assert_ne!(edited, text, "the edit for {names:?} changed nothing");
        std::fs::write(&th, edited).expect("write");
        refused(&["sidecar", "--models", MODELS, "--thresholds", &th], names);
    }
}

#[test]
fn frames_of_an_untrusted_publisher_are_refused_counted_and_logged() {
    let env = Env::new("sidecar_trust");
    let intruder = create_node("intruder", &ipc_env(&env)).expect("node").node;
    let results = SignalSubscriber::<MonitorHeader>::open(
        &intruder,
        &name(&env, Some(Source::Base), Signal::Monitor, None),
    )
    .expect("monitor");
    let mut side = sidecar(&env, &["--trust", "*=vigil-sim", "--deadline-ms", "50"]);
    let sent = 20u64;
    {
        // Well-formed frames of the right model, from a node the rules do not name.
        let hidden = SignalPublisher::<HiddenHeader>::open(
            &intruder,
            &name(&env, Some(Source::Base), Signal::Hidden, Some(2)),
            1 << 12,
        )
        .expect("hidden");
        let id = vigil::sim::signals::sim_model_id("tiny", 2);
        for k in 0..sent {
            let mut h = HiddenHeader {
                common: Common::new(Source::Base, 7, k, 0),
                layer: 2,
                dtype: Dtype::F32 as u32,
                n_tokens: 1,
                dim: 64,
                pooled: 1,
                ..Default::default()
            };
            h.common.model_id = id;
            hidden.send(&h, &[0u8; 256]).expect("send");
        }
        let refused = side.wait_event("publisher_untrusted");
        assert_eq!(refused["publisher"]["node"], "intruder", "{refused}");
        assert!(
            refused["why"]
                .as_str()
                .is_some_and(|w| w.contains("vigil-sim")),
            "{refused}"
        );
    }
    // The trusted publisher takes the service over once the intruder is gone.
    let mut sim = env.spawn(&[
        "sim",
        "--profile",
        "tiny",
        "--hz",
        "40",
        "--episodes",
        "1",
        "--seed",
        "5",
    ]);
    // Every step of the sim is judged (read as they come: the subscriber's buffer is small).
    let mut episodes = BTreeMap::new();
    let mut steps = None;
    let start = Instant::now();
    while steps.is_none_or(|n| episodes.values().sum::<u64>() < n) {
        while let Some(m) = results.receive().expect("receive") {
            *episodes.entry(m.header().common.episode).or_insert(0u64) += 1;
        }
        if steps.is_none() && sim.child.try_wait().expect("try_wait").is_some() {
            steps = sim.wait_event("summary")["steps"].as_u64();
            assert!(sim.wait().success(), "{}", sim.stderr_text());
        }
        assert!(
            start.elapsed() < HANG_GUARD,
            "{episodes:?} of {steps:?} steps"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    let steps = steps.unwrap_or_default();
    side.signal("TERM");
    let summary = side.wait_event("summary");
    assert!(side.wait().success(), "{}", side.stderr_text());
    assert!(
        !episodes.contains_key(&7),
        "nothing of the intruder's is judged: {episodes:?}"
    );
    assert_eq!(summary["published"], steps, "{summary}");
    let refused = summary["counters"]["faults"]["untrusted_publisher"].as_u64();
    assert!(refused.is_some_and(|n| n > 0 && n <= sent), "{summary}");
    assert_eq!(
        summary["untrusted_publishers"].as_array().map(Vec::len),
        Some(1),
        "{summary}"
    );
}

#[test]
fn frames_above_the_limits_flags_are_rejected_never_scored() {
    let env = Env::new("sidecar_limits");
    let results = SignalSubscriber::<MonitorHeader>::open(
        &create_node("test", &ipc_env(&env)).expect("node").node,
        &name(&env, Some(Source::Base), Signal::Monitor, None),
    )
    .expect("monitor");
    // tiny's hidden states are 64 wide.
    let mut side = sidecar(&env, &["--max-dim", "32"]);
    let mut sim = env.spawn(&["sim", "--profile", "tiny", "--hz", "40", "--episodes", "1"]);
    let mut n = 0;
    let start = Instant::now();
    while n < 5 {
        while let Some(m) = results.receive().expect("receive") {
            let m = m.header();
            assert_ne!(m.reasons & Reason::REJECTED_INPUT, 0, "{m:?}");
            assert_eq!(m.valid & Validity::SAFE, 0, "{m:?}");
            n += 1;
        }
        assert!(start.elapsed() < HANG_GUARD, "{n} results");
        std::thread::sleep(Duration::from_millis(2));
    }
    assert!(sim.wait().success(), "{}", sim.stderr_text());
    side.signal("TERM");
    let summary = side.wait_event("summary");
    assert!(side.wait().success(), "{}", side.stderr_text());
    assert!(
        summary["counters"]["faults"]["above_limit"].as_u64() > Some(0),
        "{summary}"
    );
    let o = env
        .vigil(&["sidecar", "--models", MODELS, "--max-vis", "0"])
        .output()
        .expect("run");
    assert_eq!(o.status.code(), Some(2), "{o:?}");
}

/// docs/MONITORS.md's table of fault kinds is the sidecar's own (`vigil::sidecar::fault`).
#[test]
fn the_monitors_doc_lists_every_fault_kind_with_its_reason() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/docs/MONITORS.md");
    common::generated_section(path, "FAULTS", &vigil::sidecar::fault::markdown());
}
