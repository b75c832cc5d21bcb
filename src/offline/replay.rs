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

/// The attempt a row is about: source code, episode, step, attempt.
pub type RowKey = (u32, u64, u64, u32);

/// What a replayed result is, beside the live one.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Comparison {
    /// Bit for bit the live result (publish time and compute times aside).
    Equal,
    /// Differs, and neither side ran out of time: a verdict that is not a function of its
    /// frames, or other models or thresholds.
    Differ,
    /// Differs, and one side was judged at its deadline: without some input, or scoring its
    /// SAFE features before the router's decision for the step before had arrived
    /// (`features_fallback`): timing, not frames.
    Timing,
    /// Differs only in what the SAFE history and the lift window carry from step to step (the
    /// SAFE score, its latched alarm, the triggers and reasons those set), later in an
    /// episode of the source where a `timing` row came first: that row's timing, carried on
    /// (one side's history advanced on other features there).
    AfterTiming,
    /// The log holds a live result and the replay made none (its frames are not in the log).
    LiveOnly,
    /// The replay made a result and the log holds no live one (no sidecar ran, or its result
    /// was lost).
    ReplayOnly,
}

impl Comparison {
    /// The name summaries and CSV rows use.
    pub fn as_str(self) -> &'static str {
        match self {
            Comparison::Equal => "equal",
            Comparison::Differ => "differ",
            Comparison::Timing => "timing",
            Comparison::AfterTiming => "after_timing",
            Comparison::LiveOnly => "live_only",
            Comparison::ReplayOnly => "replay_only",
        }
    }
}

/// An episode's labels, from its `episode` end frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EpisodeLabel {
    pub outcome: Option<Outcome>,
    pub judged_by: Option<Judge>,
    pub task_id: u32,
}

/// One attempt: the replayed result, the live one, its labels.
#[derive(Clone, Copy, Debug, Default)]
pub struct Row {
    pub replayed: Option<MonitorHeader>,
    pub live: Option<MonitorHeader>,
    /// The simulator's ground truth for the attempt, when the log has it.
    pub truth: Option<TruthHeader>,
    pub episode: EpisodeLabel,
    /// A `timing` row of the same source came earlier in the episode.
    pub after_timing: bool,
}

/// The (episode, source) of the last `timing` row compared: rows are handed over in episode,
/// source, step order, so the later rows of that pair carry its timing in their history.
#[derive(Clone, Copy, Debug, Default)]
struct TimingCarry(Option<(u64, u32)>);

impl TimingCarry {
    /// `row`'s comparison (of the attempt `key`), `after_timing` set from the rows before it.
    fn compare(&mut self, key: RowKey, row: &mut Row) -> Option<Comparison> {
        let (source, episode, ..) = key;
        row.after_timing = self.0 == Some((episode, source));
        let cmp = row.comparison()?;
        if cmp == Comparison::Timing {
            self.0 = Some((episode, source));
        }
        Some(cmp)
    }
}

/// What differs between two runs of the same frames: when they ran.
pub fn masked(m: &MonitorHeader) -> MonitorHeader {
    let mut m = *m;
    m.common.t_publish_ns = 0;
    m.compute_ns = [0; 4];
    m
}

/// [`masked`] without what the history carries from step to step: the SAFE score and alarm
/// and the lift window's median (seen only through the triggers and reasons it sets).
fn without_history(m: &MonitorHeader) -> MonitorHeader {
    let mut m = masked(m);
    m.safe_score = 0.0;
    m.safe_alarm = 0;
    m.triggers &= !(Trigger::SAFE | Trigger::ATTENTION);
    m.reasons &= !(Reason::SAFE_ALARM | Reason::ATTENTION_LOW);
    m
}

impl Row {
    /// The row's comparison; None when it has neither result.
    pub fn comparison(&self) -> Option<Comparison> {
        Some(match (&self.replayed, &self.live) {
            (Some(r), Some(l)) => {
                if bytemuck::bytes_of(&masked(r)) == bytemuck::bytes_of(&masked(l)) {
                    Comparison::Equal
                } else if (r.reasons | l.reasons)
                    & (Reason::DEADLINE_MISSED | Reason::MISSING_INPUT | Reason::FEATURES_FALLBACK)
                    != 0
                {
                    Comparison::Timing
                } else if self.after_timing
                    && bytemuck::bytes_of(&without_history(r))
                        == bytemuck::bytes_of(&without_history(l))
                {
                    Comparison::AfterTiming
                } else {
                    Comparison::Differ
                }
            }
            (None, Some(_)) => Comparison::LiveOnly,
            (Some(_), None) => Comparison::ReplayOnly,
            (None, None) => return None,
        })
    }
}

