//! The recording pipeline: a subscriber loop offers frames, a writing thread logs them.
//!
//! [`Recorder::offer`] copies a frame out of shared memory into a buffer from a free list and
//! `try_send`s it into a bounded crossbeam queue; when the queue is full the frame is dropped
//! and counted, so subscribing never waits for the disk. The writing thread validates each
//! frame (rejects go whole to `/vigil/rejects`), applies the [`TensorPolicy`], encodes with the
//! [`Codec`] into one reused buffer and writes through [`LogWriter`]; buffers go back to the
//! free list. It writes the recorder's counters and flushes every `flush_ns` and after every
//! trigger, and finishes the file when the queue closes. Time comes from an injected clock.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use crossbeam_channel::{bounded, Receiver, RecvTimeoutError, Sender, TrySendError};
use ipc_schemas::{Common, Limits, Signal, Source};
use prost::Message;

use super::codec::{frame_tensors, Codec, CodecError};
use super::records::{encode_image, encode_log, encode_pooled, encode_rejected, LogLevel};
use super::window::{FlightRecorder, StepKey};
use super::writer::{ChannelHandle, LogWriter, WriteError};
use super::{image_topic, meta, pb, pooled_topic, topic, ChannelKind, ChannelSpec};
use crate::clock::Clock;

/// Which tensors are logged (DESIGN §5). Headers of every frame are always logged.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TensorPolicy {
    /// Hidden, Q and K tensors never (their headers still are).
    None,
    /// Per-token-role hidden means every step.
    Pooled,
    /// Pooled, plus full tensors of K steps before and after each trigger.
    Window,
    /// Pooled, plus full tensors every step.
    All,
}

impl TensorPolicy {
    pub fn as_str(self) -> &'static str {
        match self {
            TensorPolicy::None => "none",
            TensorPolicy::Pooled => "pooled",
            TensorPolicy::Window => "window",
            TensorPolicy::All => "all",
        }
    }
}

/// How the pipeline runs.
#[derive(Clone, Debug)]
pub struct RecordOptions {
    pub tensors: TensorPolicy,
    /// K of the `window` policy.
    pub window: u64,
    /// Frames the queue holds.
    pub queue: usize,
    /// Counters are written and the file flushed this often, ns.
    pub flush_ns: u64,
    pub limits: Limits,
}

/// A recorded service.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ServiceDesc {
    pub name: String,
    pub signal: Signal,
    pub source: Option<Source>,
    pub layer: Option<u32>,
}

/// A frame copied out of shared memory.
#[derive(Debug, Default)]
pub struct FrameBuf {
    service: usize,
    recv_ns: u64,
    header: Vec<u8>,
    payload: Vec<u8>,
}

enum Job {
    Service(usize, ServiceDesc),
    Frame(FrameBuf),
}

/// Counters shared by both sides.
#[derive(Debug, Default)]
pub struct Counters {
    pub received: AtomicU64,
    pub dropped_queue: AtomicU64,
}

/// What a finished recording did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Summary {
    pub files: Vec<std::path::PathBuf>,
    pub received: u64,
    pub dropped_queue: u64,
    pub written: u64,
    pub rejected: u64,
    pub triggers: u64,
    pub window_frames: u64,
    pub window_discarded: u64,
    pub bytes_written: u64,
}

/// Why the writing thread stopped.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error(transparent)]
    Codec(#[from] CodecError),
    #[error("the writing thread panicked")]
    Panicked,
}

/// The subscriber side of the pipeline.
pub struct Recorder {
    tx: Option<Sender<Job>>,
    free: Receiver<FrameBuf>,
    counters: Arc<Counters>,
    thread: Option<JoinHandle<Result<Summary, RecordError>>>,
}

impl Recorder {
    /// Starts the writing thread on `writer`.
    pub fn spawn(
        writer: LogWriter,
        opts: RecordOptions,
        clock: Arc<dyn Clock>,
    ) -> Result<Recorder, RecordError> {
        let (tx, rx) = bounded(opts.queue.max(1));
        let (free_tx, free) = bounded(opts.queue.max(1) * 2 + 64);
        let counters = Arc::new(Counters::default());
        let mut state = State::new(writer, opts, clock, free_tx, Arc::clone(&counters))?;
        let thread = std::thread::Builder::new()
            .name("vigil-record-writer".into())
            .spawn(move || state.run(rx))
            .map_err(|e| WriteError::Create {
                path: "writer thread".into(),
                source: e,
            })?;
        Ok(Recorder {
            tx: Some(tx),
            free,
            counters,
            thread: Some(thread),
        })
    }

