//! Re-runs through processes: a small harness plays the router beside `vigil sim` and
//! `vigil sidecar` over real iceoryx2 shared memory. It answers each `monitor` result the way
//! the router will — `decision` approve, or `rerun` and later one decision for the step
//! (`repeat` naming the re-run, or `approve` naming attempt 0) — and checks that every attempt
//! is judged once on its own frames and that the SAFE LSTM advances once per step, on the
//! approved attempt: the run's scores equal, bit for bit, those of the same seed run without
//! re-runs (the simulator's frames depend only on seed, episode, step and draw, so the only
//! thing that could differ is the sidecar's history). Decisions sent only once the next step's
//! chunk is out give the same results bit for bit: the next step's SAFE score waits for the
//! decision instead of falling back; so do decisions sent as soon as a step's chunk is out,
//! before its result, which the sidecar may read before the step's features.
//! The stronger model, asked by `rerun` on its own source, is judged in a lane of its own with
//! `--strong-models`, and reported (never scored) without.

use crate::common;

use std::collections::BTreeMap;
use std::time::Instant;

use common::{Env, HANG_GUARD};
use ipc_schemas::*;
use serde_json::Value;
use vigil::ipc::{create_node, IpcEnv, NodeHandle, SignalPublisher, SignalSubscriber};
use vigil::offline::replay::masked;

const MODELS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/monitor-models/tiny");
const HZ: &str = "8";

/// How the harness handles a step: re-run it as attempt 1 with this observation, then approve
/// attempt `approve`.
#[derive(Clone, Copy)]
struct Rerun {
    observation: ObservationMode,
    approve: u32,
}

type Key = (u64, u64, u32);

fn key(c: &Common) -> Key {
    (c.episode, c.step, c.attempt)
}

#[derive(Default)]
struct Run {
    /// Chunk digest and payload of every attempt the sim published.
    chunks: BTreeMap<Key, (u64, Vec<u8>)>,
    results: BTreeMap<Key, Vec<MonitorHeader>>,
    sidecar: Value,
    sim: Value,
}

fn decision(c: &Common, digest: u64, d: Decision) -> DecisionHeader {
    DecisionHeader {
        common: Common::new(Source::Base, c.episode, c.step, c.attempt),
        chunk_digest: digest,
        decision: d as u32,
        verdict: Verdict::Safe as u32,
        would_have: d as u32,
        ..Default::default()
    }
}

/// The harness's side of the shared memory: a node named `router` in the test's iceoryx2
/// namespace, opening ports on `robot0`'s services.
struct Router {
    node: NodeHandle,
    prefix: String,
}

impl Router {
    fn new(env: &Env) -> Self {
        let ipc = IpcEnv {
            config_file: None,
            prefix: Some(env.iox_prefix.clone()),
            root: Some(env.root.clone()),
        };
        let node = create_node("router", &ipc).expect("node");
        Router {
            node,
            prefix: env.prefix.clone(),
        }
    }

    fn name(&self, source: Option<Source>, signal: Signal) -> String {
        service_name(&self.prefix, "robot0", source, signal, None).expect("name")
    }

    fn subscriber<H: SignalHeader>(
        &self,
        source: Option<Source>,
        signal: Signal,
    ) -> SignalSubscriber<H> {
        SignalSubscriber::open(&self.node.node, &self.name(source, signal)).expect("subscriber")
    }

    fn publisher<H: SignalHeader>(
        &self,
        source: Option<Source>,
        signal: Signal,
    ) -> SignalPublisher<H> {
        SignalPublisher::open(&self.node.node, &self.name(source, signal), 64).expect("publisher")
    }
}

/// When the harness sends its decisions.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Decide {
    /// On each result.
    AtOnce,
    /// Once the next step's chunk is out (the sim runs on without commands): the sidecar has
    /// that step's features before the decision it must score them after. The first step's
    /// at once: until a router has decided once, the sidecar cannot know one will (and
    /// settles on attempt 0, flagged).
    Late,
    /// A step without a re-run as soon as its chunk is out, before its result (a router
    /// deciding at its deadline): the sidecar may read the decision before the step's features.
    Early,
}

