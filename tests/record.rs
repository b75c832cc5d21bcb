//! `vigil record` as a process over real shared memory: a recorded `vigil sim --profile openvla`
//! decodes in Python (`mcap` + `mcap-protobuf-support`, Foxglove channels with
//! `foxglove-schemas-protobuf`) to exactly what was published; the window policy writes exactly
//! K steps around each trigger; a SIGKILLed recorder's file is read up to its last flush by both
//! readers and recovered; bad files get clear errors.

mod common;

use core::time::Duration;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::process::Command;

use common::Env;
use ipc_schemas::validate::Limits;
use ipc_schemas::*;
use prost::Message;
use serde_json::Value;
use vigil::examples::{example, EXAMPLE_LAYER};
use vigil::ipc::{create_node, IpcEnv, SignalPublisher};
use vigil::logfile::codec::{frame_tensors, Codec};
use vigil::logfile::reader::{ChannelInfo, LogReader, MessageMeta, Visitor};
use vigil::logfile::{pb, STATS_TOPIC};
use vigil::tap::open_publisher;
use vigil::watch::Watch;
use xxhash_rust::xxh3::xxh3_64;

fn ipc_env(env: &Env) -> IpcEnv {
    IpcEnv {
        config_file: None,
        prefix: Some(env.iox_prefix.clone()),
        root: Some(env.root.clone()),
    }
}

fn out_dir(env: &Env) -> PathBuf {
    let d = PathBuf::from(&env.root).join("logs");
    std::fs::create_dir_all(&d).expect("log dir");
    d
}

fn python() -> PathBuf {
    let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let p = std::env::var_os("VIGIL_PYTHON")
        .map_or_else(|| repo.join(".venv/bin/python"), PathBuf::from);
    assert!(p.exists(), "{} missing: run scripts/setup.sh", p.display());
    p
}