/// Where finished rows go.
pub trait RowSink {
    fn row(&mut self, key: RowKey, row: &Row) -> Result<(), String>;
    /// An `episode` frame of the log, as it comes (start and end).
    fn episode(&mut self, _h: &EpisodeHeader) -> Result<(), String> {
        Ok(())
    }
}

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

#[cfg(test)]
mod tests {
    use super::*;

    fn result(safe_score: f32, reasons: u32) -> MonitorHeader {
        MonitorHeader {
            safe_score,
            reasons,
            ..bytemuck::Zeroable::zeroed()
        }
    }

    #[test]
    fn a_row_compares_by_its_bits_and_names_the_comparison() {
        let row = |r: Option<MonitorHeader>, l: Option<MonitorHeader>| Row {
            replayed: r,
            live: l,
            ..Row::default()
        };
        let mut late = result(0.5, 0);
        late.common.t_publish_ns = 99;
        late.compute_ns = [1, 2, 3, 4];
        let cases = [
            (row(Some(result(0.5, 0)), Some(late)), Some("equal")),
            (
                row(Some(result(0.5, 0)), Some(result(0.6, 0))),
                Some("differ"),
            ),
            (
                row(
                    Some(result(0.5, 0)),
                    Some(result(0.6, Reason::FEATURES_FALLBACK)),
                ),
                Some("timing"),
            ),
            (
                row(
                    Some(result(0.5, Reason::DEADLINE_MISSED)),
                    Some(result(0.6, 0)),
                ),
                Some("timing"),
            ),
            (row(None, Some(result(0.5, 0))), Some("live_only")),
            (row(Some(result(0.5, 0)), None), Some("replay_only")),
            (row(None, None), None),
        ];
        for (r, want) in cases {
            assert_eq!(r.comparison().map(Comparison::as_str), want, "{r:?}");
        }
        // -0.0 and 0.0 are equal numbers and different results.
        let z = row(Some(result(0.0, 0)), Some(result(-0.0, 0)));
        assert_eq!(z.comparison(), Some(Comparison::Differ));
        // After a timing row of its episode, a row that differs only in what the history
        // carries is that timing; one that differs in anything else still differs.
        let after = |r: MonitorHeader, l: MonitorHeader| Row {
            after_timing: true,
            ..row(Some(r), Some(l))
        };
        let mut alarmed = result(0.9, Reason::SAFE_ALARM);
        (alarmed.safe_alarm, alarmed.triggers) = (1, Trigger::SAFE);
        let carried = after(result(0.5, 0), alarmed);
        assert_eq!(carried.comparison(), Some(Comparison::AfterTiming));
        assert_eq!(
            Row {
                after_timing: false,
                ..carried
            }
            .comparison(),
            Some(Comparison::Differ)
        );
        let mut moved = result(0.9, 0);
        moved.d_t = 1.0;
        let r = after(result(0.5, 0), moved);
        assert_eq!(r.comparison(), Some(Comparison::Differ));
        let r = after(result(0.5, 0), result(0.5, Reason::DISTANCE_HIGH));
        assert_eq!(r.comparison(), Some(Comparison::Differ));
    }

    /// Rows in hand-over order (episode, source, step): a timing row makes the later rows of
    /// its episode and source that differ only in the history `after_timing`, not those
    /// before it, of the other source or of the next episode.
    #[test]
    fn a_timing_row_carries_to_the_later_rows_of_its_episode_and_source_only() {
        let carried = || Row {
            replayed: Some(result(0.5, 0)),
            live: Some(result(0.6, 0)),
            ..Row::default()
        };
        let timing = Row {
            live: Some(result(0.6, Reason::FEATURES_FALLBACK)),
            ..carried()
        };
        // (source, episode, step, attempt), the row, what it must compare as.
        let rows = [
            ((0, 1, 0, 0), carried(), Comparison::Differ),
            ((0, 1, 1, 0), timing, Comparison::Timing),
            ((0, 1, 2, 0), carried(), Comparison::AfterTiming),
            ((0, 1, 3, 1), carried(), Comparison::AfterTiming),
            ((1, 1, 4, 0), carried(), Comparison::Differ),
            ((0, 2, 0, 0), carried(), Comparison::Differ),
            ((0, 2, 1, 0), timing, Comparison::Timing),
            ((0, 2, 2, 0), carried(), Comparison::AfterTiming),
        ];
        let mut t = TimingCarry::default();
        for (key, mut row, want) in rows {
            assert_eq!(t.compare(key, &mut row), Some(want), "{key:?}");
        }
        let mut empty = Row::default();
        assert_eq!(t.compare((0, 2, 3, 0), &mut empty), None);
    }
}
