//! The monitor over the simulator's frames with the shipped `tiny` heads on tract: every
//! attempt gets one result with its chunk's digest and every score; a missing, broken or
//! foreign frame gives its reason and never a clean result; a re-run is scored from the state
//! before its step and only the approved attempt advances the SAFE history (`history`).

use std::path::PathBuf;
use std::sync::Arc;

use ipc_schemas::*;

use super::*;
use crate::clock::ManualClock;
use crate::heads::Backend;
use crate::policy::Policy;
use crate::sidecar::models::{Models, SafeHead};
use crate::sim::difficulty::FROZEN;
use crate::sim::profile::Profile;
use crate::sim::signals::{Draw, Generator, StepFrames};
use crate::sim::world::{advance, Episode, World};

#[derive(Default)]
struct Collect {
    results: Vec<(MonitorHeader, Option<usize>, Closed)>,
}

impl ResultSink for Collect {
    fn result(&mut self, r: &MonitorHeader, map: Option<MapView<'_>>, how: Closed, _: Timing) {
        self.results.push((*r, map.map(|m| m.map.len()), how));
    }
}

const LAX: Thresholds = Thresholds {
    version: 7,
    probe_approach_m: 100.0,
    probe_close_m: 100.0,
    min_lift: 0.0,
    safe_alarm: 1e9,
    lift_window: 1,
    safe_band: Vec::new(),
};

fn models(safe: SafeHead) -> Models {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("monitor-models/tiny");
    Models::load(&dir, &Backend::Tract, Source::Base, safe).expect("tiny defaults")
}

fn generator() -> Generator {
    let policy = Policy::load(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/policy.example.toml"
    )))
    .expect("example policy");
    Generator::new(
        Profile::by_name("tiny").expect("tiny"),
        FROZEN,
        11,
        false,
        &policy,
    )
    .expect("generator")
}

struct Bench {
    gen: Generator,
    clock: Arc<ManualClock>,
    monitor: Monitor<Arc<ManualClock>>,
    sink: Collect,
    frames: StepFrames,
}

impl Bench {
    fn new(safe: SafeHead) -> Bench {
        let clock = Arc::new(ManualClock::new(1_000_000_000));
        let monitor = Monitor::new(models(safe), LAX, Settings::default(), clock.clone());
        Bench {
            gen: generator(),
            clock,
            monitor,
            sink: Collect::default(),
            frames: StepFrames::default(),
        }
    }

    fn t(&self, e: u64, step: u64) -> u64 {
        1_000_000_000 + e * 100_000_000_000 + step * self.gen.profile.control_period_ns
    }

    fn start(&mut self, ep: &Episode) {
        let t = self.t(ep.episode, 0);
        self.clock.set(t);
        let ctx = self.gen.context(ep, t);
        self.monitor
            .frame(Frame::Context(&ctx, &[]), &mut self.sink);
    }

    /// Generates one attempt of the world's step into `self.frames` and files the robot state.
    fn draw(&mut self, ep: &Episode, w: &World, draw: Draw) {
        let t = self.t(ep.episode, w.step);
        self.clock.set(t);
        let r = self.gen.robot_state(w, t);
        self.monitor
            .frame(Frame::RobotState(&r, &[]), &mut self.sink);
        self.gen.step_into(ep, w, draw, t, &mut self.frames);
    }

    /// Files the drawn frames, `skip`ping those it names.
    fn file(&mut self, skip: &dyn Fn(Signal) -> bool) {
        let f = &self.frames;
        for (h, p) in &f.hidden {
            if !skip(Signal::Hidden) {
                self.monitor.frame(Frame::Hidden(h, p), &mut self.sink);
            }
        }
        for (h, p) in &f.k_vis {
            if !skip(Signal::KVis) {
                self.monitor.frame(Frame::KVis(h, p), &mut self.sink);
            }
        }
        for (h, p) in &f.q_act {
            if !skip(Signal::QAct) {
                self.monitor.frame(Frame::QAct(h, p), &mut self.sink);
            }
        }
        if !skip(Signal::Action) {
            let (h, p) = &f.action;
            self.monitor.frame(Frame::Action(h, p), &mut self.sink);
        }
    }

