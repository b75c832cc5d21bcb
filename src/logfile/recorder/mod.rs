//! The recording pipeline: a subscriber loop offers frames, a writing thread logs them.
//!
//! [`Recorder::offer`] copies a frame out of shared memory into a buffer from a bounded pool and
//! `try_send`s it into a bounded crossbeam queue (a frame whose tensors the policy drops is
//! validated in place and only its header copied, unless it fails); when the queue is full the frame is dropped
//! and counted, so subscribing never waits for the disk. The writing thread (`state`) validates
//! each frame (rejects go whole to `/vigil/rejects`), applies the [`TensorPolicy`] — with the
//! flight recorder of the `window` policy — and derives per-role means, images and latency
//! percentiles (`derived`); `output` encodes with the [`Codec`] into one reused buffer, writes
//! through [`LogWriter`] and survives a full disk; `losses` counts every frame that did not
//! make it and says so in the file. It writes the counters and flushes every `flush_ns` and
//! after every trigger, and finishes the file when the queue closes. Time comes from an
//! injected clock.
//!
//! Memory: payload bytes in the queue ≤ `queue_bytes`, in the flight recorder's ring ≤
//! `window_bytes`, and in the pool of reusable buffers ≤ `queue_bytes`, so the recorder holds
//! at most about 2 × `queue_bytes` + `window_bytes` of frame data.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use crossbeam_channel::{bounded, Receiver, RecvTimeoutError, Sender, TrySendError};
use ipc_schemas::{Common, Limits, Signal, Source};
use prost::Message;

use super::codec::{frame_tensors, Codec, CodecError};
use super::encoders::{encode_image, encode_log, encode_pooled, encode_rejected, LogLevel};
use super::flight_recorder::{FlightRecorder, StepKey};
use super::writer::{ChannelHandle, LogWriter, WriteError};
use super::{image_topic, meta, pb, pooled_topic, topic, ChannelKind, ChannelSpec};
use crate::clock::Clock;

/// Which tensors are logged (docs/LOGS.md). Headers of every frame are always logged.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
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

impl crate::Named for TensorPolicy {
    const ALL: &'static [TensorPolicy] = &[
        TensorPolicy::None,
        TensorPolicy::Pooled,
        TensorPolicy::Window,
        TensorPolicy::All,
    ];
    fn name(self) -> &'static str {
        self.as_str()
    }
}

/// How the pipeline runs.
#[derive(Clone, Debug)]
pub struct RecordOptions {
    pub tensors: TensorPolicy,
    /// K of the `window` policy.
    pub window: u64,
    /// Most full-tensor frames the flight recorder's ring holds (`window` policy); beyond it
    /// the oldest are evicted (written as headers) and counted.
    pub window_frames: usize,
    /// Most payload bytes the flight recorder's ring holds.
    pub window_bytes: u64,
    /// Frames the queue holds.
    pub queue: usize,
    /// Payload bytes the queue holds; a frame that would exceed it is dropped and counted.
    /// Also the most payload capacity the pool of reusable buffers keeps.
    pub queue_bytes: u64,
    /// Counters are written and the file flushed this often, ns.
    pub flush_ns: u64,
    pub limits: Limits,
    /// Time is the frames' own log time, not the clock (offline generation): flushes and the
    /// recorder's records follow the frames, and the counters count what the writing thread
    /// handled, so the same frames offered in the same order give the same file, byte for
    /// byte. Use with [`Recorder::offer_wait`].
    pub frame_clock: bool,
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
    /// Validated by the subscriber loop, which left out the payload: the policy writes only
    /// the header of this signal, and a frame that passed validation has no use for its bytes.
    checked: bool,
}

impl FrameBuf {
    /// Heap bytes the buffer holds (what it costs while pooled).
    fn capacity(&self) -> u64 {
        (self.header.capacity() + self.payload.capacity()) as u64
    }
}

enum Job {
    Frame(FrameBuf),
}

/// The recorder's counters, shared by the subscriber loop and the writing thread.
#[derive(Debug, Default)]
pub struct RecorderCounts {
    pub received: AtomicU64,
    pub dropped_queue: AtomicU64,
    /// Payload bytes queued and not yet handled by the writing thread.
    pub queued_bytes: AtomicU64,
    /// Receive calls of the subscriber loop that failed (reported by the caller).
    pub receive_errors: AtomicU64,
    /// Messages in the file as of the last flush (what a crash cannot take back).
    pub flushed: AtomicU64,
    pub rejected: AtomicU64,
    pub steps_missed: AtomicU64,
    pub triggers: AtomicU64,
    pub write_errors: AtomicU64,
}

