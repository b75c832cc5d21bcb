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
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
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
    /// Payload bytes the queue holds; a frame that would exceed it is dropped and counted.
    pub queue_bytes: u64,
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
    Frame(FrameBuf),
}

/// Counters shared by both sides.
#[derive(Debug, Default)]
pub struct Counters {
    pub received: AtomicU64,
    pub dropped_queue: AtomicU64,
    /// Payload bytes queued and not yet handled by the writing thread.
    pub queued_bytes: AtomicU64,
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
    /// Steps missing from VLA services' step sequences (see `RecorderStats.steps_missed`).
    pub steps_missed: u64,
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
    #[error("the writing thread panicked")]
    Panicked,
}

/// The subscriber side of the pipeline.
pub struct Recorder {
    tx: Option<Sender<Job>>,
    queue_bytes: u64,
    services: Sender<(usize, ServiceDesc)>,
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
        let queue_bytes = opts.queue_bytes;
        // Registrations are rare and must never wait for the disk: their own unbounded channel,
        // drained by the writer before every frame (so a service is known before its frames).
        let (services, service_rx) = crossbeam_channel::unbounded();
        let (free_tx, free) = bounded(opts.queue.max(1) * 2 + 64);
        let counters = Arc::new(Counters::default());
        let mut state = State::new(writer, opts, clock, free_tx, Arc::clone(&counters))?;
        let thread = std::thread::Builder::new()
            .name("vigil-record-writer".into())
            .spawn(move || state.run(rx, service_rx))
            .map_err(|e| WriteError::Create {
                path: "writer thread".into(),
                source: e,
            })?;
        Ok(Recorder {
            tx: Some(tx),
            queue_bytes,
            services,
            free,
            counters,
            thread: Some(thread),
        })
    }

    /// Announces service `index` (before its first frame).
    pub fn register(&self, index: usize, desc: ServiceDesc) {
        let _ = self.services.send((index, desc));
    }

    /// Copies a frame of service `index` and queues it; a full queue drops and counts it.
    pub fn offer(&self, index: usize, recv_ns: u64, header: &[u8], payload: &[u8]) {
        let c = &self.counters;
        c.received.fetch_add(1, Ordering::Relaxed);
        let Some(tx) = &self.tx else { return };
        let len = payload.len() as u64;
        if c.queued_bytes.load(Ordering::Relaxed) + len > self.queue_bytes {
            c.dropped_queue.fetch_add(1, Ordering::Relaxed);
            return;
        }
        let mut buf = self.free.try_recv().unwrap_or_default();
        buf.service = index;
        buf.recv_ns = recv_ns;
        buf.header.clear();
        buf.header.extend_from_slice(header);
        buf.payload.clear();
        buf.payload.extend_from_slice(payload);
        c.queued_bytes.fetch_add(len, Ordering::Relaxed);
        if let Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) =
            tx.try_send(Job::Frame(buf))
        {
            c.queued_bytes.fetch_sub(len, Ordering::Relaxed);
            c.dropped_queue.fetch_add(1, Ordering::Relaxed);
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

mod derived;
mod state;

use state::State;