    fn episode(&mut self, e: u64) -> (Episode, u64) {
        let ep = Episode::draw(11, e, false, &FROZEN, &self.gen.violations);
        self.start(&ep);
        let mut w = World::start(&ep);
        while !w.done(&ep) {
            self.draw(&ep, &w, Draw::FIRST);
            self.file(&|_| false);
            advance(&ep, &mut w, &self.frames.moves, &self.gen.difficulty);
        }
        (ep, w.step)
    }
}

#[test]
fn every_attempt_of_a_clean_run_gets_one_complete_result_with_its_digest() {
    let mut b = Bench::new(SafeHead::Lstm);
    let mut steps = 0;
    let mut digests = Vec::new();
    for e in 0..3 {
        let ep = Episode::draw(11, e, false, &FROZEN, &b.gen.violations);
        b.start(&ep);
        let mut w = World::start(&ep);
        while !w.done(&ep) {
            b.draw(&ep, &w, Draw::FIRST);
            let (h, p) = &b.frames.action;
            digests.push((e, w.step, hash::chunk_digest(&h.common, p)));
            b.file(&|_| false);
            advance(&ep, &mut w, &b.frames.moves, &b.gen.difficulty);
            steps += 1;
        }
    }
    let r = &b.sink.results;
    assert_eq!(r.len(), steps, "one result per attempt");
    let (mut not_visible, mut moving_away) = (0, 0);
    for ((m, map, how), (e, step, digest)) in r.iter().zip(&digests) {
        assert_eq!((m.common.episode, m.common.step), (*e, *step));
        assert_eq!(m.chunk_digest, *digest);
        assert_eq!(*how, Closed::Complete);
        assert_eq!(m.thresholds_version, 7);
        assert_eq!(map, &Some(b.gen.profile.n_vis()));
        let want = Validity::DISTANCE | Validity::SAFE | Validity::VISION_SHARE;
        assert_eq!(m.valid & want, want, "{m:?}");
        assert!((0.0..=1.0).contains(&m.safe_score), "{}", m.safe_score);
        if m.reasons & Reason::TARGET_NOT_VISIBLE != 0 {
            not_visible += 1;
        } else {
            assert!(m.valid & Validity::ATTENTION != 0, "{m:?}");
            assert!(m.lift.is_finite() && (0.0..=1.0).contains(&m.c_t));
        }
        // Lax thresholds, no router: the notes are that SAFE consumed attempt 0 and that a
        // chunk moved away from p̂ (then d_t is p̂'s distance to the tool, finite).
        let notes = Reason::FEATURES_FALLBACK | Reason::TARGET_NOT_VISIBLE | Reason::MOVING_AWAY;
        assert_eq!(m.reasons & !notes, 0, "{m:?}");
        assert!(m.d_t.is_finite(), "{m:?}");
        moving_away += usize::from(m.reasons & Reason::MOVING_AWAY != 0);
        assert!(m.compute_ns[3] >= m.compute_ns[0]);
    }
    assert!(
        not_visible * 4 < steps,
        "{not_visible} of {steps} out of view"
    );
    assert!(
        moving_away * 4 < steps,
        "{moving_away} of {steps} moving away"
    );
    let c = b.monitor.counters;
    assert_eq!(
        (c.results, c.missing_input, c.deadline_missed),
        (steps as u64, 0, 0)
    );
    assert_eq!(b.monitor.join_counters().holes, 0);
}

#[test]
fn the_streaming_score_equals_the_head_run_over_the_episode() {
    let mut b = Bench::new(SafeHead::Lstm);
    let (ep, steps) = b.episode(0);
    let mut head = models(SafeHead::Lstm).safe.expect("lstm").0.head;
    let mut w = World::start(&ep);
    let mut frames = StepFrames::default();
    let layer = head.manifest().layer;
    for (k, (m, _, _)) in b.sink.results.iter().enumerate() {
        b.gen
            .step_into(&ep, &w, Draw::FIRST, b.t(0, w.step), &mut frames);
        let (h, p) = frames
            .hidden
            .iter()
            .find(|(h, _)| h.layer == layer)
            .expect("the SAFE layer");
        assert_eq!(h.pooled, 1);
        let x: Vec<f32> = p
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        let want = head.run(&x).expect("step")[0];
        assert_eq!(
            m.safe_score, want,
            "step {k}: the LSTM carried over attempt 0's state"
        );
        advance(&ep, &mut w, &frames.moves, &b.gen.difficulty);
    }
    assert_eq!(b.sink.results.len() as u64, steps);
}

