//! The recording pipeline in-process, fed frames whose untrusted header fields do what a broken
//! or hostile publisher might: steps at u64::MAX, steps that go backwards, new episodes from
//! step 0, a step that never advances. Nothing panics or wraps (these tests build with
//! overflow checks on), sums saturate, and the flight recorder's ring stays within its bounds
//! with every eviction counted.

use std::collections::BTreeMap;
use std::sync::Arc;

use ipc_schemas::{Limits, MonitorHeader, Signal, Source, Trigger};
use vigil::clock::ManualClock;
use vigil::examples::{corrupt, example, Corruption, RawFrame};
use vigil::logfile::meta;
use vigil::logfile::reader::{ChannelInfo, LogReader, MessageMeta, Visitor};
use vigil::logfile::recorder::{RecordOptions, Recorder, ServiceDesc, Summary, TensorPolicy};
use vigil::logfile::writer::{LogWriter, WriterOptions};

fn options(tensors: TensorPolicy, window_frames: usize) -> RecordOptions {
    RecordOptions {
        tensors,
        window: 3,
        window_frames,
        window_bytes: 1 << 30,
        queue: 1 << 16,
        queue_bytes: 1 << 30,
        flush_ns: 1_000_000_000,
        limits: Limits::default(),
        frame_clock: false,
    }
}

/// Records `frames` (service index, frame) through a recorder with services `signals`.
fn record(
    name: &str,
    opts: RecordOptions,
    signals: &[Signal],
    frames: &[(usize, RawFrame)],
) -> Summary {
    let (summary, dir) = record_in(name, opts, signals, frames);
    let _ = std::fs::remove_dir_all(&dir);
    summary
}

