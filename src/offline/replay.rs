//! Replay: the sidecar's [`Monitor`] over a recorded log's frames, with the same code, join and
//! rules as the live process, so a log recorded with `--tensors all` gives back the live
//! results bit for bit (with the same models and thresholds), or what other models and
//! thresholds would have said.
//!
//! Data flow: the [`LogReader`] streams messages in log-time order (the recorder's receive
//! times) → [`Replayer::message`] decodes each frame; the monitor's inputs go through a
//! reorder buffer that releases them in the order they were *published* (`t_publish_ns`:
//! the recorder drains services in its own order, and the SAFE history must see the router's
//! decision for a step before the next step's features, as the live sidecar does) → each
//! released frame's payload is rebuilt from its logged tensors ([`crate::logfile::payload`])
//! and handed to the lane of its source, the robot-wide `robot_state` and `decision` to every
//! lane, on a manual clock set to the frame's publish time (so deadlines are the live ones,
//! measured on the publishers' clock) → each replayed result joins, under its attempt, the
//! live result the log holds and the episode's labels (outcome, truth) in a [`Row`] → rows go
//! to a [`RowSink`] once their episode is over (two episodes behind the newest, or at the
//! end), so memory stays bounded by the reorder window and two episodes of results.

use std::cmp::Reverse;
use std::collections::{BTreeMap, BinaryHeap};
use std::sync::Arc;

use ipc_schemas::*;

use crate::clock::ManualClock;
use crate::logfile::codec::Codec;
use crate::logfile::meta;
use crate::logfile::payload::assemble;
use crate::logfile::pooled::{decode_pooled, pooled_frame};
use crate::logfile::reader::{ChannelInfo, MessageMeta};
use crate::sidecar::join::Closed;
use crate::sidecar::models::TokensDiffer;
use crate::sidecar::monitor::{MapView, Monitor, ResultSink, Timing};

mod rows;

use rows::TimingCarry;
pub use rows::{masked, Comparison, EpisodeLabel, Row, RowKey, RowSink};

/// One source's monitor and the frames its models read.
pub struct Lane {
    pub monitor: Monitor<Arc<ManualClock>>,
    inputs: Vec<(Signal, Option<u32>)>,
    /// Per hidden layer read, the token range its heads pool over (for pooled records).
    tokens: Vec<(u32, HeadTokens)>,
}

/// The token range heads pool over (None: every token), or why they have none in common.
type HeadTokens = Result<Option<[u32; 2]>, TokensDiffer>;

impl Lane {
    /// A lane of `monitor`, whose models read `inputs`
    /// ([`crate::sidecar::models::Models::inputs`]).
    pub fn new(monitor: Monitor<Arc<ManualClock>>, inputs: Vec<(Signal, Option<u32>)>) -> Lane {
        let tokens = inputs
            .iter()
            .filter_map(|&(s, l)| l.filter(|_| s == Signal::Hidden))
            .map(|l| (l, monitor.models().hidden_tokens(l)))
            .collect();
        Lane {
            monitor,
            inputs,
            tokens,
        }
    }

    fn tokens(&self, layer: u32) -> HeadTokens {
        self.tokens
            .iter()
            .find(|(l, _)| *l == layer)
            .map_or(Ok(None), |(_, t)| *t)
    }

    fn reads(&self, signal: Signal, source: u32, layer: Option<u32>) -> bool {
        match signal {
            Signal::RobotState | Signal::Decision => true,
            _ => {
                source == self.monitor.source() as u32
                    && self.inputs.iter().any(|&(s, l)| s == signal && l == layer)
            }
        }
    }
}

/// Where the hidden states the heads read come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum HiddenFrom {
    /// The `hidden` frames' tensors (`--tensors all`).
    #[default]
    Frames,
    /// The `hidden_pooled` records, one per frame (`--tensors pooled` or `window`, whose full
    /// frames only surround triggers): [`crate::logfile::pooled`].
    Pooled,
}

/// How a replay went.
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct ReplayCounters {
    pub messages: u64,
    pub bytes: u64,
    /// Frames handed to a monitor.
    pub fed: u64,
    /// Frames of the monitors' inputs no lane reads (other layers, other sources).
    pub unread: u64,
    /// Frames that could not be decoded or rebuilt (counted by reason).
    pub unusable: BTreeMap<String, u64>,
    /// Frames released before their turn because the reorder buffer was full.
    pub reorder_overflow: u64,
    /// Frames whose publish stamp was older than frames already released (published more than
    /// the reorder window before the recorder logged them).
    pub out_of_order: u64,
    pub live_results: u64,
    pub replayed_results: u64,
    /// Attempts with more than one replayed (or live) result.
    pub duplicates: u64,
    pub rows: u64,
    pub comparisons: BTreeMap<String, u64>,
    /// Replayed results of other thresholds than the live ones beside them.
    pub other_thresholds: u64,
}