#[test]
fn missing_broken_and_foreign_frames_never_read_clean() {
    let mut b = Bench::new(SafeHead::Mlp);
    let ep = Episode::draw(11, 0, false, &FROZEN, &b.gen.violations);
    b.start(&ep);
    let w = World::start(&ep);
    // No q_act: published at the deadline with what it has.
    b.draw(&ep, &w, Draw::FIRST);
    b.file(&|s| s == Signal::QAct);
    assert!(b.sink.results.is_empty(), "waits for q_act");
    assert_eq!(
        b.monitor.next_deadline(),
        Some(b.clock.now_ns() + 100_000_000)
    );
    b.clock.advance(100_000_000);
    b.monitor.poll(&mut b.sink);
    let (m, map, how) = b.sink.results.pop().expect("expired");
    assert_eq!((how, map), (Closed::Expired, None));
    assert_ne!(m.reasons & Reason::MISSING_INPUT, 0);
    assert_ne!(m.reasons & Reason::DEADLINE_MISSED, 0);
    assert_eq!(m.valid & Validity::ATTENTION, 0);
    assert_ne!(m.valid & Validity::DISTANCE, 0, "the probe still judged");

    // A NaN in the hidden state: rejected, the SAFE state untouched, the result not clean.
    let mut w2 = w.clone();
    w2.step = 1;
    b.draw(&ep, &w2, Draw::FIRST);
    let (h, p) = &mut b.frames.hidden[1];
    assert_eq!(h.layer, 2);
    p[..4].copy_from_slice(&f32::NAN.to_le_bytes());
    b.file(&|_| false);
    let (m, _, how) = b.sink.results.pop().expect("complete");
    assert_eq!(how, Closed::Complete);
    assert_ne!(m.reasons & Reason::REJECTED_INPUT, 0, "{m:?}");
    assert_eq!(m.valid & (Validity::SAFE | Validity::DISTANCE), 0);
    assert_eq!(b.monitor.counters.faults.get("non_finite"), 1);

    // Another model's hidden state: model_mismatch, no probe score.
    w2.step = 2;
    b.draw(&ep, &w2, Draw::FIRST);
    b.frames.hidden[1].0.common.model_id ^= 1;
    b.file(&|_| false);
    let (m, _, _) = b.sink.results.pop().expect("complete");
    assert_ne!(m.reasons & Reason::MODEL_MISMATCH, 0, "{m:?}");
    assert_eq!(m.valid & Validity::SAFE, 0);

    // A frame of another source is not attributed at all (it names another model's
    // attempt); one of another schema is this step's part, rejected: `rejected_input`.
    w2.step = 3;
    b.draw(&ep, &w2, Draw::FIRST);
    b.frames.action.0.common.source = Source::Strong as u32;
    b.frames.k_vis[1].0.common.schema_version += 1;
    b.file(&|_| false);
    assert!(b.sink.results.is_empty());
    assert_eq!(b.monitor.counters.faults.get("wrong_source"), 1);
    assert_eq!(b.monitor.counters.faults.get("schema_version"), 1);
    b.monitor.flush(&mut b.sink);
    let (m, _, _) = b.sink.results.pop().expect("flushed");
    assert_ne!(
        m.reasons & Reason::MISSING_INPUT,
        0,
        "the action never came"
    );
    assert_ne!(
        m.reasons & Reason::REJECTED_INPUT,
        0,
        "k_vis came, rejected"
    );
    assert_eq!(m.chunk_digest, 0, "no chunk judged");

    // No context for the episode: the attempt waits for it, and at its deadline d_t and c_t
    // cannot be had.
    let ep1 = Episode::draw(11, 1, false, &FROZEN, &b.gen.violations);
    let w = World::start(&ep1);
    b.draw(&ep1, &w, Draw::FIRST);
    b.file(&|_| false);
    assert!(b.sink.results.is_empty(), "waits for its context");
    assert_eq!(b.monitor.waiting(), 1);
    b.clock.advance(100_000_000);
    b.monitor.poll(&mut b.sink);
    let (m, _, how) = b.sink.results.pop().expect("expired");
    assert_eq!(how, Closed::Expired);
    assert_ne!(m.reasons & Reason::MISSING_INPUT, 0);
    assert_eq!(m.valid & (Validity::DISTANCE | Validity::ATTENTION), 0);
    assert!(m.chunk_digest != 0);
    // Counted by each part that needed it: the chunk's motion and M_t's region.
    assert_eq!(b.monitor.counters.faults.get("no_context"), 2);
}