    /// Announces service `index` (before its first frame).
    pub fn register(&self, index: usize, desc: ServiceDesc) {
        if let Some(tx) = &self.tx {
            let _ = tx.send(Job::Service(index, desc));
        }
    }

    /// Copies a frame of service `index` and queues it; a full queue drops and counts it.
    pub fn offer(&self, index: usize, recv_ns: u64, header: &[u8], payload: &[u8]) {
        self.counters.received.fetch_add(1, Ordering::Relaxed);
        let Some(tx) = &self.tx else { return };
        let mut buf = self.free.try_recv().unwrap_or_default();
        buf.service = index;
        buf.recv_ns = recv_ns;
        buf.header.clear();
        buf.header.extend_from_slice(header);
        buf.payload.clear();
        buf.payload.extend_from_slice(payload);
        if let Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) =
            tx.try_send(Job::Frame(buf))
        {
            self.counters.dropped_queue.fetch_add(1, Ordering::Relaxed);
        }
    }

    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    /// Closes the queue, lets the thread write what is queued, and finishes the file.
    pub fn finish(mut self) -> Result<Summary, RecordError> {
        self.tx = None;
        match self.thread.take().map(JoinHandle::join) {
            Some(Ok(r)) => r,
            _ => Err(RecordError::Panicked),
        }
    }
}

struct Channels {
    desc: ServiceDesc,
    frame: ChannelHandle,
    pooled: Option<ChannelHandle>,
    images: [Option<ChannelHandle>; 4],
}

struct State {
    w: LogWriter,
    opts: RecordOptions,
    clock: Arc<dyn Clock>,
    codec: Codec,
    free: Sender<FrameBuf>,
    counters: Arc<Counters>,
    services: Vec<Option<Channels>>,
    window: FlightRecorder<FrameBuf>,
    stats: ChannelHandle,
    rejects: ChannelHandle,
    log: ChannelHandle,
    scratch: Vec<u8>,
    means: Vec<f32>,
    /// Reused list of frames leaving the flight recorder.
    aged: Vec<FrameBuf>,
    models: Vec<(Option<Source>, u64)>,
    decision_seen: bool,
    last_ns: u64,
    written: u64,
    rejected: u64,
    triggers: u64,
    window_frames: u64,
    window_discarded: u64,
}

fn common(header: &[u8]) -> Common {
    header
        .get(..core::mem::size_of::<Common>())
        .and_then(|b| bytemuck::try_pod_read_unaligned(b).ok())
        .unwrap_or_default()
}

impl State {
    fn new(
        mut w: LogWriter,
        opts: RecordOptions,
        clock: Arc<dyn Clock>,
        free: Sender<FrameBuf>,
        counters: Arc<Counters>,
    ) -> Result<State, RecordError> {
        let spec = |t: &str, k| ChannelSpec::new(t.to_string(), k, None, "");
        let stats = w.channel(spec(super::STATS_TOPIC, ChannelKind::Stats), false);
        let rejects = w.channel(spec(super::REJECTS_TOPIC, ChannelKind::Rejects), false);
        let log = w.channel(spec(super::LOG_TOPIC, ChannelKind::Log), false);
        let held = (opts.window as usize + super::window::SLACK as usize + 1) * 16;
        Ok(State {
            window: FlightRecorder::new(opts.window, held),
            w,
            opts,
            clock,
            codec: Codec::new()?,
            free,
            counters,
            services: Vec::new(),
            stats,
            rejects,
            log,
            scratch: Vec::with_capacity(1 << 20),
            means: Vec::new(),
            aged: Vec::with_capacity(64),
            models: Vec::new(),
            decision_seen: false,
            last_ns: 0,
            written: 0,
            rejected: 0,
            triggers: 0,
            window_frames: 0,
            window_discarded: 0,
        })
    }