/// A frame waiting in the reorder buffer.
struct Held {
    signal: Signal,
    source: u32,
    layer: Option<u32>,
    header: Vec<u8>,
    payload: Vec<u8>,
}

/// Collects the lanes' results into rows, episode first (rows leave by episode).
#[derive(Default)]
struct Rows {
    rows: BTreeMap<(u64, u32, u64, u32), Row>,
    duplicates: u64,
    replayed: u64,
}

impl ResultSink for Rows {
    fn result(&mut self, r: &MonitorHeader, _: Option<MapView<'_>>, _: Closed, _: Timing) {
        let c = r.common;
        let row = self
            .rows
            .entry((c.episode, c.source, c.step, c.attempt))
            .or_default();
        self.replayed += 1;
        if row.replayed.is_some() {
            self.duplicates += 1;
        }
        row.replayed = Some(*r);
    }
}

/// The replay of one run (one log, or a rotated set read in order).
pub struct Replayer {
    lanes: Vec<Lane>,
    clock: Arc<ManualClock>,
    codec: Codec,
    reorder_ns: u64,
    reorder_frames: usize,
    held: BinaryHeap<Reverse<(u64, u64, usize)>>,
    slots: Vec<Option<Held>>,
    free: Vec<usize>,
    /// Payload buffers of fed frames, reused: a fresh 4 MB `k_vis` buffer each frame cost its
    /// page faults and the kernel's zeroing of every page.
    spare: Vec<Vec<u8>>,
    hidden_from: HiddenFrom,
    seq: u64,
    released_ns: u64,
    out: Rows,
    labels: BTreeMap<u64, EpisodeLabel>,
    newest_episode: u64,
    timing: TimingCarry,
    pub counters: ReplayCounters,
}

fn read<H: bytemuck::Pod>(bytes: &[u8]) -> Option<H> {
    bytemuck::try_pod_read_unaligned(bytes).ok()
}

/// The common block every header starts with.
fn common_of(header: &[u8]) -> Option<Common> {
    read(header.get(..core::mem::size_of::<Common>())?)
}

/// The layer a layered signal's header names.
fn layer_of(signal: Signal, header: &[u8]) -> Option<u32> {
    match signal {
        Signal::Hidden => read::<HiddenHeader>(header).map(|h| h.layer),
        Signal::KVis => read::<KVisHeader>(header).map(|h| h.layer),
        Signal::QAct => read::<QActHeader>(header).map(|h| h.layer),
        _ => None,
    }
}

/// Where a frame goes in the publish order: a publisher's stamp is when it sent the frame; one
/// from the future (another clock) or absent orders by the recorder's receive time instead.
fn order(common: &Common, m: MessageMeta) -> u64 {
    let t = common.t_publish_ns;
    if t > 0 && t <= m.log_time {
        t
    } else {
        m.log_time
    }
}

/// How many fed payloads are kept for reuse (a step's frames; more only hold memory).
const SPARE_PAYLOADS: usize = 16;

const INPUTS: [Signal; 7] = [
    Signal::Hidden,
    Signal::KVis,
    Signal::QAct,
    Signal::Action,
    Signal::Context,
    Signal::RobotState,
    Signal::Decision,
];

impl Replayer {
    /// A replay through `lanes`, whose monitors read `clock`. Frames are released in publish
    /// order within `reorder_ns` of the recorder's receive times, at most `reorder_frames` held.
    pub fn new(
        lanes: Vec<Lane>,
        clock: Arc<ManualClock>,
        reorder_ns: u64,
        reorder_frames: usize,
    ) -> Result<Replayer, crate::logfile::codec::CodecError> {
        Ok(Replayer {
            lanes,
            clock,
            codec: Codec::new()?,
            reorder_ns,
            reorder_frames: reorder_frames.max(1),
            held: BinaryHeap::new(),
            slots: Vec::new(),
            free: Vec::new(),
            spare: Vec::new(),
            hidden_from: HiddenFrom::Frames,
            seq: 0,
            released_ns: 0,
            out: Rows::default(),
            labels: BTreeMap::new(),
            newest_episode: 0,
            timing: TimingCarry::default(),
            counters: ReplayCounters::default(),
        })
    }

    pub fn lanes(&self) -> &[Lane] {
        &self.lanes
    }