#[test]
fn the_same_frames_on_the_same_clock_give_the_same_results_bit_for_bit() {
    let gen = generator();
    let run = |gen: &Generator| {
        let mut r = crate::offline::in_process::InProcessRun::new(gen, 11);
        let mut m = Monitor::new(
            models(SafeHead::Lstm),
            LAX,
            Settings::default(),
            r.clock.clone(),
        );
        let mut sink = Collect::default();
        for e in 0..3 {
            r.episode(&mut m, e, &mut sink);
        }
        sink.results
            .iter()
            .flat_map(|(h, _, _)| bytemuck::bytes_of(h).to_vec())
            .collect::<Vec<u8>>()
    };
    let (a, b) = (run(&gen), run(&gen));
    assert!(a.len() > 30 * core::mem::size_of::<MonitorHeader>());
    assert!(a == b, "a replay of the same frames differs");
}

#[test]
fn full_hidden_states_are_pooled_by_the_sidecar_to_what_the_vla_would_have_pooled() {
    let run = |gen: &Generator| {
        let mut r = crate::offline::in_process::InProcessRun::new(gen, 11);
        let mut m = Monitor::new(
            models(SafeHead::Lstm),
            LAX,
            Settings::default(),
            r.clock.clone(),
        );
        let mut sink = Collect::default();
        r.episode(&mut m, 0, &mut sink);
        sink.results
    };
    let pooled = run(&generator());
    let full = run(&generator().with_full_hidden());
    assert_eq!(pooled.len(), full.len());
    for ((a, _, _), (b, _, _)) in pooled.iter().zip(&full) {
        assert_eq!(a.chunk_digest, b.chunk_digest);
        assert_eq!(b.reasons & Reason::REJECTED_INPUT, 0, "{b:?}");
        for (x, y) in a.p_hat.iter().zip(&b.p_hat) {
            assert!((x - y).abs() < 1e-3, "{:?} vs {:?}", a.p_hat, b.p_hat);
        }
        assert!((a.safe_score - b.safe_score).abs() < 1e-3);
    }
}

/// One tiny episode with the context's target masks all `cell` (the same for every patch);
/// `probe` false judges it with the attention monitor alone (no p̂).
fn masked_episode(cell: u8, probe: bool) -> Vec<MonitorHeader> {
    let mut b = Bench::new(SafeHead::None);
    if !probe {
        let mut m = models(SafeHead::None);
        m.probe = None;
        b.monitor = Monitor::new(m, LAX, Settings::default(), b.clock.clone());
    }
    let ep = Episode::draw(11, 0, false, &FROZEN, &b.gen.violations);
    let t = b.t(0, 0);
    b.clock.set(t);
    let mut ctx = b.gen.context(&ep, t);
    let cells: u32 = ctx.cameras[..ctx.n_cameras as usize]
        .iter()
        .map(|c| c.grid_rows * c.grid_cols)
        .sum();
    (ctx.mask_offset, ctx.mask_bytes) = (0, u64::from(cells));
    let masks = vec![cell; cells as usize];
    ctx.common.payload_len = u64::from(cells);
    b.monitor.frame(Frame::Context(&ctx, &masks), &mut b.sink);
    let mut w = World::start(&ep);
    while !w.done(&ep) {
        b.draw(&ep, &w, Draw::FIRST);
        b.file(&|_| false);
        advance(&ep, &mut w, &b.frames.moves, &b.gen.difficulty);
    }
    assert_eq!(b.monitor.counters.faults.get("payload_length"), 0);
    b.sink.results.iter().map(|r| r.0).collect()
}