/// Runs `python -m vigil_tools.log FILE` and returns its JSON lines.
fn python_dump(file: &Path) -> Vec<Value> {
    let out = Command::new(python())
        .args(["-m", "vigil_tools.log"])
        .arg(file)
        .output()
        .expect("python runs");
    assert!(
        out.status.success(),
        "python dump failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("json line"))
        .collect()
}

fn hex64(v: u64) -> String {
    format!("{v:016x}")
}

/// What the test's own subscriber saw of one frame: its tensors' hashes by name.
struct Seen {
    topic: String,
    tensors: BTreeMap<String, String>,
}

#[test]
fn recorded_openvla_sim_decodes_in_python_to_what_was_published() {
    let env = Env::new("rec_sim");
    let out = out_dir(&env).join("run.mcap");
    let out_s = out.to_string_lossy().into_owned();
    let mut rec = env.spawn(&[
        "record",
        "--out",
        &out_s,
        "--tensors",
        "all",
        "--json",
        "--meta",
        "profile=openvla",
    ]);
    rec.wait_event("recording");
    let mut sim = env.spawn(&["sim", "--profile", "openvla", "--hz", "10"]);
    sim.wait_event("ready");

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
    let mut watch = Watch::new(&node, config, &env.prefix, Some("robot0"));
    let mut seen: HashMap<String, Seen> = HashMap::new();
    for round in 0..16u64 {
        for i in watch.discover().expect("discover") {
            let _ = &watch.infos[i];
        }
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
                    let mut tensors: BTreeMap<String, String> = t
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
                    tensors.retain(|_, _| true);
                    let topic = vigil::logfile::topic(info.signal, info.source, info.layer);
                    seen.insert(hex64(xxh3_64(header)), Seen { topic, tensors });
                },
            )
            .expect("round");
        for (p, &s) in pubs.iter().zip(&extra) {
            let mut f = example(s, Source::Base, 100 + round);
            if s == Signal::Stats {
                f.payload = stats_payload(round);
            }
            p.send_raw(&f.header, &f.payload).expect("send");
        }
    }
    sim.signal("TERM");
    assert!(sim.wait().success(), "{}", sim.stderr_text());
    rec.signal("TERM");
    let summary = rec.wait_event("summary");
    assert!(rec.wait().success(), "{}", rec.stderr_text());
    assert_eq!(summary["record"]["dropped_queue"], 0, "{summary}");
    assert_eq!(summary["record"]["rejected"], 0, "{summary}");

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
    for (topic, n) in &per_topic {
        let m = matched.get(*topic).copied().unwrap_or(0);
        if !topic.ends_with("/context") && !topic.ends_with("/episode") {
            assert!(
                m * 10 >= n * 8,
                "{topic}: {m} of the {n} frames the test saw are in the log"
            );
        }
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
fn stats_payload(_round: u64) -> Vec<u8> {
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

fn send_step<H: SignalHeader>(
    p: &SignalPublisher<H>,
    f: &vigil::examples::RawFrame,
    episode: u64,
    step: u64,
) -> usize {
    let mut h: H = bytemuck::pod_read_unaligned(&f.header);
    let c = h.common_mut();
    c.episode = episode;
    c.step = step;
    p.send(&h, &f.payload).expect("send")
}

/// Per topic: (step, has tensors) of every frame message, read with vigil's own reader.
#[derive(Default)]
struct Steps {
    by_topic: BTreeMap<String, Vec<(u64, u64, bool)>>,
    stats: Vec<pb::RecorderStats>,
    messages: u64,
}

impl Visitor for Steps {
    fn message(&mut self, c: &ChannelInfo, _m: MessageMeta, data: &[u8]) -> Result<(), String> {
        self.messages += 1;
        if c.topic == STATS_TOPIC {
            self.stats
                .push(pb::RecorderStats::decode(data).map_err(|e| e.to_string())?);
        }
        let kind = c.metadata.get("vigil.kind").map(String::as_str);
        let Some(signal) = c.signal else {
            return Ok(());
        };
        let (header, tensors) = match kind {
            Some("frame") => {
                let f = Codec::new()
                    .map_err(|e| e.to_string())?
                    .decode_frame(signal, data)
                    .map_err(|e| e.to_string())?;
                (f.header, !f.tensors.is_empty())
            }
            Some("pooled") => {
                let p = pb::PooledHidden::decode(data).map_err(|e| e.to_string())?;
                let c_ = p
                    .header
                    .and_then(|h| h.common)
                    .ok_or("pooled record without header")?;
                self.by_topic.entry(c.topic.clone()).or_default().push((
                    c_.episode,
                    c_.step,
                    !p.roles.is_empty(),
                ));
                return Ok(());
            }
            _ => return Ok(()),
        };
        let common: Common =
            bytemuck::pod_read_unaligned(&header[..core::mem::size_of::<Common>()]);
        self.by_topic.entry(c.topic.clone()).or_default().push((
            common.episode,
            common.step,
            tensors,
        ));
        Ok(())
    }
}

fn steps_of(v: &Steps, topic: &str, episode: u64) -> Vec<(u64, bool)> {
    v.by_topic
        .get(topic)
        .map(|f| {
            f.iter()
                .filter(|(e, _, _)| *e == episode)
                .map(|&(_, s, t)| (s, t))
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn window_policy_writes_exactly_k_steps_around_each_trigger() {
    let env = Env::new("rec_window");
    let out = out_dir(&env).join("window.mcap");
    let out_s = out.to_string_lossy().into_owned();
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
    let mut rec = env.spawn(&[
        "record",
        "--out",
        &out_s,
        "--tensors",
        "window",
        "--window",
        "3",
        "--flush-ms",
        "100",
        "--json",
    ]);
    rec.wait_event("recording");
    // Episode 0 warms up until the recorder is connected to all three services.
    let mut warm = 0;
    while send_step(&hidden, &fh, 0, warm) == 0
        || send_step(&kvis, &fk, 0, warm) == 0
        || send_step(&monitor, &fm, 0, warm) == 0
    {
        warm += 1;
        assert!(warm < 600, "the recorder never subscribed");
        std::thread::sleep(Duration::from_millis(50));
    }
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
        // Paced so the subscriber buffers (4 samples) never overflow.
        std::thread::sleep(Duration::from_millis(25));
    }
    // A hole in a step sequence is counted: episode 2 skips steps 3 and 4.
    for step in [0, 1, 2, 5] {
        send_step(&hidden, &fh, 2, step);
        std::thread::sleep(Duration::from_millis(25));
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
    while send_step(&decision, &fd, 0, 0) == 0 {
        std::thread::sleep(Duration::from_millis(50));
    }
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
        std::thread::sleep(Duration::from_millis(25));
    }
    std::thread::sleep(Duration::from_millis(300));
    rec.signal("TERM");
    let summary = rec.wait_event("summary");
    assert!(rec.wait().success(), "{}", rec.stderr_text());
    assert_eq!(summary["record"]["dropped_queue"], 0, "{summary}");
    assert_eq!(summary["record"]["steps_missed"], 2, "{summary}");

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

#[test]
fn sigkilled_recorder_keeps_everything_flushed_and_recovers() {
    let env = Env::new("rec_kill");
    let dir = out_dir(&env);
    let (out, fixed) = (dir.join("killed.mcap"), dir.join("fixed.mcap"));
    let out_s = out.to_string_lossy().into_owned();
    let mut rec = env.spawn(&[
        "record",
        "--out",
        &out_s,
        "--tensors",
        "pooled",
        "--flush-ms",
        "200",
        "--json",
    ]);
    rec.wait_event("recording");
    let mut sim = env.spawn(&["sim", "--profile", "tiny", "--hz", "50"]);
    sim.wait_event("ready");
    std::thread::sleep(Duration::from_millis(2500));
    rec.signal("KILL");
    rec.wait();
    sim.signal("TERM");
    assert!(sim.wait().success(), "{}", sim.stderr_text());

    let mut reader = LogReader::open(&out).expect("a killed file opens");
    assert!(!reader.complete(), "a killed writer leaves no summary");
    let mut v = Steps::default();
    let report = reader.read(&mut v).expect("linear read");
    let last = v.stats.last().expect("at least one flushed stats record");
    // Stats are written just before each flush: everything up to them reached the file.
    assert!(
        v.messages > last.written,
        "{} messages read, {} written before the last flush",
        v.messages,
        last.written
    );
    assert!(last.written > 50, "{last:?}");

    let rows = python_dump(&out);
    let (tail, rows) = rows.split_last().expect("rows");
    assert_eq!(tail["complete"], false);
    assert_eq!(
        rows.len() as u64,
        v.messages,
        "the Python non-seeking reader gets what vigil's reader gets ({report:?})"
    );

    let st = env
        .vigil(&["log", "recover", &out_s, &fixed.to_string_lossy(), "--json"])
        .output()
        .expect("recover");
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let check = Command::new(python())
        .args(["-c", "import sys; from mcap.reader import make_reader\nr = make_reader(open(sys.argv[1], 'rb'))\nassert r.get_summary() is not None\nprint(sum(1 for _ in r.iter_messages()))"])
        .arg(&fixed)
        .output()
        .expect("python");
    assert!(
        check.status.success(),
        "{}",
        String::from_utf8_lossy(&check.stderr)
    );
    let n: u64 = String::from_utf8_lossy(&check.stdout)
        .trim()
        .parse()
        .expect("count");
    assert_eq!(n, v.messages, "make_reader reads the recovered file fully");
    let info = env
        .vigil(&["log", "info", &fixed.to_string_lossy(), "--json"])
        .output()
        .expect("info");
    let info: Value = serde_json::from_slice(&info.stdout).expect("json");
    assert_eq!(info["complete"], true);
    assert_eq!(info["messages"], v.messages);
}

#[test]
fn bad_files_get_clear_errors() {
    let env = Env::new("rec_bad");
    let dir = out_dir(&env);
    let garbage = dir.join("garbage.mcap");
    std::fs::write(&garbage, b"definitely not mcap").expect("write");
    let o = env
        .vigil(&["log", "info", &garbage.to_string_lossy()])
        .output()
        .expect("info");
    assert_eq!(o.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("not an MCAP file"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let o = env
        .vigil(&["log", "info", &dir.join("missing.mcap").to_string_lossy()])
        .output()
        .expect("info");
    assert_eq!(o.status.code(), Some(2));
    let o = env
        .vigil(&[
            "log",
            "recover",
            &garbage.to_string_lossy(),
            &dir.join("x.mcap").to_string_lossy(),
        ])
        .output()
        .expect("recover");
    assert_eq!(o.status.code(), Some(2));

    // A channel from another contract version: vigil and Python both refuse it by name.
    use vigil::logfile::writer::{LogWriter, WriterOptions};
    use vigil::logfile::{meta, ChannelKind, ChannelSpec};
    let foreign = dir.join("foreign.mcap");
    let opts = WriterOptions {
        out: foreign.clone(),
        compression: None,
        chunk_size: 1 << 16,
        rotate_bytes: None,
        rotate_ns: None,
        sync: false,
    };
    let mut w = LogWriter::create(opts, meta::RUN, BTreeMap::new(), vec![], 1).expect("create");
    let mut spec = ChannelSpec::new(
        "/base/episode".into(),
        ChannelKind::Frame(Signal::Episode),
        Some(Signal::Episode),
        "",
    );
    spec.metadata
        .insert(meta::SCHEMA_VERSION.into(), "7".into());
    let h = w.channel(spec, false);
    let f = example(Signal::Episode, Source::Base, 1);
    let mut buf = Vec::new();
    Codec::new().expect("codec").encode_frame(
        Signal::Episode,
        &f.header,
        &Default::default(),
        &mut buf,
    );
    w.write(h, 1, 1, &buf).expect("write");
    w.finish().expect("finish");
    let o = env
        .vigil(&["log", "info", &foreign.to_string_lossy()])
        .output()
        .expect("info");
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("vigil.schema_version") && err.contains("\"7\""),
        "{err}"
    );
    let py = Command::new(python())
        .args(["-c", "import sys\nfrom vigil_tools.log import load, ContractMismatch\ntry:\n    load(sys.argv[1])\nexcept ContractMismatch as e:\n    print(e); sys.exit(3)\n"])
        .arg(&foreign)
        .output()
        .expect("python");
    assert_eq!(
        py.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&py.stderr)
    );
    assert!(String::from_utf8_lossy(&py.stdout).contains("schema version 7"));

    // Garbage arguments to record are usage errors.
    let o = env
        .vigil(&["record", "--queue", "0"])
        .output()
        .expect("record");
    assert_eq!(o.status.code(), Some(2));
    let o = env
        .vigil(&["record", "--policy", &garbage.to_string_lossy()])
        .output()
        .expect("record");
    assert_eq!(o.status.code(), Some(2));
}

/// Unmounts a test's tmpfs even when the test fails.
struct Mount(PathBuf);

impl Drop for Mount {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

fn free_bytes(dir: &Path) -> u64 {
    let out = Command::new("df")
        .args(["--output=avail", "-B1"])
        .arg(dir)
        .output()
        .expect("df");
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .nth(1)
        .and_then(|l| l.trim().parse().ok())
        .unwrap_or(0)
}

#[test]
fn a_full_disk_is_counted_and_recording_resumes_in_a_new_file() {
    let env = Env::new("rec_full");
    let mnt = PathBuf::from(&env.root).join("small");
    std::fs::create_dir_all(&mnt).expect("dir");
    let mounted = Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=4m", "tmpfs"])
        .arg(&mnt)
        .output()
        .is_ok_and(|o| o.status.success());
    if !mounted {
        eprintln!("skipped: mounting a small tmpfs needs root");
        return;
    }
    let _guard = Mount(mnt.clone());
    let ballast = mnt.join("ballast");
    std::fs::write(&ballast, vec![0u8; 2 << 20]).expect("ballast");
    let out = mnt.join("run.mcap");
    let out_s = out.to_string_lossy().into_owned();
    let mut rec = env.spawn(&[
        "record",
        "--out",
        &out_s,
        "--tensors",
        "all",
        "--flush-ms",
        "100",
        "--chunk-kib",
        "256",
        "--json",
    ]);
    rec.wait_event("recording");
    let mut sim = env.spawn(&["sim", "--profile", "tiny", "--hz", "50"]);
    sim.wait_event("ready");
    let start = std::time::Instant::now();
    while free_bytes(&mnt) > 64 << 10 {
        assert!(
            start.elapsed() < common::HANG_GUARD,
            "the disk never filled"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_millis(1500));
    assert!(
        rec.child.try_wait().expect("status").is_none(),
        "the recorder died on a full disk"
    );
    std::fs::remove_file(&ballast).expect("free space");
    std::thread::sleep(Duration::from_millis(1500));
    sim.signal("TERM");
    assert!(sim.wait().success());
    rec.signal("TERM");
    let summary = rec.wait_event("summary");
    assert!(rec.wait().success(), "{}", rec.stderr_text());
    let r = &summary["record"];
    assert!(r["write_errors"].as_u64() >= Some(1), "{summary}");
    assert!(r["lost_to_errors"].as_u64() >= Some(1), "{summary}");
    let files: Vec<PathBuf> = serde_json::from_value(r["files"].clone()).expect("files");
    assert!(files.len() >= 2, "{summary}");
    let mut v = Steps::default();
    let mut last = LogReader::open(files.last().expect("file")).expect("open");
    assert!(
        last.complete(),
        "the file opened after the disk freed up is finished"
    );
    last.read(&mut v).expect("read");
    assert!(v.messages > 0);
    // The file the disk filled up is readable up to its last flush.
    let mut first = LogReader::open(&files[0]).expect("open");
    first.read(&mut Steps::default()).expect("readable prefix");
}
