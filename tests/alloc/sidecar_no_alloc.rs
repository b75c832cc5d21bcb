//! The sidecar's per-step path — join, validation, pooling, keys and queries, attention,
//! decoding, d_t, c_t, the SAFE history (each step waiting for the router's decision on the
//! step before, which comes after its features) and the result — counted with a counting global
//! allocator over the simulator's steps after a warm-up episode: without heads it makes no
//! allocation at all; with the shipped heads on tract, every allocation is the backend's own
//! (the count equals what the same number of direct `Head::run` calls allocate), so vigil's
//! code adds none. The figures per call are printed for the note.

use std::path::PathBuf;
use std::sync::Arc;

use ipc_schemas::*;
use vigil::clock::ManualClock;
use vigil::heads::Backend;
use vigil::offline::in_process::capture_ns;
use vigil::policy::Policy;
use vigil::sidecar::join::Closed;
use vigil::sidecar::models::{Models, SafeHead};
use vigil::sidecar::monitor::{Frame, MapView, Monitor, ResultSink, Settings, Timing};
use vigil::sidecar::result::Thresholds;
use vigil::sim::difficulty::FROZEN;
use vigil::sim::profile::Profile;
use vigil::sim::signals::{Draw, Generator, StepFrames};
use vigil::sim::world::{advance, Episode, World};

use crate::counting;

/// Keeps the results in preallocated room.
struct Keep(Vec<MonitorHeader>);

impl ResultSink for Keep {
    fn result(&mut self, r: &MonitorHeader, _: Option<MapView<'_>>, _: Closed, _: Timing) {
        if self.0.len() < self.0.capacity() {
            self.0.push(*r);
        }
    }
}

const TH: Thresholds = Thresholds {
    version: 1,
    probe_approach_m: 0.1,
    probe_close_m: 0.1,
    min_lift: 0.5,
    safe_alarm: 0.9,
    lift_window: 3,
    safe_band: Vec::new(),
};

fn models(safe: SafeHead) -> Models {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("monitor-models/tiny");
    Models::load(&dir, &Backend::Tract, Source::Base, safe).expect("tiny defaults")
}

/// Allocations of the monitor's frame handling over episodes `1..=episodes` (episode 0 warms
/// up), the steps counted, and of them those whose result waited for the decision before.
fn count(
    monitor: &mut Monitor<Arc<ManualClock>>,
    clock: &ManualClock,
    gen: &Generator,
    episodes: u64,
) -> (u64, u64, u64) {
    let mut sink = Keep(Vec::with_capacity(4096));
    let mut frames = StepFrames::default();
    let (mut allocs, mut steps, mut waited) = (0, 0, 0);
    let mut decision: Option<DecisionHeader> = None;
    for e in 0..=episodes {
        let ep = Episode::draw(2, e, false, &gen.difficulty, &gen.violations);
        let ctx = gen.context(&ep, capture_ns(gen, e, 0));
        let mut w = World::start(&ep);
        monitor.frame(Frame::Context(&ctx, &[]), &mut sink);
        while !w.done(&ep) {
            let t = capture_ns(gen, e, w.step);
            clock.set(t);
            let r = gen.robot_state(&w, t);
            gen.step_into(&ep, &w, Draw::FIRST, t, &mut frames);
            let before = counting::allocs();
            counting::count(e > 0);
            monitor.frame(Frame::RobotState(&r, &[]), &mut sink);
            for (h, p) in &frames.hidden {
                monitor.frame(Frame::Hidden(h, p), &mut sink);
            }
            // The router's decision on the step before, read after this step's features.
            let waits = monitor.waiting() > 0;
            if let Some(d) = decision.take() {
                monitor.frame(Frame::Decision(&d, &[]), &mut sink);
            }
            for (h, p) in &frames.k_vis {
                monitor.frame(Frame::KVis(h, p), &mut sink);
            }
            for (h, p) in &frames.q_act {
                monitor.frame(Frame::QAct(h, p), &mut sink);
            }
            monitor.frame(Frame::Action(&frames.action.0, &frames.action.1), &mut sink);
            monitor.poll(&mut sink);
            counting::count(false);
            if e > 0 {
                allocs += counting::allocs() - before;
                steps += 1;
                waited += u64::from(waits);
            }
            decision = Some(DecisionHeader {
                common: Common::new(Source::Base, e, w.step, 0),
                decision: Decision::Approve as u32,
                would_have: Decision::Approve as u32,
                verdict: Verdict::Safe as u32,
                ..Default::default()
            });
            advance(&ep, &mut w, &frames.moves, &gen.difficulty);
        }
    }
    assert_eq!(
        sink.0.len() as u64,
        monitor.counters.results,
        "every result kept"
    );
    assert!(monitor.counters.results > steps, "results were made");
    (allocs, steps, waited)
}