    fn run(&mut self, rx: Receiver<Job>) -> Result<Summary, RecordError> {
        let every = self.opts.flush_ns.max(1_000_000);
        let mut next = self.clock.now_ns() + every;
        self.log_line(LogLevel::Info, "recording started")?;
        loop {
            let wait = Duration::from_nanos(next.saturating_sub(self.clock.now_ns()));
            match rx.recv_timeout(wait) {
                Ok(Job::Service(i, desc)) => self.register(i, desc),
                Ok(Job::Frame(buf)) => self.frame(buf)?,
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
            if self.clock.now_ns() >= next {
                self.write_stats(rx.len())?;
                self.w.flush()?;
                next = self.clock.now_ns() + every;
            }
        }
        let mut aged = std::mem::take(&mut self.aged);
        self.window.clear(&mut |b| aged.push(b));
        self.window_discarded += aged.len() as u64;
        self.unwritten(&mut aged)?;
        self.log_line(LogLevel::Info, "recording finished")?;
        self.write_stats(0)?;
        let files = self.w.finish()?;
        Ok(Summary {
            files,
            received: self.counters.received.load(Ordering::Relaxed),
            dropped_queue: self.counters.dropped_queue.load(Ordering::Relaxed),
            written: self.written,
            rejected: self.rejected,
            triggers: self.triggers,
            window_frames: self.window_frames,
            window_discarded: self.window_discarded,
            bytes_written: self.w.bytes_written(),
        })
    }

    fn register(&mut self, i: usize, desc: ServiceDesc) {
        let t = topic(desc.signal, desc.source, desc.layer);
        let latched = matches!(desc.signal, Signal::Context | Signal::Episode);
        let frame = self.w.channel(
            ChannelSpec::new(
                t,
                ChannelKind::Frame(desc.signal),
                Some(desc.signal),
                &desc.name,
            ),
            latched,
        );
        let pooled = (desc.signal == Signal::Hidden && self.opts.tensors != TensorPolicy::None)
            .then(|| {
                let spec = ChannelSpec::new(
                    pooled_topic(desc.source, desc.layer),
                    ChannelKind::Pooled,
                    Some(Signal::Hidden),
                    &desc.name,
                );
                self.w.channel(spec, false)
            });
        if self.services.len() <= i {
            self.services.resize_with(i + 1, || None);
        }
        self.services[i] = Some(Channels {
            desc,
            frame,
            pooled,
            images: [None; 4],
        });
    }

    fn recycle(&self, buf: FrameBuf) {
        let _ = self.free.try_send(buf);
    }

    fn put(&mut self, h: ChannelHandle, log_ns: u64, publish_ns: u64) -> Result<(), RecordError> {
        self.last_ns = self.last_ns.max(log_ns);
        self.w.write(h, log_ns, publish_ns, &self.scratch)?;
        self.written += 1;
        Ok(())
    }

    /// Log time of the recorder's own records: now, unless frames received earlier are still
    /// queued, so that a file read in file order stays in log-time order.
    fn own_time(&self, queued: usize) -> u64 {
        if queued == 0 {
            self.clock.now_ns().max(self.last_ns)
        } else {
            self.last_ns
        }
    }

    fn log_line(&mut self, level: LogLevel, message: &str) -> Result<(), RecordError> {
        let now = self.own_time(0);
        self.scratch.clear();
        encode_log(now, level, "vigil-record", message, &mut self.scratch);
        self.put(self.log, now, now)
    }

    fn write_stats(&mut self, queue_depth: usize) -> Result<(), RecordError> {
        let now = self.own_time(queue_depth);
        let s = pb::RecorderStats {
            t_ns: self.clock.now_ns(),
            received: self.counters.received.load(Ordering::Relaxed),
            written: self.written,
            dropped_queue: self.counters.dropped_queue.load(Ordering::Relaxed),
            rejected: self.rejected,
            bytes_written: self.w.bytes_written(),
            window_frames: self.window_frames,
            triggers: self.triggers,
            queue_depth: queue_depth as u64,
            files: self.w.paths().len() as u64,
            window_discarded: self.window_discarded,
        };
        self.scratch.clear();
        s.encode(&mut self.scratch)
            .map_err(|e| CodecError::Malformed {
                message: "RecorderStats",
                why: e.to_string(),
            })?;
        self.put(self.stats, now, now)
    }

    /// Writes the frame message of `buf`, with or without its tensors.
    fn write_frame(&mut self, buf: &FrameBuf, with_tensors: bool) -> Result<(), RecordError> {
        let Some(ch) = self.services.get(buf.service).and_then(Option::as_ref) else {
            return Ok(());
        };
        let (signal, frame) = (ch.desc.signal, ch.frame);
        let tensors = if with_tensors {
            frame_tensors(
                signal,
                &buf.header,
                &buf.payload,
                &self.opts.limits,
                ch.desc.source,
            )
            .unwrap_or_default()
        } else {
            Default::default()
        };
        self.scratch.clear();
        self.codec
            .encode_frame(signal, &buf.header, &tensors, &mut self.scratch);
        self.put(frame, buf.recv_ns, common(&buf.header).t_publish_ns)
    }

    fn frame(&mut self, buf: FrameBuf) -> Result<(), RecordError> {
        let Some(ch) = self.services.get(buf.service).and_then(Option::as_ref) else {
            self.recycle(buf);
            return Ok(());
        };
        let (signal, source) = (ch.desc.signal, ch.desc.source);
        let verdict = frame_tensors(signal, &buf.header, &buf.payload, &self.opts.limits, source);
        if let Err(e) = verdict {
            let name = ch.desc.name.clone();
            self.reject(&buf, &name, e.kind(), &e.to_string())?;
            self.recycle(buf);
            return Ok(());
        }
        let c = common(&buf.header);
        if c.model_id != 0 && !self.models.contains(&(source, c.model_id)) {
            self.models.push((source, c.model_id));
            let mut m = BTreeMap::new();
            m.insert(
                "source".into(),
                source.map_or("shared", Source::as_str).into(),
            );
            m.insert("model_id".into(), format!("{:#018x}", c.model_id));
            m.insert("first_service".into(), ch.desc.name.clone());
            self.w.metadata(meta::MODEL, m)?;
        }
        let key = StepKey {
            episode: c.episode,
            step: c.step,
        };
        match signal {
            Signal::Hidden | Signal::KVis | Signal::QAct => {
                // Each frame is written once: with its tensors when the policy keeps them, else
                // as its header (a hidden frame's header travels in its pooled record).
                if signal == Signal::Hidden {
                    self.pooled(&buf)?;
                }
                match self.opts.tensors {
                    TensorPolicy::All => self.write_frame(&buf, true)?,
                    TensorPolicy::Window => {
                        let mut aged = std::mem::take(&mut self.aged);
                        let now = self.window.offer(key, buf, &mut |b| aged.push(b));
                        self.window_discarded += aged.len() as u64;
                        let r = self.unwritten(&mut aged);
                        self.aged = aged;
                        r?;
                        if let Some(b) = now {
                            self.window_frames += 1;
                            self.write_frame(&b, true)?;
                            self.recycle(b);
                        }
                        return Ok(());
                    }
                    TensorPolicy::Pooled if signal == Signal::Hidden => {}
                    TensorPolicy::None | TensorPolicy::Pooled => self.write_frame(&buf, false)?,
                }
            }
            Signal::AttentionMap => {
                self.write_frame(&buf, true)?;
                self.images(&buf)?;
            }
            Signal::Decision | Signal::Monitor => {
                self.write_frame(&buf, true)?;
                if signal == Signal::Decision {
                    self.decision_seen = true;
                }
                if self.triggered(signal, &buf.header) {
                    self.trigger(key)?;
                }
            }
            _ => self.write_frame(&buf, true)?,
        }
        self.recycle(buf);
        Ok(())
    }

    fn triggered(&self, signal: Signal, header: &[u8]) -> bool {
        match signal {
            Signal::Decision => {
                bytemuck::try_pod_read_unaligned::<ipc_schemas::DecisionHeader>(header)
                    .is_ok_and(|h| h.triggered != 0)
            }
            // Before a router exists, a monitor trigger serves.
            Signal::Monitor if !self.decision_seen => {
                bytemuck::try_pod_read_unaligned::<ipc_schemas::MonitorHeader>(header)
                    .is_ok_and(|h| h.triggers != 0)
            }
            _ => false,
        }
    }

    fn trigger(&mut self, key: StepKey) -> Result<(), RecordError> {
        self.triggers += 1;
        if self.opts.tensors == TensorPolicy::Window {
            let mut released = std::mem::take(&mut self.aged);
            self.window.trigger(key, &mut |b| released.push(b));
            let mut r = Ok(());
            for b in released.drain(..) {
                self.window_frames += 1;
                if r.is_ok() {
                    r = self.write_frame(&b, true);
                }
                self.recycle(b);
            }
            self.aged = released;
            r?;
        }
        self.w.flush()?;
        Ok(())
    }

    /// Writes frames that left the flight recorder's ring outside any window: as headers
    /// (hidden frames not at all — their pooled record has the header), then recycles them.
    fn unwritten(&mut self, aged: &mut Vec<FrameBuf>) -> Result<(), RecordError> {
        let mut r = Ok(());
        for b in aged.drain(..) {
            let hidden = self
                .services
                .get(b.service)
                .and_then(Option::as_ref)
                .is_some_and(|c| c.desc.signal == Signal::Hidden);
            if r.is_ok() && !hidden {
                r = self.write_frame(&b, false);
            }
            self.recycle(b);
        }
        r
    }

    fn pooled(&mut self, buf: &FrameBuf) -> Result<(), RecordError> {
        let Some(ch) = self.services.get(buf.service).and_then(Option::as_ref) else {
            return Ok(());
        };
        let Some(pooled) = ch.pooled else {
            return Ok(());
        };
        let h: ipc_schemas::HiddenHeader = match bytemuck::try_pod_read_unaligned(&buf.header) {
            Ok(h) => h,
            Err(_) => return Ok(()),
        };
        self.scratch.clear();
        let r = encode_pooled(
            &self.codec,
            &h,
            &buf.header,
            &buf.payload,
            &mut self.means,
            &mut self.scratch,
        );
        match r {
            Ok(()) => self.put(pooled, buf.recv_ns, h.common.t_publish_ns),
            Err(e) => {
                let name = ch.desc.name.clone();
                self.reject(buf, &name, "pooling", &e.to_string())
            }
        }
    }

    fn images(&mut self, buf: &FrameBuf) -> Result<(), RecordError> {
        let Ok(h) =
            bytemuck::try_pod_read_unaligned::<ipc_schemas::AttentionMapHeader>(&buf.header)
        else {
            return Ok(());
        };
        for (slot, cam) in h
            .cameras
            .iter()
            .take((h.n_cameras as usize).min(4))
            .enumerate()
        {
            let Some(ch) = self.services.get_mut(buf.service).and_then(Option::as_mut) else {
                return Ok(());
            };
            let handle = match ch.images[slot] {
                Some(handle) => handle,
                None => {
                    let spec = ChannelSpec::new(
                        image_topic(ch.desc.source, cam.camera_index),
                        ChannelKind::Image,
                        None,
                        &ch.desc.name,
                    );
                    let handle = self.w.channel(spec, false);
                    ch.images[slot] = Some(handle);
                    handle
                }
            };
            let (o, n) = (cam.offset as usize, cam.bytes as usize);
            let Some(grid) = buf.payload.get(o..o.saturating_add(n)) else {
                continue;
            };
            self.scratch.clear();
            encode_image(
                h.common.t_capture_ns,
                cam.camera_index,
                cam.rows,
                cam.cols,
                grid,
                &mut self.scratch,
            );
            self.put(handle, buf.recv_ns, h.common.t_publish_ns)?;
        }
        Ok(())
    }

    fn reject(
        &mut self,
        buf: &FrameBuf,
        service: &str,
        kind: &str,
        reason: &str,
    ) -> Result<(), RecordError> {
        self.rejected += 1;
        self.scratch.clear();
        encode_rejected(
            service,
            kind,
            reason,
            &buf.header,
            &buf.payload,
            &mut self.scratch,
        );
        self.put(self.rejects, buf.recv_ns, common(&buf.header).t_publish_ns)?;
        if self.rejected <= 20 || self.rejected.is_power_of_two() {
            let line = format!(
                "rejected a frame of {service} ({} so far): {reason}",
                self.rejected
            );
            crate::log!(crate::logging::Level::Warn, "vigil-record", "{line}");
            self.log_line(LogLevel::Warning, &line)?;
        }
        Ok(())
    }
}