/// Buffers that go back and forth between the subscriber loop and the writing thread, so
/// frames are copied without allocating once the pool is warm. The capacity it keeps is
/// bounded: a buffer that would take it over the bound is freed instead of pooled.
struct Pool {
    free_tx: Sender<FrameBuf>,
    free_rx: Receiver<FrameBuf>,
    kept: AtomicU64,
    max_kept: u64,
}

impl Pool {
    fn new(buffers: usize, max_kept: u64) -> Pool {
        let (free_tx, free_rx) = bounded(buffers);
        Pool {
            free_tx,
            free_rx,
            kept: AtomicU64::new(0),
            max_kept,
        }
    }

    fn take(&self) -> FrameBuf {
        match self.free_rx.try_recv() {
            Ok(buf) => {
                self.kept.fetch_sub(buf.capacity(), Ordering::Relaxed);
                buf
            }
            Err(_) => FrameBuf::default(),
        }
    }

    fn give(&self, buf: FrameBuf) {
        let cap = buf.capacity();
        if self.kept.load(Ordering::Relaxed).saturating_add(cap) > self.max_kept {
            return;
        }
        self.kept.fetch_add(cap, Ordering::Relaxed);
        if self.free_tx.try_send(buf).is_err() {
            self.kept.fetch_sub(cap, Ordering::Relaxed);
        }
    }
}

/// What a finished recording did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Summary {
    pub files: Vec<std::path::PathBuf>,
    pub received: u64,
    pub dropped_queue: u64,
    pub written: u64,
    pub rejected: u64,
    pub triggers: u64,
    pub window_frames: u64,
    pub window_discarded: u64,
    /// Frames the flight recorder's ring evicted to stay within its bounds.
    pub window_evicted: u64,
    /// Steps missing from VLA services' step sequences (see `RecorderStats.steps_missed`),
    /// including those of [`Summary::steps_missed_start`].
    pub steps_missed: u64,
    /// Steps missing before the first frame of an episode a VLA service recorded.
    pub steps_missed_start: u64,
    /// Frames of a service the writing thread had no registration for.
    pub unregistered: u64,
    /// Receive calls of the subscriber loop that failed.
    pub receive_errors: u64,
    /// Frames that could not be encoded (counted and logged, never written empty).
    pub encode_errors: u64,
    /// Writes that failed (full disk, I/O errors); the recorder kept running.
    pub write_errors: u64,
    /// Frames dropped while no file could be written.
    pub lost_to_errors: u64,
    pub bytes_written: u64,
}

