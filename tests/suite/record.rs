//! `vigil record` as a process over real shared memory: a recorded `vigil sim --profile openvla`
//! decodes in Python (`mcap` + `mcap-protobuf-support`, Foxglove channels with
//! `foxglove-schemas-protobuf`) to exactly what was published, and the window policy writes
//! exactly K steps around each trigger. Faults (SIGKILL, bad files, a full disk) are in
//! `record_faults.rs`.

use crate::common;
use crate::logs;

use core::time::Duration;
use std::collections::{BTreeMap, HashMap, HashSet};

use common::Env;
use ipc_schemas::validate::Limits;
use ipc_schemas::*;
use logs::*;
use serde_json::Value;
use vigil::examples::{example, EXAMPLE_LAYER};
use vigil::ipc::tap::open_publisher;
use vigil::ipc::watch::Watch;
use vigil::ipc::{create_node, SignalPublisher};
use vigil::logfile::codec::frame_tensors;
use vigil::logfile::reader::LogReader;
use xxhash_rust::xxh3::xxh3_64;

/// What the test's own subscriber saw of one frame: its tensors' hashes by name.
struct Seen {
    topic: String,
    tensors: BTreeMap<String, String>,
}

#[test]
fn recorded_openvla_sim_decodes_in_python_to_what_was_published() {
    let env = Env::new("rec_sim");
    let out = out_dir(&env).join("run.mcap");
    let mut rec = start_record(
        &env,
        &out,
        &["--tensors", "all", "--meta", "profile=openvla"],
    );
    // The sim starts once the recorder and this test's watch have subscribed to all of its
    // services, so both see it from its first frame.
    let mut sim = env.spawn(&[
        "sim",
        "--profile",
        "openvla",
        "--hz",
        "10",
        "--wait-for",
        "vigil-record",
        "--wait-for",
        "test-watch",
    ]);

    // Records no process publishes yet (sidecar, router) come from the test.
    let node = create_node("rec-test", &ipc_env(&env)).expect("node").node;
    let extra = [
        Signal::Monitor,
        Signal::AttentionMap,
        Signal::Decision,
        Signal::Stats,
        Signal::Command,
    ];
    let pubs: Vec<_> = extra
        .iter()
        .map(|&s| {
            let src = (s.scope() == Scope::PerSource).then_some(Source::Base);
            let name = service_name(&env.prefix, "robot0", src, s, None).expect("name");
            open_publisher(&node, s, &name, 1 << 16).expect("publisher")
        })
        .collect();
    let config = ipc_env(&env).config().expect("config");
    let mut watch = Watch::new(&node, config, &env.prefix, Some("robot0"), "test-watch");
    let mut seen: HashMap<String, Seen> = HashMap::new();
    for round in 0..16u64 {
        watch.discover().expect("discover");
        watch
            .round(
                Duration::from_millis(200),
                &mut |_, info, header, payload| {
                    let t = frame_tensors(
                        info.signal,
                        header,
                        payload,
                        &Limits::default(),
                        info.source,
                    )
                    .expect("sim frames are valid");
                    let tensors: BTreeMap<String, String> = t
                        .iter()
                        .map(|t| (t.name.to_string(), hex64(xxh3_64(t.data))))
                        .collect();
                    // Independent of the codec: the header's own offsets.
                    if info.signal == Signal::Hidden {
                        assert_eq!(tensors["hidden"], hex64(xxh3_64(payload)));
                    }
                    if info.signal == Signal::KVis {
                        let h: KVisHeader = bytemuck::pod_read_unaligned(header);
                        let k = &payload[h.k_offset as usize..(h.k_offset + h.k_bytes) as usize];
                        assert_eq!(tensors["k"], hex64(xxh3_64(k)));
                    }
                    let topic = vigil::logfile::topic(info.signal, info.source, info.layer);
                    seen.insert(hex64(xxh3_64(header)), Seen { topic, tensors });
                },
            )
            .expect("round");
        for (p, &s) in pubs.iter().zip(&extra) {
            if round == 0 {
                let names = ["vigil-record".to_string(), "test-watch".to_string()];
                p.wait_for_subscribers(&node, &names, common::HANG_GUARD)
                    .expect("the recorder subscribes");
            }
            let mut f = example(s, Source::Base, 100 + round);
            if s == Signal::Stats {
                f.set_payload(stats_payload());
            }
            p.send_raw(&f.header, &f.payload).expect("send");
        }
    }
    sim.signal("TERM");
    assert!(sim.wait().success(), "{}", sim.stderr_text());
    let summary = stop_record(&mut rec);
    assert_eq!(summary["record"]["dropped_queue"], 0, "{summary}");
    assert_eq!(summary["record"]["rejected"], 0, "{summary}");
    assert_eq!(summary["record"]["steps_missed"], 0, "{summary}");

    let rows = python_dump(&out);
    let (tail, rows) = rows.split_last().expect("rows");
    assert_eq!(tail["complete"], true);
    assert_eq!(tail["run"]["profile"], "openvla", "{tail}");
    assert_eq!(tail["run"]["tensors"], "all");
    let models: Vec<&Value> = tail["metadata"]
        .as_array()
        .expect("metadata")
        .iter()
        .filter(|m| m[0] == "vigil.model")
        .collect();
    assert!(!models.is_empty(), "the model id is recorded: {tail}");

    // Every frame both saw is identical, header byte for byte and every tensor.
    let mut matched: HashMap<String, usize> = HashMap::new();
    let mut pooled = 0;
    let by_header: HashMap<&str, &Value> = rows
        .iter()
        .filter(|r| r["schema"].as_str().is_some_and(|s| s.ends_with("Frame")))
        .filter_map(|r| r["header_xxh3"].as_str().map(|h| (h, r)))
        .collect();
    for (hh, s) in &seen {
        let Some(r) = by_header.get(hh.as_str()) else {
            continue;
        };
        assert_eq!(r["topic"], s.topic.as_str());
        let logged: BTreeMap<String, String> =
            serde_json::from_value(r["tensors"].clone()).expect("tensor hashes");
        assert_eq!(logged, s.tensors, "{} tensors differ", s.topic);
        *matched.entry(s.topic.clone()).or_default() += 1;
    }
    let mut per_topic: HashMap<&str, usize> = HashMap::new();
    for s in seen.values() {
        *per_topic.entry(s.topic.as_str()).or_default() += 1;
    }
    // The recorder subscribed before the first frame of every service and loses nothing at
    // 10 Hz, so every frame the test saw is in the log.
    for (topic, n) in &per_topic {
        let m = matched.get(*topic).copied().unwrap_or(0);
        assert_eq!(
            m, *n,
            "{topic}: {m} of the {n} frames the test saw are in the log"
        );
    }
    for need in [
        "/base/hidden/8",
        "/base/k_vis/16",
        "/base/q_act/8",
        "/base/action",
        "/shared/robot_state",
        "/base/truth",
        "/base/monitor",
        "/base/attention_map",
        "/shared/decision",
        "/shared/stats",
        "/shared/command",
    ] {
        assert!(
            matched.get(need).is_some_and(|&m| m > 0),
            "no {need} frame matched"
        );
    }
    // Pooled means of N = 1 frames are the published rows themselves.
    let hidden_by_header: HashMap<&str, &Value> = rows
        .iter()
        .filter(|r| r["schema"] == "vigil.v1.HiddenFrame")
        .filter_map(|r| r["header_xxh3"].as_str().map(|h| (h, r)))
        .collect();
    for r in rows
        .iter()
        .filter(|r| r["schema"] == "vigil.v1.PooledHidden")
    {
        let roles = r["roles"].as_array().expect("roles");
        assert_eq!(roles.len(), 1);
        assert_eq!(roles[0]["role"], "pooled");
        if let Some(h) = hidden_by_header.get(r["header_xxh3"].as_str().unwrap_or("")) {
            assert_eq!(roles[0]["mean_xxh3"], h["tensors"]["hidden"]);
            pooled += 1;
        }
    }
    assert!(pooled > 10, "{pooled} pooled records matched");
    // Foxglove channels decode with Foxglove's own classes.
    let grids: HashSet<&str> = rows
        .iter()
        .filter(|r| r["schema"] == "vigil.v1.AttentionMapFrame")
        .flat_map(|r| {
            r["tensors"]
                .as_object()
                .expect("tensors")
                .values()
                .filter_map(Value::as_str)
        })
        .collect();
    let images: Vec<&Value> = rows
        .iter()
        .filter(|r| r["schema"] == "foxglove.RawImage")
        .collect();
    assert!(!images.is_empty());
    for img in &images {
        let fx = &img["foxglove"];
        assert_eq!(fx["encoding"], "32FC1");
        assert_eq!(fx["step"].as_u64(), fx["width"].as_u64().map(|w| w * 4));
        assert!(
            grids.contains(fx["data_xxh3"].as_str().expect("hash")),
            "{img}"
        );
    }
    assert!(rows
        .iter()
        .any(|r| r["schema"] == "foxglove.Log" && r["foxglove"]["message"] == "recording started"));
    // Latency histograms of `stats` are decoded into plottable percentiles.
    let lat: Vec<&Value> = rows
        .iter()
        .filter(|r| r["schema"] == "vigil.v1.StageLatency")
        .collect();
    assert!(!lat.is_empty(), "no latency records");
    for l in lat {
        let f = &l["fields"];
        assert_eq!(f["stage"], 1);
        // 1000 samples of 1..=1000 µs: the median is 500 µs within the histogram's precision.
        let p50: f64 = f["p50_ns"]
            .as_str()
            .and_then(|v| v.parse().ok())
            .expect("p50");
        assert!((p50 - 500_000.0).abs() < 1_000.0, "{f}");
        assert_eq!(f["count"], "1000");
    }
}