fn generator() -> Generator {
    let policy = Policy::load(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/policy.example.toml"
    )))
    .expect("policy");
    Generator::new(
        Profile::by_name("tiny").expect("tiny"),
        FROZEN,
        2,
        false,
        &policy,
    )
    .expect("generator")
}

/// Allocations per `Head::run` of `kind`'s head, checked constant over calls.
fn per_call(safe: SafeHead, probe: bool) -> u64 {
    let mut m = models(safe);
    let head = if probe {
        &mut m.probe.as_mut().expect("probe").head
    } else {
        &mut m.safe.as_mut().expect("safe").0.head
    };
    let x: Vec<f32> = (0..head.dim())
        .map(|i| (i % 7) as f32 * 0.1 - 0.3)
        .collect();
    // Warm-up: tract's plan state, kept from call to call, settles over its first calls (tiny's
    // heads, measured: 44 allocations on the second call, then 20 on every call).
    for _ in 0..3 {
        head.run(&x).expect("warm");
    }
    let mut counts = Vec::with_capacity(16);
    for _ in 0..8 {
        let before = counting::allocs();
        counting::count(true);
        let _ = head.run(&x).expect("run");
        counting::count(false);
        counts.push(counting::allocs() - before);
    }
    assert!(counts.windows(2).all(|w| w[0] == w[1]), "{counts:?}");
    counts[0]
}

#[test]
fn the_monitor_allocates_nothing_per_step_beyond_the_onnx_backend() {
    let _serial = counting::serial();
    assert!(
        counting::counts_allocations(),
        "the counting allocator counts"
    );
    let gen = generator();
    let clock = Arc::new(ManualClock::new(0));

    // Attention, decoding, the join and the result alone: nothing at all.
    let mut no_heads = models(SafeHead::None);
    no_heads.probe = None;
    let mut m = Monitor::new(no_heads, TH, Settings::default(), clock.clone());
    let (allocs, steps, _) = count(&mut m, &clock, &gen, 3);
    assert!(steps > 20, "{steps} steps");
    assert_eq!(
        allocs, 0,
        "{allocs} allocations over {steps} steps without heads"
    );

    // With the probe and the SAFE LSTM: only what tract allocates per run.
    let (probe, lstm) = (
        per_call(SafeHead::Lstm, true),
        per_call(SafeHead::Lstm, false),
    );
    let mut m = Monitor::new(
        models(SafeHead::Lstm),
        TH,
        Settings::default(),
        clock.clone(),
    );
    let (allocs, steps, waited) = count(&mut m, &clock, &gen, 3);
    assert!(
        waited * 2 > steps,
        "{waited} of {steps} steps waited for a decision"
    );
    println!(
        "tract allocations per call: probe {probe}, SAFE LSTM {lstm}; per step {}",
        allocs as f64 / steps as f64
    );
    assert_eq!(
        allocs,
        steps * (probe + lstm),
        "over {steps} steps: the backend's {probe} + {lstm} per step, nothing else"
    );
}