fn run(tag: &str, plan: &BTreeMap<u64, Rerun>, when: Decide) -> Run {
    let env = Env::new(tag);
    let router = Router::new(&env);
    let base = Some(Source::Base);
    let actions = router.subscriber::<ActionHeader>(base, Signal::Action);
    let results = router.subscriber::<MonitorHeader>(base, Signal::Monitor);
    let decisions = router.publisher::<DecisionHeader>(None, Signal::Decision);
    let reruns = router.publisher::<RerunHeader>(base, Signal::Rerun);

    // A deadline far beyond the decisions' delay: the test is about their order, not timing.
    let mut side = env.spawn(&[
        "sidecar",
        "--models",
        MODELS,
        "--json",
        "--deadline-ms",
        "5000",
    ]);
    side.wait_event("sidecar");
    let mut sim = env.spawn(&[
        "sim",
        "--profile",
        "tiny",
        "--hz",
        HZ,
        "--episodes",
        "1",
        "--seed",
        "11",
    ]);
    let mut out = Run::default();
    let mut sim_done = false;
    let mut held: Vec<DecisionHeader> = Vec::new();
    let decide = |d: DecisionHeader, held: &mut Vec<DecisionHeader>| match when {
        Decide::Late if d.common.step > 0 => held.push(d),
        _ => {
            decisions.send(&d, &[]).expect("send decision");
        }
    };
    let start = Instant::now();
    loop {
        while let Some(a) = actions.receive().expect("receive") {
            let c = a.header().common;
            let d = hash::chunk_digest(&c, a.payload());
            out.chunks.insert(key(&c), (d, a.payload().to_vec()));
            if when == Decide::Early && c.attempt == 0 && !plan.contains_key(&c.step) {
                decide(decision(&c, d, Decision::Approve), &mut held);
            }
            for d in held.iter().filter(|d| d.common.step < c.step) {
                decisions.send(d, &[]).expect("send decision");
            }
            held.retain(|d| d.common.step >= c.step);
        }
        while let Some(m) = results.receive().expect("receive") {
            let h = *m.header();
            let c = h.common;
            out.results.entry(key(&c)).or_default().push(h);
            match (plan.get(&c.step), c.attempt) {
                // As the router does: the re-run asked for, and one decision for the step once
                // it is resolved — `repeat` naming the re-run, or `approve` naming attempt 0.
                (Some(r), 0) => {
                    let rr = RerunHeader {
                        common: Common::new(Source::Base, c.episode, c.step, 1),
                        observation: r.observation as u32,
                        sampling: Sampling::Greedy as u32,
                        ..Default::default()
                    };
                    reruns.send(&rr, &[]).expect("send rerun");
                }
                (Some(r), 1) => {
                    let approved = (c.episode, c.step, r.approve);
                    let digest = out.chunks.get(&approved).map_or(0, |(d, _)| *d);
                    let how = match r.approve {
                        0 => Decision::Approve,
                        _ => Decision::Repeat,
                    };
                    let mut d = decision(&c, digest, how);
                    d.common.attempt = r.approve;
                    decide(d, &mut held);
                }
                (None, _) if when == Decide::Early => {}
                (None, _) => decide(decision(&c, h.chunk_digest, Decision::Approve), &mut held),
                (Some(_), _) => panic!("an attempt nobody asked for: {h:?}"),
            }
        }
        if !sim_done && sim.child.try_wait().expect("try_wait").is_some() {
            sim_done = true;
        }
        // Once the sim is gone its last frames are read; done when every chunk is judged.
        if sim_done && out.chunks.keys().all(|k| out.results.contains_key(k)) {
            break;
        }
        assert!(
            start.elapsed() < HANG_GUARD,
            "not every attempt was judged: {} chunks, {} results",
            out.chunks.len(),
            out.results.len()
        );
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
    out.sim = sim.wait_event("summary");
    assert!(sim.wait().success(), "{}", sim.stderr_text());
    side.signal("TERM");
    out.sidecar = side.wait_event("summary");
    assert!(side.wait().success(), "{}", side.stderr_text());
    out
}

#[test]
fn a_rerun_is_judged_on_its_own_frames_and_advances_the_lstm_once() {
    let plain = run("rerun_plain", &BTreeMap::new(), Decide::AtOnce);
    let plan = BTreeMap::from([
        // A greedy repeat of the same observation reproduces the chunk; the repeat is approved.
        (
            3,
            Rerun {
                observation: ObservationMode::Same,
                approve: 1,
            },
        ),
        // A fresh observation draws anew; the router keeps the first attempt.
        (
            6,
            Rerun {
                observation: ObservationMode::Fresh,
                approve: 0,
            },
        ),
    ]);
    let rerun = run("rerun_plan", &plan, Decide::AtOnce);
    assert_eq!(rerun.sim["reruns"], 2, "{}", rerun.sim);
    // The same with every decision sent after the next step's chunk: each step's SAFE score
    // waits for the decision on the one before instead of falling back to its last attempt.
    let late = run("rerun_late", &plan, Decide::Late);
    assert_eq!(late.sim["reruns"], 2, "{}", late.sim);
    let early = run("rerun_early", &plan, Decide::Early);
    assert_eq!(early.sim["reruns"], 2, "{}", early.sim);

    for r in [&plain, &rerun, &late, &early] {
        assert!(r.chunks.len() > 10, "{} chunks", r.chunks.len());
        for (k, (digest, _)) in &r.chunks {
            let got = &r.results[k];
            assert_eq!(got.len(), 1, "{k:?}: {} results", got.len());
            let m = &got[0];
            assert_eq!(m.chunk_digest, *digest, "{k:?}: judged on its own chunk");
            assert_eq!(m.features_attempt, k.2, "{k:?}: on its own features");
            assert!(m.valid & Validity::SAFE != 0, "{k:?}: {m:?}");
            assert_eq!(
                m.reasons & (Reason::FEATURES_FALLBACK | Reason::MISSING_INPUT),
                0,
                "{k:?}: every step was decided in time: {m:?}"
            );
        }
        assert_eq!(r.results.len(), r.chunks.len(), "no result without a chunk");
        assert_eq!(r.sidecar["join"]["holes"], 0, "{}", r.sidecar);
    }

    let one = |r: &Run, step: u64, attempt: u32| {
        let (&k, v) = r
            .results
            .iter()
            .find(|(k, _)| k.1 == step && k.2 == attempt)
            .unwrap_or_else(|| panic!("no result for step {step} attempt {attempt}"));
        (k, v[0])
    };
    // Step 3: the repeat has the first attempt's chunk and, from the same state, its score.
    let (k0, a0) = one(&rerun, 3, 0);
    let (k1, a1) = one(&rerun, 3, 1);
    assert_eq!(rerun.chunks[&k0].1, rerun.chunks[&k1].1, "same chunk");
    assert_ne!(
        a0.chunk_digest, a1.chunk_digest,
        "the digest names the attempt"
    );
    assert_eq!(a0.safe_score.to_bits(), a1.safe_score.to_bits());
    // Step 6: a fresh observation is another input, scored from the same state before it.
    let (_, f0) = one(&rerun, 6, 0);
    let (_, f1) = one(&rerun, 6, 1);
    assert_ne!(f0.safe_score.to_bits(), f1.safe_score.to_bits());

    // Every step's first attempt scores as without re-runs: the LSTM advanced once per step,
    // on the attempt the router approved.
    let first: Vec<_> = rerun.results.iter().filter(|(k, _)| k.2 == 0).collect();
    assert_eq!(
        first.len(),
        plain.results.len(),
        "the same episode, step for step"
    );
    for (k, m) in first {
        let p = &plain.results[k][0];
        assert_eq!(
            m[0].safe_score.to_bits(),
            p.safe_score.to_bits(),
            "{k:?}: {} with re-runs, {} without",
            m[0].safe_score,
            p.safe_score
        );
    }
    // Decided late, early or at once, every attempt's result is the same, bit for bit (the
    // runs' clocks aside).
    let bits = |m: &MonitorHeader| {
        let mut m = masked(m);
        m.common.t_capture_ns = 0;
        bytemuck::bytes_of(&m).to_vec()
    };
    for other in [&late, &early] {
        assert_eq!(other.results.len(), rerun.results.len());
        for (k, m) in &rerun.results {
            let o = other.results.get(k).map(|v| bits(&v[0]));
            assert_eq!(o, Some(bits(&m[0])), "{k:?}: {:?}", other.results.get(k));
        }
    }
}

/// The strong model asked for steps 2 and 5 of one base episode, beside a sidecar given
/// `extra`; its results, its chunks and the sidecar's summary.
fn strong_run(tag: &str, extra: &[&str]) -> (Run, Vec<MonitorHeader>) {
    let env = Env::new(tag);
    let router = Router::new(&env);
    let (base, strong) = (Some(Source::Base), Some(Source::Strong));
    let base_results = router.subscriber::<MonitorHeader>(base, Signal::Monitor);
    let strong_results = router.subscriber::<MonitorHeader>(strong, Signal::Monitor);
    let actions = router.subscriber::<ActionHeader>(strong, Signal::Action);
    let reruns = router.publisher::<RerunHeader>(strong, Signal::Rerun);
    let mut args = vec!["sidecar", "--models", MODELS, "--json"];
    args.extend_from_slice(extra);
    let mut side = env.spawn(&args);
    side.wait_event("sidecar");
    let seed = ["--profile", "tiny", "--seed", "11"];
    let mut helper = env.spawn(&[&["sim", "--role", "strong"], &seed[..]].concat());
    helper.wait_event("ready");
    let mut sim = env.spawn(&[&["sim", "--hz", HZ, "--episodes", "1"], &seed[..]].concat());
    let (mut out, mut base_seen) = (Run::default(), 0);
    let mut sim_done = false;
    let start = Instant::now();
    loop {
        while let Some(m) = base_results.receive().expect("receive") {
            let c = m.header().common;
            base_seen += 1;
            if c.step == 2 || c.step == 5 {
                let rr = RerunHeader {
                    common: Common::new(Source::Strong, c.episode, c.step, 1),
                    observation: ObservationMode::Fresh as u32,
                    sampling: Sampling::Greedy as u32,
                    ..Default::default()
                };
                reruns.send(&rr, &[]).expect("send rerun");
            }
        }
        while let Some(a) = actions.receive().expect("receive") {
            let c = a.header().common;
            let d = hash::chunk_digest(&c, a.payload());
            out.chunks.insert(key(&c), (d, a.payload().to_vec()));
        }
        while let Some(m) = strong_results.receive().expect("receive") {
            let h = *m.header();
            out.results.entry(key(&h.common)).or_default().push(h);
        }
        if !sim_done && sim.child.try_wait().expect("try_wait").is_some() {
            sim_done = true;
        }
        let judged = out.chunks.keys().all(|k| out.results.contains_key(k));
        if sim_done && out.chunks.len() == 2 && (judged || extra.is_empty()) {
            break;
        }
        assert!(
            start.elapsed() < HANG_GUARD,
            "{base_seen} base results, {} strong chunks, {} strong results",
            out.chunks.len(),
            out.results.len()
        );
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
    assert!(sim.wait().success(), "{}", sim.stderr_text());
    helper.signal("TERM");
    assert!(helper.wait().success(), "{}", helper.stderr_text());
    if extra.is_empty() {
        out.sim = side.wait_event("source_unmodelled");
    }
    side.signal("TERM");
    out.sidecar = side.wait_event("summary");
    assert!(side.wait().success(), "{}", side.stderr_text());
    let flat = out.results.values().flatten().copied().collect();
    (out, flat)
}

/// The tiny heads as a user would have them for the stronger model: the simulator's strong
/// role encodes hidden states as the base one does, so only the manifests' source differs.
fn strong_models(dir: &std::path::Path) -> String {
    std::fs::create_dir_all(dir).expect("dir");
    for entry in std::fs::read_dir(MODELS).expect("models") {
        let path = entry.expect("entry").path();
        let name = path.file_name().expect("name");
        let bytes = std::fs::read(&path).expect("read");
        let bytes = if path.extension().is_some_and(|e| e == "json") {
            String::from_utf8(bytes)
                .expect("utf-8")
                .replace("\"source\": \"base\"", "\"source\": \"strong\"")
                .into_bytes()
        } else {
            bytes
        };
        std::fs::write(dir.join(name), bytes).expect("write");
    }
    dir.to_string_lossy().into_owned()
}

#[test]
fn the_stronger_model_is_judged_in_its_own_lane_or_reported_without_models() {
    let dir = std::env::temp_dir().join(format!("vigil-strong-models-{}", std::process::id()));
    let strong = strong_models(&dir);
    let (with, results) = strong_run("strong_lane", &["--strong-models", &strong]);
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(results.len(), 2, "{:?}", with.sidecar);
    for (k, (digest, _)) in &with.chunks {
        let got = &with.results[k];
        assert_eq!(got.len(), 1, "{k:?}");
        let m = &got[0];
        assert_eq!(m.common.source, Source::Strong as u32);
        assert_eq!(m.chunk_digest, *digest, "{k:?}");
        let want = Validity::DISTANCE | Validity::SAFE;
        assert_eq!(m.valid & want, want, "{k:?}: {m:?}");
        assert_eq!(m.reasons & Reason::MISSING_INPUT, 0, "{k:?}: {m:?}");
    }
    let lanes = with.sidecar["lanes"].as_array().expect("lanes");
    assert_eq!(lanes.len(), 2, "{}", with.sidecar);
    assert_eq!(lanes[1]["source"], "strong");
    assert_eq!(lanes[1]["published"], 2, "{}", with.sidecar);
    assert_eq!(with.sidecar["unmodelled"]["strong"], 0);

    // Without models for it, the strong source's frames are reported and counted, not scored.
    let (without, results) = strong_run("strong_unmodelled", &[]);
    assert!(results.is_empty(), "{results:?}");
    assert_eq!(
        without.sidecar["unmodelled"]["strong"], 2,
        "{}",
        without.sidecar
    );
    assert_eq!(without.sim["source"], "strong", "{}", without.sim);
}