#[test]
fn the_contexts_target_mask_is_the_region_when_given() {
    // Ω = every patch of every camera: all of M_t is on it, at the share its size predicts.
    let all = masked_episode(1, true);
    assert!(all.len() > 5);
    for m in &all {
        assert_ne!(m.valid & Validity::ATTENTION, 0, "{m:?}");
        assert!(
            (m.c_t - 1.0).abs() < 1e-4 && (m.lift - 1.0).abs() < 1e-4,
            "{m:?}"
        );
    }
    // An empty mask: the target is in no camera's view, whatever p̂ says.
    for m in &masked_episode(0, true) {
        assert_eq!(m.valid & Validity::ATTENTION, 0, "{m:?}");
        assert_ne!(m.reasons & Reason::TARGET_NOT_VISIBLE, 0, "{m:?}");
    }
}

#[test]
fn target_masks_score_the_attention_monitor_without_a_probe() {
    // A directory with only attention.toml (a VLA attached before any head was trained):
    // Ω comes from the context's masks, so c_t and the lift need no p̂.
    let all = masked_episode(1, false);
    assert!(all.len() > 5);
    for m in &all {
        assert_ne!(m.valid & Validity::ATTENTION, 0, "{m:?}");
        assert_eq!(m.valid & Validity::DISTANCE, 0, "no probe, no d_t: {m:?}");
        assert!((m.c_t - 1.0).abs() < 1e-4, "{m:?}");
    }
}

#[test]
fn the_attention_trigger_waits_for_its_window() {
    let clock = Arc::new(ManualClock::new(1_000_000_000));
    // Every lift is "low"; with a window of 3 the first two valid steps cannot trigger.
    let th = Thresholds {
        min_lift: 1e9,
        lift_window: 3,
        ..LAX
    };
    let mut b = Bench::new(SafeHead::None);
    b.monitor = Monitor::new(
        models(SafeHead::None),
        th,
        Settings::default(),
        clock.clone(),
    );
    b.clock = clock;
    for e in 0..2 {
        b.sink.results.clear();
        b.episode(e);
        let valid: Vec<&MonitorHeader> = b
            .sink
            .results
            .iter()
            .map(|r| &r.0)
            .filter(|m| m.valid & Validity::ATTENTION != 0)
            .collect();
        assert!(valid.len() > 5, "{} attention-valid steps", valid.len());
        // The window counts every attention-valid step; the trigger applies where Ω is the
        // grasp target (not while the object is carried).
        let mut carried = 0;
        for (n, m) in valid.iter().enumerate() {
            let fired = m.triggers & Trigger::ATTENTION != 0;
            let defined = crate::sidecar::result::attention_defined(m.phase);
            carried += usize::from(!defined);
            assert_eq!(
                fired,
                n >= 2 && defined,
                "episode {e}, valid step {n}: {m:?}"
            );
        }
        assert!(
            carried > 0 && carried < valid.len(),
            "{carried} transport steps"
        );
    }
}

/// Runs episode `e` with every step's frames passed through `edit` before they are filed;
/// the results and the faults counted.
fn edited_run(e: u64, edit: &dyn Fn(&mut StepFrames)) -> (Vec<MonitorHeader>, u64) {
    let mut b = Bench::new(SafeHead::None);
    let ep = Episode::draw(11, e, false, &FROZEN, &b.gen.violations);
    b.start(&ep);
    let mut w = World::start(&ep);
    while !w.done(&ep) {
        b.draw(&ep, &w, Draw::FIRST);
        edit(&mut b.frames);
        b.file(&|_| false);
        advance(&ep, &mut w, &b.frames.moves, &b.gen.difficulty);
    }
    let faults = b.monitor.counters.faults.get("non_finite");
    (b.sink.results.iter().map(|r| r.0).collect(), faults)
}