    /// Reads the heads' hidden states from `from` (the log's tensor policy says which).
    pub fn read_hidden_from(&mut self, from: HiddenFrom) {
        self.hidden_from = from;
    }

    fn unusable(&mut self, why: &str) {
        *self.counters.unusable.entry(why.to_string()).or_default() += 1;
    }

    /// One message of the log, in log-time order; finished rows go to `sink`.
    pub fn message(
        &mut self,
        c: &ChannelInfo,
        m: MessageMeta,
        data: &[u8],
        sink: &mut dyn RowSink,
    ) -> Result<(), String> {
        self.counters.messages += 1;
        self.counters.bytes += data.len() as u64;
        let kind = c.metadata.get(meta::KIND).map(String::as_str);
        let Some(signal) = c.signal else {
            return Ok(());
        };
        if kind == Some("pooled") && self.hidden_from == HiddenFrom::Pooled {
            self.pooled(m, data);
            let release_before = m.log_time.saturating_sub(self.reorder_ns);
            return self.release(release_before, sink);
        }
        let wanted = INPUTS.contains(&signal)
            || matches!(signal, Signal::Monitor | Signal::Episode | Signal::Truth);
        let rows_elsewhere = signal == Signal::Hidden && self.hidden_from == HiddenFrom::Pooled;
        if kind != Some("frame") || !wanted || rows_elsewhere {
            return Ok(());
        }
        let frame = match self.codec.decode_frame_view(signal, data) {
            Ok(f) => f,
            Err(e) => {
                self.unusable(&format!("{}: {e}", signal.as_str()));
                return Ok(());
            }
        };
        let Some(common) = common_of(&frame.header) else {
            self.unusable(&format!("{}: header too short", signal.as_str()));
            return Ok(());
        };
        match signal {
            Signal::Monitor => self.live(&frame.header),
            Signal::Episode => self.episode(&frame.header, sink)?,
            Signal::Truth => {
                if let Some(t) = read::<TruthHeader>(&frame.header) {
                    let c = t.common;
                    let row = self
                        .out
                        .rows
                        .entry((c.episode, c.source, c.step, c.attempt));
                    row.or_default().truth = Some(t);
                }
            }
            _ => {
                let layer = layer_of(signal, &frame.header);
                if !self
                    .lanes
                    .iter()
                    .any(|l| l.reads(signal, common.source, layer))
                {
                    self.counters.unread += 1;
                    return Ok(());
                }
                let mut payload = self.spare.pop().unwrap_or_default();
                if let Err(e) = assemble(signal, &frame.header, &frame.tensors, &mut payload) {
                    self.unusable(&e.to_string());
                    return Ok(());
                }
                self.hold(
                    order(&common, m),
                    Held {
                        signal,
                        source: common.source,
                        layer,
                        header: frame.header,
                        payload,
                    },
                );
            }
        }
        let release_before = m.log_time.saturating_sub(self.reorder_ns);
        self.release(release_before, sink)
    }

    /// A `hidden_pooled` record: the hidden frame its lane's heads would have pooled.
    fn pooled(&mut self, m: MessageMeta, data: &[u8]) {
        let rec = match decode_pooled(&self.codec, data) {
            Ok(r) => r,
            Err(e) => return self.unusable(&format!("hidden_pooled: {e}")),
        };
        let common = rec.header.common;
        let layer = rec.header.layer;
        let lane = self
            .lanes
            .iter()
            .find(|l| l.reads(Signal::Hidden, common.source, Some(layer)));
        let Some(lane) = lane else {
            self.counters.unread += 1;
            return;
        };
        let tokens = match lane.tokens(layer) {
            Ok(t) => t,
            Err(e) => return self.unusable(&format!("hidden_pooled: {e}")),
        };
        let mut payload = self.spare.pop().unwrap_or_default();
        let h = match pooled_frame(&rec, tokens, &mut payload) {
            Ok(h) => h,
            Err(e) => return self.unusable(&format!("hidden_pooled: {e}")),
        };
        self.hold(
            order(&common, m),
            Held {
                signal: Signal::Hidden,
                source: common.source,
                layer: Some(layer),
                header: bytemuck::bytes_of(&h).to_vec(),
                payload,
            },
        );
    }

    fn live(&mut self, header: &[u8]) {
        let Some(h) = read::<MonitorHeader>(header) else {
            self.unusable("monitor: header size");
            return;
        };
        let c = h.common;
        if !self
            .lanes
            .iter()
            .any(|l| l.monitor.source() as u32 == c.source)
        {
            return;
        }
        self.counters.live_results += 1;
        let row = self
            .out
            .rows
            .entry((c.episode, c.source, c.step, c.attempt))
            .or_default();
        if row.live.is_some() {
            self.counters.duplicates += 1;
        }
        row.live = Some(h);
    }