/// [`record`], leaving the log (`run.mcap`) in the directory returned.
fn record_in(
    name: &str,
    opts: RecordOptions,
    signals: &[Signal],
    frames: &[(usize, RawFrame)],
) -> (Summary, std::path::PathBuf) {
    let dir = std::env::temp_dir().join(format!("vigil-pipeline-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let wopts = WriterOptions {
        out: dir.join("run.mcap"),
        compression: None,
        chunk_size: 1 << 20,
        rotate_bytes: None,
        rotate_ns: None,
        sync: false,
    };
    let writer = LogWriter::create(wopts, meta::RUN, BTreeMap::new(), vec![], 0).expect("writer");
    let clock = Arc::new(ManualClock::new(1));
    let rec = Recorder::spawn(writer, opts, clock).expect("recorder");
    for (i, &signal) in signals.iter().enumerate() {
        rec.register(
            i,
            ServiceDesc {
                name: format!("t/robot0/base/{}", signal.as_str()),
                signal,
                source: Some(Source::Base),
                layer: signal.layered().then_some(8),
            },
        );
    }
    for (i, f) in frames {
        rec.offer(*i, 1, &f.header, &f.payload);
    }
    (rec.finish().expect("finish"), dir)
}

fn at(signal: Signal, episode: u64, step: u64) -> RawFrame {
    let mut f = example(signal, Source::Base, 1);
    let n = core::mem::size_of::<ipc_schemas::Common>();
    let mut c: ipc_schemas::Common = bytemuck::pod_read_unaligned(&f.header[..n]);
    c.episode = episode;
    c.step = step;
    f.header[..n].copy_from_slice(bytemuck::bytes_of(&c));
    f
}

fn triggered(episode: u64, step: u64) -> RawFrame {
    let mut f = at(Signal::Monitor, episode, step);
    let mut h: MonitorHeader = bytemuck::pod_read_unaligned(&f.header);
    h.triggers = Trigger::SAFE;
    f.header = bytemuck::bytes_of(&h).to_vec();
    f
}

#[test]
fn extreme_and_backward_steps_neither_panic_nor_wrap() {
    let steps = [
        (1, 0),
        (1, 1),
        (1, u64::MAX),
        (1, 3),
        (1, 2),
        (2, 0),
        (2, 5),
        (u64::MAX, u64::MAX),
    ];
    let mut frames: Vec<(usize, RawFrame)> = Vec::new();
    for &(e, s) in &steps {
        frames.push((0, at(Signal::Hidden, e, s)));
        frames.push((1, at(Signal::KVis, e, s)));
        frames.push((2, triggered(e, s)));
    }
    let signals = [Signal::Hidden, Signal::KVis, Signal::Monitor];
    for policy in [
        TensorPolicy::Window,
        TensorPolicy::All,
        TensorPolicy::Pooled,
    ] {
        let s = record(policy.as_str(), options(policy, 64), &signals, &frames);
        assert_eq!(s.received, frames.len() as u64);
        assert_eq!(s.rejected, 0, "{s:?}");
        // Episode 1: a hole of u64::MAX - 2 steps; episode 2: 4 more; episode u64::MAX starts
        // at step u64::MAX. Per service the sum saturates instead of wrapping.
        assert_eq!(s.steps_missed, u64::MAX, "{policy:?}: {s:?}");
        assert_eq!(s.steps_missed_start, u64::MAX, "{policy:?}: {s:?}");
        assert_eq!(s.triggers, steps.len() as u64);
    }
}

#[test]
fn a_step_that_never_advances_cannot_grow_the_flight_recorder() {
    let frames: Vec<(usize, RawFrame)> = (0..300).map(|_| (0, at(Signal::KVis, 1, 7))).collect();
    let s = record(
        "stuck",
        options(TensorPolicy::Window, 16),
        &[Signal::KVis],
        &frames,
    );
    assert_eq!(s.received, 300);
    assert_eq!(s.window_evicted, 300 - 16, "{s:?}");
    // Evicted and left-over frames are still written, as headers: every frame once.
    assert_eq!(s.window_discarded, 300, "{s:?}");
    assert_eq!(s.window_frames, 0);
    assert_eq!(s.steps_missed, 7, "steps 0-6 before the first frame");
}

#[test]
fn frames_of_an_unregistered_service_are_counted() {
    let frames = vec![(0, at(Signal::Action, 1, 0)), (5, at(Signal::Action, 1, 1))];
    let s = record(
        "unregistered",
        options(TensorPolicy::Pooled, 16),
        &[Signal::Action],
        &frames,
    );
    assert_eq!(s.unregistered, 1, "{s:?}");
}

#[test]
fn a_rejected_frame_is_no_missing_step() {
    // Step 1 of k_vis arrives with another schema version: rejected, counted as rejected, and
    // its step was seen (it is not a hole in the step sequence).
    let mut frames: Vec<(usize, RawFrame)> = (0..3).map(|s| (0, at(Signal::KVis, 1, s))).collect();
    let n = core::mem::size_of::<ipc_schemas::Common>();
    let mut c: ipc_schemas::Common = bytemuck::pod_read_unaligned(&frames[1].1.header[..n]);
    c.schema_version += 1;
    frames[1].1.header[..n].copy_from_slice(bytemuck::bytes_of(&c));
    let s = record(
        "rejected",
        options(TensorPolicy::All, 16),
        &[Signal::KVis],
        &frames,
    );
    assert_eq!((s.received, s.rejected), (3, 1), "{s:?}");
    assert_eq!(s.steps_missed, 0, "{s:?}");
}

/// Message sizes per topic.
#[derive(Default)]
struct Sizes(BTreeMap<String, Vec<usize>>);

impl Visitor for Sizes {
    fn message(&mut self, c: &ChannelInfo, _: MessageMeta, data: &[u8]) -> Result<(), String> {
        self.0.entry(c.topic.clone()).or_default().push(data.len());
        Ok(())
    }
}

#[test]
fn under_pooled_keys_are_checked_in_place_and_a_bad_one_is_still_kept_whole() {
    // The subscriber loop validates k_vis itself and copies only the header (`pooled` drops
    // the keys); a frame that fails goes whole to the rejects, as before.
    let mut frames: Vec<(usize, RawFrame)> = (0..4).map(|s| (0, at(Signal::KVis, 1, s))).collect();
    let payload = frames[2].1.payload.len();
    frames[2].1 = corrupt(&frames[2].1, Corruption::Nan).expect("a NaN k_vis");
    let (s, dir) = record_in(
        "pooled-keys",
        options(TensorPolicy::Pooled, 16),
        &[Signal::KVis],
        &frames,
    );
    assert_eq!(
        (s.received, s.rejected, s.dropped_queue),
        (4, 1, 0),
        "{s:?}"
    );
    let mut sizes = Sizes::default();
    LogReader::open(&dir.join("run.mcap"))
        .expect("open")
        .read(&mut sizes)
        .expect("read");
    let _ = std::fs::remove_dir_all(&dir);
    let rejects = &sizes.0[vigil::logfile::REJECTS_TOPIC];
    assert!(
        rejects.len() == 1 && rejects[0] > payload,
        "the reject keeps its {payload} payload bytes: {rejects:?}"
    );
    let keys = &sizes.0[&vigil::logfile::topic(Signal::KVis, Some(Source::Base), Some(8))];
    assert_eq!(keys.len(), 3, "{keys:?}");
    assert!(keys.iter().all(|&n| n < payload), "headers only: {keys:?}");

    // Valid keys take no room in the queue: a queue smaller than one frame's keys drops none
    // (copied whole, each would exceed it and be dropped).
    let valid: Vec<(usize, RawFrame)> = (0..4).map(|s| (0, at(Signal::KVis, 1, s))).collect();
    let mut small = options(TensorPolicy::Pooled, 16);
    small.queue_bytes = payload as u64 / 2;
    let s = record("pooled-small-queue", small, &[Signal::KVis], &valid);
    assert_eq!(
        (s.received, s.dropped_queue, s.rejected),
        (4, 0, 0),
        "{s:?}"
    );
}