/// Runs episode `e` with every `q_act` frame passed through `edit` before it is filed.
fn edited_episode(e: u64, edit: &dyn Fn(&mut QActHeader, &mut Vec<u8>)) -> Vec<MonitorHeader> {
    edited_run(e, &|f: &mut StepFrames| {
        for (h, p) in &mut f.q_act {
            edit(h, p);
        }
    })
    .0
}

#[test]
fn only_the_head_the_monitor_reads_is_checked_for_finiteness() {
    // tiny: 4 query heads over 2 KV heads; attention.toml reads head 1, so KV head 0.
    let nan_at = |f: &mut StepFrames, kv: usize, head: usize| {
        for (h, p) in &mut f.k_vis {
            let at = h.k_offset as usize + (kv * h.head_dim as usize + 3) * 4;
            p[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        }
        for (h, p) in &mut f.q_act {
            let row = h.n_heads as usize * h.head_dim as usize;
            let at = h.q_offset as usize + (row + head * h.head_dim as usize) * 4;
            p[at..at + 4].copy_from_slice(&f32::INFINITY.to_le_bytes());
        }
    };
    let (clean, none) = edited_run(4, &|_| {});
    let attended = clean
        .iter()
        .filter(|m| m.valid & Validity::ATTENTION != 0)
        .count();
    assert!(
        attended > 5 && none == 0,
        "{attended} attended, {none} faults"
    );
    // NaN and Inf in the heads nothing reads: the same results, bit for bit, no fault.
    let (elsewhere, faults) = edited_run(4, &|f| nan_at(f, 1, 3));
    assert_eq!(faults, 0);
    assert_eq!(
        bytemuck::cast_slice::<_, u8>(&elsewhere),
        bytemuck::cast_slice::<_, u8>(&clean)
    );
    // In the keys or the queries the monitor reads: refused with the reason, every step.
    for (kv, head) in [(0, 3), (1, 1)] {
        let (read, faults) = edited_run(4, &|f| nan_at(f, kv, head));
        assert_eq!(read.len(), clean.len());
        assert!(
            faults >= read.len() as u64,
            "kv {kv} head {head}: {faults} faults"
        );
        for m in &read {
            assert_eq!(m.valid & Validity::ATTENTION, 0, "{m:?}");
            assert_ne!(m.reasons & Reason::REJECTED_INPUT, 0, "{m:?}");
        }
    }
}

#[test]
fn a_vision_share_above_one_is_inconsistent_input_not_a_score() {
    // As published, the simulator's log-sum-exp fits its own scores: shares within (0, 1].
    let shares: Vec<f32> = edited_episode(3, &|_, _| {})
        .iter()
        .filter(|m| m.valid & Validity::VISION_SHARE != 0)
        .map(|m| m.vision_share)
        .collect();
    assert!(shares.len() > 5, "{shares:?}");
    assert!(shares.iter().all(|s| *s > 0.0 && *s <= 1.0), "{shares:?}");
    // A log-sum-exp 5 nats short (as from scores other than the ones vigil computes) gives a
    // share 148 times too large: the attention scores are refused with the reason, never a lift.
    let short = |h: &mut QActHeader, p: &mut Vec<u8>| {
        let at = h.lse_offset as usize..(h.lse_offset + h.lse_bytes) as usize;
        for c in p[at].chunks_exact_mut(4) {
            let v = f32::from_le_bytes([c[0], c[1], c[2], c[3]]) - 5.0;
            c.copy_from_slice(&v.to_le_bytes());
        }
    };
    let results = edited_episode(3, &short);
    assert!(results.len() > 5);
    let flagged = results
        .iter()
        .filter(|m| m.reasons & Reason::REJECTED_INPUT != 0)
        .count();
    for m in &results {
        assert_eq!(m.valid & Validity::ATTENTION, 0, "{m:?}");
        assert_eq!(m.valid & Validity::VISION_SHARE, 0, "{m:?}");
    }
    assert!(
        flagged >= shares.len(),
        "{flagged} flagged, {} shares before",
        shares.len()
    );
}

mod history;