    fn episode(&mut self, header: &[u8], sink: &mut dyn RowSink) -> Result<(), String> {
        let Some(h) = read::<EpisodeHeader>(header) else {
            self.unusable("episode: header size");
            return Ok(());
        };
        sink.episode(&h)?;
        if EpisodeEvent::try_from(h.event) != Ok(EpisodeEvent::End) {
            return Ok(());
        }
        self.labels.insert(
            h.common.episode,
            EpisodeLabel {
                outcome: Outcome::try_from(h.outcome).ok(),
                judged_by: Judge::try_from(h.judged_by).ok(),
                task_id: h.task_id,
            },
        );
        Ok(())
    }

    fn hold(&mut self, order: u64, frame: Held) {
        let slot = match self.free.pop() {
            Some(i) => {
                self.slots[i] = Some(frame);
                i
            }
            None => {
                self.slots.push(Some(frame));
                self.slots.len() - 1
            }
        };
        self.held.push(Reverse((order, self.seq, slot)));
        self.seq += 1;
    }

    /// Feeds every held frame published before `before` (and the oldest beyond the buffer's
    /// size) to the lanes, then hands over the rows of finished episodes.
    fn release(&mut self, before: u64, sink: &mut dyn RowSink) -> Result<(), String> {
        while let Some(&Reverse((order, _, slot))) = self.held.peek() {
            let overflow = self.held.len() > self.reorder_frames;
            if order >= before && !overflow {
                break;
            }
            self.held.pop();
            if overflow && order >= before {
                self.counters.reorder_overflow += 1;
            }
            let Some(f) = self.slots[slot].take() else {
                continue;
            };
            self.free.push(slot);
            self.feed(order, &f);
            if self.spare.len() < SPARE_PAYLOADS {
                self.spare.push(f.payload);
            }
        }
        self.hand_over(sink, false)
    }

    fn feed(&mut self, order: u64, f: &Held) {
        if order < self.released_ns {
            self.counters.out_of_order += 1;
        }
        self.released_ns = self.released_ns.max(order);
        if let Some(c) = common_of(&f.header) {
            self.newest_episode = self.newest_episode.max(c.episode);
        }
        self.clock.set(self.released_ns);
        for lane in &mut self.lanes {
            lane.monitor.poll(&mut self.out);
            if lane.reads(f.signal, f.source, f.layer) {
                lane.monitor
                    .raw_frame(f.signal, &f.header, &f.payload, &mut self.out);
                self.counters.fed += 1;
            }
        }
    }

    /// Rows of episodes two behind the newest (or all, at the end) go to `sink`.
    fn hand_over(&mut self, sink: &mut dyn RowSink, all: bool) -> Result<(), String> {
        let done_below = self.newest_episode.saturating_sub(1);
        while let Some(entry) = self.out.rows.first_entry() {
            let (episode, source, step, attempt) = *entry.key();
            if !all && episode >= done_below {
                break;
            }
            let row = entry.remove();
            self.emit((source, episode, step, attempt), row, sink)?;
        }
        Ok(())
    }

    fn emit(&mut self, key: RowKey, mut row: Row, sink: &mut dyn RowSink) -> Result<(), String> {
        row.episode = self.labels.get(&key.1).copied().unwrap_or_default();
        let Some(cmp) = self.timing.compare(key, &mut row) else {
            // A truth frame without results: nothing to say about a monitor.
            return Ok(());
        };
        if let (Some(r), Some(l)) = (&row.replayed, &row.live) {
            if r.thresholds_version != l.thresholds_version {
                self.counters.other_thresholds += 1;
            }
        }
        self.counters.rows += 1;
        *self
            .counters
            .comparisons
            .entry(cmp.as_str().to_string())
            .or_default() += 1;
        sink.row(key, &row)
    }

    /// The end of the run: every held frame is fed, every open attempt finished (as the live
    /// sidecar does at exit), every row handed over.
    pub fn finish(&mut self, sink: &mut dyn RowSink) -> Result<(), String> {
        self.release(u64::MAX, sink)?;
        for lane in &mut self.lanes {
            lane.monitor.flush(&mut self.out);
        }
        self.counters.replayed_results = self.out.replayed;
        self.counters.duplicates += self.out.duplicates;
        self.hand_over(sink, true)
    }
}