/// Why the writing thread stopped.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error(transparent)]
    Codec(#[from] CodecError),
    #[error("cannot start the writing thread")]
    Thread(#[source] std::io::Error),
    #[error("the writing thread panicked")]
    Panicked,
    #[error("the writing thread has stopped")]
    Stopped,
}

/// A registered service's signal and source.
type Kind = (Signal, Option<Source>);

/// What the subscriber loop checks itself: frames whose payload the policy drops are validated
/// where they are, in shared memory, and only their header is copied; one that fails goes to
/// the writer whole, to be logged as a reject.
struct Screen {
    tensors: TensorPolicy,
    limits: Limits,
    /// Each registered service's signal and source, by index.
    kinds: std::sync::Mutex<Vec<Option<Kind>>>,
}

impl Screen {
    /// The service's signal and source when the policy keeps only its frames' headers.
    fn header_only(&self, index: usize) -> Option<Kind> {
        if !matches!(self.tensors, TensorPolicy::None | TensorPolicy::Pooled) {
            return None;
        }
        let kinds = self.kinds.lock().ok()?;
        let (signal, source) = (*kinds.get(index)?)?;
        matches!(signal, Signal::KVis | Signal::QAct).then_some((signal, source))
    }

    /// Copies a frame into `buf`, leaving out a payload that validates and is not kept.
    fn fill(&self, buf: &mut FrameBuf, index: usize, header: &[u8], payload: &[u8]) -> u64 {
        buf.header.clear();
        buf.header.extend_from_slice(header);
        buf.payload.clear();
        buf.checked = self.header_only(index).is_some_and(|(signal, source)| {
            frame_tensors(signal, header, payload, &self.limits, source).is_ok()
        });
        if !buf.checked {
            buf.payload.extend_from_slice(payload);
        }
        buf.payload.len() as u64
    }
}

/// The subscriber side of the pipeline.
pub struct Recorder {
    screen: Screen,
    tx: Option<Sender<Job>>,
    queue_bytes: u64,
    services: Sender<(usize, ServiceDesc)>,
    pool: Arc<Pool>,
    counters: Arc<RecorderCounts>,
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
        let queue_bytes = opts.queue_bytes;
        // Registrations are rare and must never wait for the disk: their own unbounded channel,
        // drained by the writer before every frame (so a service is known before its frames).
        let (services, service_rx) = crossbeam_channel::unbounded();
        let pool = Arc::new(Pool::new(
            opts.queue.max(1).saturating_mul(2).saturating_add(64),
            queue_bytes,
        ));
        let counters = Arc::new(RecorderCounts::default());
        let screen = Screen {
            tensors: opts.tensors,
            limits: opts.limits,
            kinds: Default::default(),
        };
        let mut state = State::new(
            writer,
            opts,
            clock,
            Arc::clone(&pool),
            Arc::clone(&counters),
        )?;
        let thread = std::thread::Builder::new()
            .name("vigil-record-writer".into())
            .spawn(move || state.run(rx, service_rx))
            .map_err(RecordError::Thread)?;
        Ok(Recorder {
            screen,
            tx: Some(tx),
            queue_bytes,
            services,
            pool,
            counters,
            thread: Some(thread),
        })
    }

    /// Announces service `index` (before its first frame).
    pub fn register(&self, index: usize, desc: ServiceDesc) {
        if let Ok(mut kinds) = self.screen.kinds.lock() {
            if kinds.len() <= index {
                kinds.resize(index + 1, None);
            }
            kinds[index] = Some((desc.signal, desc.source));
        }
        let _ = self.services.send((index, desc));
    }

    /// Copies a frame of service `index` and queues it; a full queue drops and counts it.
    pub fn offer(&self, index: usize, recv_ns: u64, header: &[u8], payload: &[u8]) {
        let c = &self.counters;
        c.received.fetch_add(1, Ordering::Relaxed);
        let Some(tx) = &self.tx else { return };
        // What the queue would hold: the header alone for a frame the screen can pass.
        let room = if self.screen.header_only(index).is_some() {
            0
        } else {
            payload.len() as u64
        };
        if c.queued_bytes.load(Ordering::Relaxed).saturating_add(room) > self.queue_bytes {
            c.dropped_queue.fetch_add(1, Ordering::Relaxed);
            return;
        }
        let mut buf = self.pool.take();
        buf.service = index;
        buf.recv_ns = recv_ns;
        let len = self.screen.fill(&mut buf, index, header, payload);
        c.queued_bytes.fetch_add(len, Ordering::Relaxed);
        if let Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) =
            tx.try_send(Job::Frame(buf))
        {
            c.queued_bytes.fetch_sub(len, Ordering::Relaxed);
            c.dropped_queue.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// [`Recorder::offer`] for a producer that can wait (offline generation): a full queue
    /// blocks until the writing thread takes a frame, so nothing is dropped. Fails only when
    /// the writing thread has stopped.
    pub fn offer_wait(
        &self,
        index: usize,
        recv_ns: u64,
        header: &[u8],
        payload: &[u8],
    ) -> Result<(), RecordError> {
        self.counters.received.fetch_add(1, Ordering::Relaxed);
        let tx = self.tx.as_ref().ok_or(RecordError::Stopped)?;
        let mut buf = self.pool.take();
        buf.service = index;
        buf.recv_ns = recv_ns;
        let len = self.screen.fill(&mut buf, index, header, payload);
        self.counters.queued_bytes.fetch_add(len, Ordering::Relaxed);
        tx.send(Job::Frame(buf)).map_err(|_| {
            self.counters.queued_bytes.fetch_sub(len, Ordering::Relaxed);
            RecordError::Stopped
        })
    }

    /// Reports receive errors of the subscriber loop (they are logged in the file).
    pub fn set_receive_errors(&self, n: u64) {
        self.counters.receive_errors.store(n, Ordering::Relaxed);
    }

    pub fn counters(&self) -> &RecorderCounts {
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

mod derived;
mod losses;
mod output;
mod state;

use state::State;