/// A `stats` payload with one real HdrHistogram: stage 1, 1..=1000 µs.
fn stats_payload() -> Vec<u8> {
    use hdrhistogram::serialization::{Serializer, V2Serializer};
    let mut h =
        hdrhistogram::Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3).expect("hist");
    for us in 1..=1000u64 {
        h.record(us * 1000).expect("record");
    }
    let mut bytes = Vec::new();
    V2Serializer::new()
        .serialize(&h, &mut bytes)
        .expect("serialize");
    [
        1u32.to_le_bytes().as_slice(),
        &(bytes.len() as u32).to_le_bytes(),
        &bytes,
    ]
    .concat()
}

#[test]
fn window_policy_writes_exactly_k_steps_around_each_trigger() {
    let env = Env::new("rec_window");
    let out = out_dir(&env).join("window.mcap");
    let node = create_node("rec-window", &ipc_env(&env))
        .expect("node")
        .node;
    let name = |s: Signal, layer| {
        service_name(&env.prefix, "robot0", Some(Source::Base), s, layer).expect("name")
    };
    let hidden = SignalPublisher::<HiddenHeader>::open(
        &node,
        &name(Signal::Hidden, Some(EXAMPLE_LAYER)),
        1 << 16,
    )
    .expect("pub");
    let kvis = SignalPublisher::<KVisHeader>::open(
        &node,
        &name(Signal::KVis, Some(EXAMPLE_LAYER)),
        1 << 16,
    )
    .expect("pub");
    let monitor = SignalPublisher::<MonitorHeader>::open(&node, &name(Signal::Monitor, None), 0)
        .expect("pub");
    let (fh, fk, fm) = (
        example(Signal::Hidden, Source::Base, 1),
        example(Signal::KVis, Source::Base, 1),
        example(Signal::Monitor, Source::Base, 1),
    );
    // The recorder subscribes to the four services before the first frame (--expect), and the
    // test waits for it to have received each step's frames before sending the next, so no
    // subscriber buffer overflows however loaded the machine is, and every count is exact.
    let hidden_spec = format!("base/hidden/{EXAMPLE_LAYER}");
    let kvis_spec = format!("base/k_vis/{EXAMPLE_LAYER}");
    let mut counters = RecorderCounters::open(&env);
    let mut rec = start_record(
        &env,
        &out,
        &[
            "--tensors",
            "window",
            "--window",
            "3",
            "--flush-ms",
            "100",
            "--stats-ms",
            "20",
            "--expect",
            &hidden_spec,
            "--expect",
            &kvis_spec,
            "--expect",
            "base/monitor",
            "--expect",
            "shared/decision",
        ],
    );
    let mut sent = 0u64;
    let mut received = |n: u64| {
        sent += n;
        counters.wait_until(Counter::FramesIn, sent);
    };
    let (k, steps, triggers) = (3u64, 40u64, [10u64, 25]);
    for step in 0..steps {
        send_step(&hidden, &fh, 1, step);
        send_step(&kvis, &fk, 1, step);
        let mut m: MonitorHeader = bytemuck::pod_read_unaligned(&fm.header);
        m.common.episode = 1;
        m.common.step = step;
        m.triggers = if triggers.contains(&step) {
            Trigger::SAFE
        } else {
            0
        };
        monitor.send(&m, &[]).expect("send");
        received(3);
    }
    // A hole in a step sequence is counted: episode 2 skips steps 3 and 4.
    for step in [0, 1, 2, 5] {
        send_step(&hidden, &fh, 2, step);
        received(1);
    }
    // Once a router publishes decisions, they trigger and monitor triggers no longer do:
    // episode 3 has a decision trigger at step 5 and a monitor trigger at step 15.
    let decision = SignalPublisher::<DecisionHeader>::open(
        &node,
        &service_name(&env.prefix, "robot0", None, Signal::Decision, None).expect("name"),
        0,
    )
    .expect("pub");
    let fd = example(Signal::Decision, Source::Base, 1);
    for step in 0..20u64 {
        send_step(&hidden, &fh, 3, step);
        send_step(&kvis, &fk, 3, step);
        let mut m: MonitorHeader = bytemuck::pod_read_unaligned(&fm.header);
        (m.common.episode, m.common.step) = (3, step);
        m.triggers = if step == 15 { Trigger::SAFE } else { 0 };
        monitor.send(&m, &[]).expect("send");
        let mut d: DecisionHeader = bytemuck::pod_read_unaligned(&fd.header);
        (d.common.episode, d.common.step) = (3, step);
        d.triggered = u32::from(step == 5);
        decision.send(&d, &[]).expect("send");
        received(4);
    }
    let summary = stop_record(&mut rec);
    assert_eq!(summary["record"]["dropped_queue"], 0, "{summary}");
    assert_eq!(summary["record"]["steps_missed"], 2, "{summary}");
    assert_eq!(summary["record"]["steps_missed_start"], 0, "{summary}");

    let mut v = Steps::default();
    LogReader::open(&out)
        .expect("open")
        .read(&mut v)
        .expect("read");
    let window: Vec<u64> = triggers.iter().flat_map(|&t| t - k..=t + k).collect();
    let full = |topic: &str| -> Vec<u64> {
        steps_of(&v, topic, 1)
            .into_iter()
            .filter(|&(_, t)| t)
            .map(|(s, _)| s)
            .collect()
    };
    let hidden_topic = format!("/base/hidden/{EXAMPLE_LAYER}");
    let kvis_topic = format!("/base/k_vis/{EXAMPLE_LAYER}");
    assert_eq!(full(&hidden_topic), window, "full hidden states");
    assert_eq!(full(&kvis_topic), window, "full keys");
    // Every k_vis frame is in the log exactly once; outside the windows as its header only.
    let mut all: Vec<u64> = steps_of(&v, &kvis_topic, 1)
        .into_iter()
        .map(|(s, _)| s)
        .collect();
    all.sort_unstable();
    assert_eq!(all, (0..steps).collect::<Vec<_>>());
    // Hidden frames are pooled every step.
    let pooled: Vec<u64> = steps_of(&v, &format!("/base/hidden_pooled/{EXAMPLE_LAYER}"), 1)
        .into_iter()
        .map(|(s, _)| s)
        .collect();
    assert_eq!(pooled, (0..steps).collect::<Vec<_>>());
    let full3: Vec<u64> = steps_of(&v, &kvis_topic, 3)
        .into_iter()
        .filter(|&(_, t)| t)
        .map(|(s, _)| s)
        .collect();
    assert_eq!(
        full3,
        (2..=8).collect::<Vec<_>>(),
        "decision triggers, monitor triggers not"
    );
    assert_eq!(summary["record"]["triggers"], 3);
}

/// Triggers in a burst share their flushes: every flush ends an MCAP chunk, whose index the
/// writer keeps in memory until the file is finished, so one flush per trigger grew the
/// recorder without bound (12.8 MB in a 30-minute soak). 200 triggering results sent as fast as
/// the recorder takes them make at most four trigger flushes per `--flush-ms` period (plus the
/// periodic ones), not 200 chunks.
#[test]
fn a_burst_of_triggers_shares_its_flushes() {
    let env = Env::new("rec_trigger_flush");
    let out = out_dir(&env).join("burst.mcap");
    let node = create_node("rec-burst", &ipc_env(&env)).expect("node").node;
    let monitor = SignalPublisher::<MonitorHeader>::open(
        &node,
        &service_name(
            &env.prefix,
            "robot0",
            Some(Source::Base),
            Signal::Monitor,
            None,
        )
        .expect("name"),
        0,
    )
    .expect("pub");
    let fm = example(Signal::Monitor, Source::Base, 1);
    let mut counters = RecorderCounters::open(&env);
    let mut rec = start_record(
        &env,
        &out,
        &[
            "--flush-ms",
            "1000",
            "--stats-ms",
            "20",
            "--expect",
            "base/monitor",
        ],
    );
    let begun = std::time::Instant::now();
    let n = 200u64;
    for step in 0..n {
        let mut m: MonitorHeader = bytemuck::pod_read_unaligned(&fm.header);
        (m.common.episode, m.common.step) = (1, step);
        m.triggers = Trigger::SAFE;
        monitor.send(&m, &[]).expect("send");
        // One in flight at a time: the subscriber buffer never overflows.
        counters.wait_until(Counter::FramesIn, step + 1);
    }
    let secs = begun.elapsed().as_secs_f64();
    let summary = stop_record(&mut rec);
    assert_eq!(summary["record"]["triggers"], n, "{summary}");
    let bytes = std::fs::read(&out).expect("log");
    let chunks = mcap::Summary::read(&bytes)
        .expect("summary")
        .expect("a summary section")
        .chunk_indexes
        .len() as f64;
    // Per started second: four trigger flushes and one periodic; two more for start and end.
    let bound = 5.0 * (secs.ceil() + 1.0) + 2.0;
    assert!(
        chunks <= bound,
        "{chunks} chunks for {n} triggers in {secs:.2} s (at most {bound})"
    );
}
