//! The writing thread of the recording pipeline: the registry of recorded services, per-frame
//! validation and dispatch by signal and tensor policy, the flight recorder and triggers, and
//! the timed flush with the recorder's counters. Writing is [`Output`]'s, counting losses is
//! [`Losses`]'.

use super::losses::{External, Losses, Sequence};
use super::output::Output;
use super::*;

/// The channels of one recorded service.
pub(super) struct Channels {
    pub(super) desc: ServiceDesc,
    /// Step sequence of a VLA service, for counting missed steps.
    pub(super) steps: Sequence,
    pub(super) frame: ChannelHandle,
    pub(super) pooled: Option<ChannelHandle>,
    pub(super) latency: Option<ChannelHandle>,
    pub(super) images: [Option<ChannelHandle>; 4],
}

/// The `window` policy's ring and what it wrote.
pub(super) struct Flight {
    pub(super) ring: FlightRecorder<FrameBuf>,
    /// Reused list of frames leaving the ring.
    pub(super) aged: Vec<FrameBuf>,
    /// Full-tensor frames written from windows.
    pub(super) frames: u64,
    /// Frames that left the ring outside any window (written as headers).
    pub(super) discarded: u64,
}

pub(super) struct State {
    pub(super) out: Output,
    pub(super) opts: RecordOptions,
    pub(super) pool: Arc<Pool>,
    pub(super) counters: Arc<RecorderCounts>,
    pub(super) services: Vec<Option<Channels>>,
    pub(super) flight: Flight,
    pub(super) losses: Losses,
    /// Scratch of the per-role means.
    pub(super) means: Vec<f32>,
    /// (source, model_id) pairs already announced in a `vigil.model` record.
    pub(super) models: Vec<(Option<Source>, u64)>,
    pub(super) decision_seen: bool,
    pub(super) triggers: u64,
    /// Frames taken off the queue.
    pub(super) handled: u64,
    /// When the file was last flushed, and when a trigger's deferred flush is due (the
    /// recorder's clock).
    pub(super) flushed_at: u64,
    pub(super) trigger_flush_at: Option<u64>,
}

pub(super) fn common(header: &[u8]) -> Common {
    header
        .get(..core::mem::size_of::<Common>())
        .and_then(|b| bytemuck::try_pod_read_unaligned(b).ok())
        .unwrap_or_default()
}

impl State {
    pub(super) fn new(
        w: LogWriter,
        opts: RecordOptions,
        clock: Arc<dyn Clock>,
        pool: Arc<Pool>,
        counters: Arc<RecorderCounts>,
    ) -> Result<State, RecordError> {
        let ring = FlightRecorder::new(opts.window, opts.window_frames, opts.window_bytes);
        Ok(State {
            out: Output::new(w, clock, opts.frame_clock)?,
            flight: Flight {
                ring,
                aged: Vec::with_capacity(64),
                frames: 0,
                discarded: 0,
            },
            opts,
            pool,
            counters,
            services: Vec::new(),
            losses: Losses::default(),
            means: Vec::new(),
            models: Vec::new(),
            decision_seen: false,
            triggers: 0,
            handled: 0,
            flushed_at: 0,
            trigger_flush_at: None,
        })
    }

    pub(super) fn run(
        &mut self,
        rx: Receiver<Job>,
        services: Receiver<(usize, ServiceDesc)>,
    ) -> Result<Summary, RecordError> {
        let every = self.opts.flush_ns.max(1_000_000);
        let mut next = self.out.now_ns().saturating_add(every);
        self.out.log_line(LogLevel::Info, "recording started")?;
        loop {
            let due = self.trigger_flush_at.map_or(next, |t| t.min(next));
            let wait = Duration::from_nanos(due.saturating_sub(self.out.now_ns()));
            let job = rx.recv_timeout(wait);
            while let Ok((i, desc)) = services.try_recv() {
                self.register(i, desc);
            }
            match job {
                Ok(Job::Frame(buf)) if self.out.broken() => {
                    self.dequeued(&buf);
                    self.out.lost_to_errors += 1;
                    self.pool.give(buf);
                }
                Ok(Job::Frame(buf)) => {
                    self.dequeued(&buf);
                    if let Err(e) = self.frame(buf) {
                        self.out.write_failed(&e);
                    }
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
            self.share_counters();
            if self
                .trigger_flush_at
                .is_some_and(|t| self.out.now_ns() >= t)
                && !self.out.broken()
            {
                if let Err(e) = self.flush() {
                    self.out.write_failed(&e);
                }
            }
            if self.out.now_ns() >= next {
                if self.out.broken() {
                    self.out.try_resume();
                } else if let Err(e) = self.flush_with_stats(self.queue_depth(&rx)) {
                    self.out.write_failed(&e);
                }
                next = self.out.now_ns().saturating_add(every);
            }
        }
        self.end()
    }

    /// After the queue closed: what the ring still holds is written as headers, a last line
    /// and the counters, then the file set is finished.
    fn end(&mut self) -> Result<Summary, RecordError> {
        if self.out.broken() {
            self.out.try_resume();
        }
        let mut aged = std::mem::take(&mut self.flight.aged);
        self.flight.ring.clear(&mut |b| aged.push(b));
        self.flight.discarded += aged.len() as u64;
        if !self.out.broken() {
            let end = self
                .unwritten(&mut aged)
                .and_then(|()| self.out.log_line(LogLevel::Info, "recording finished"))
                .and_then(|()| self.write_stats(0));
            if let Err(e) = end {
                self.out.write_failed(&e);
            }
        }
        let files = self.out.finish()?;
        Ok(Summary {
            files,
            bytes_written: self.out.w.bytes_written(),
            ..self.summary()
        })
    }

    /// The counters as they stand.
    pub(super) fn summary(&self) -> Summary {
        let l = &self.losses;
        Summary {
            files: Vec::new(),
            received: if self.opts.frame_clock {
                self.handled
            } else {
                self.counters.received.load(Ordering::Relaxed)
            },
            dropped_queue: self.counters.dropped_queue.load(Ordering::Relaxed),
            written: self.out.written,
            rejected: l.rejected,
            triggers: self.triggers,
            window_frames: self.flight.frames,
            window_discarded: self.flight.discarded,
            window_evicted: self.flight.ring.evicted(),
            steps_missed: l.steps_missed,
            steps_missed_start: l.steps_missed_start,
            unregistered: l.unregistered,
            receive_errors: self.counters.receive_errors.load(Ordering::Relaxed),
            encode_errors: l.encode_errors,
            write_errors: self.out.write_errors,
            lost_to_errors: self.out.lost_to_errors,
            bytes_written: self.out.w.bytes_written(),
        }
    }

    pub(super) fn register(&mut self, i: usize, desc: ServiceDesc) {
        let w = &mut self.out.w;
        let t = topic(desc.signal, desc.source, desc.layer);
        let latched = matches!(desc.signal, Signal::Context | Signal::Episode);
        let frame = w.channel(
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
                w.channel(spec, false)
            });
        let latency = (desc.signal == Signal::Stats).then(|| {
            let spec = ChannelSpec::new(
                format!("{}/latency", topic(desc.signal, desc.source, desc.layer)),
                ChannelKind::Latency,
                None,
                &desc.name,
            );
            w.channel(spec, false)
        });
        if self.services.len() <= i {
            self.services.resize_with(i + 1, || None);
        }
        self.services[i] = Some(Channels {
            desc,
            steps: Sequence::default(),
            frame,
            pooled,
            latency,
            images: [None; 4],
        });
    }

    /// Frames waiting in the queue, as the recorder's counters report it: 0 with a frame
    /// clock, where it depends only on how far the producer ran ahead.
    fn queue_depth(&self, rx: &Receiver<Job>) -> usize {
        if self.opts.frame_clock {
            0
        } else {
            rx.len()
        }
    }

    fn dequeued(&mut self, buf: &FrameBuf) {
        self.handled += 1;
        let len = buf.payload.len() as u64;
        self.counters.queued_bytes.fetch_sub(len, Ordering::Relaxed);
    }

    fn flush_with_stats(&mut self, queued: usize) -> Result<(), RecordError> {
        self.write_stats(queued)?;
        self.flush()
    }

    /// Flushes the file and says how many messages it now holds for sure.
    fn flush(&mut self) -> Result<(), RecordError> {
        self.flushed_at = self.out.now_ns();
        self.trigger_flush_at = None;
        self.out.w.flush()?;
        self.counters
            .flushed
            .store(self.out.written, Ordering::Relaxed);
        Ok(())
    }

    /// Shares the writing thread's counters with the subscriber side, which publishes them.
    fn share_counters(&self) {
        let c = &self.counters;
        c.rejected.store(self.losses.rejected, Ordering::Relaxed);
        c.steps_missed
            .store(self.losses.steps_missed, Ordering::Relaxed);
        c.triggers.store(self.triggers, Ordering::Relaxed);
        c.write_errors
            .store(self.out.write_errors, Ordering::Relaxed);
    }

    pub(super) fn write_stats(&mut self, queue_depth: usize) -> Result<(), RecordError> {
        let now = self.out.own_time(queue_depth);
        let sum = self.summary();
        let s = pb::RecorderStats {
            t_ns: self.out.now_ns(),
            received: sum.received,
            written: sum.written,
            dropped_queue: sum.dropped_queue,
            rejected: sum.rejected,
            bytes_written: sum.bytes_written,
            window_frames: sum.window_frames,
            triggers: sum.triggers,
            queue_depth: queue_depth as u64,
            files: self.out.w.paths().len() as u64,
            window_discarded: sum.window_discarded,
            steps_missed: sum.steps_missed,
            steps_missed_start: sum.steps_missed_start,
            window_evicted: sum.window_evicted,
            unregistered: sum.unregistered,
            receive_errors: sum.receive_errors,
            encode_errors: sum.encode_errors,
            write_errors: sum.write_errors,
            lost_to_errors: sum.lost_to_errors,
        };
        self.out.scratch.clear();
        s.encode(&mut self.out.scratch)
            .map_err(|e| CodecError::Malformed {
                message: "RecorderStats",
                why: e.to_string(),
            })?;
        self.out.put(self.out.stats, now, now)?;
        let ext = External {
            dropped_queue: sum.dropped_queue,
            receive_errors: sum.receive_errors,
            window_evicted: sum.window_evicted,
        };
        if let Some(line) = self.losses.report(ext) {
            self.out.warn(&line);
        }
        Ok(())
    }

    /// Writes the frame message of `buf`, with or without its tensors. A frame that cannot be
    /// encoded is counted and logged, never written as an empty message.
    pub(super) fn write_frame(
        &mut self,
        buf: &FrameBuf,
        with_tensors: bool,
    ) -> Result<(), RecordError> {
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
        self.out.scratch.clear();
        if let Err(e) =
            self.out
                .codec
                .encode_frame(signal, &buf.header, &tensors, &mut self.out.scratch)
        {
            self.losses.encode_errors += 1;
            let line = format!("cannot encode a frame of {}: {e}", ch.desc.name);
            self.out.warn(&line);
            return Ok(());
        }
        self.out
            .put(frame, buf.recv_ns, common(&buf.header).t_publish_ns)
    }

    pub(super) fn frame(&mut self, buf: FrameBuf) -> Result<(), RecordError> {
        let Some(ch) = self.services.get(buf.service).and_then(Option::as_ref) else {
            self.losses.unregistered += 1;
            if self.losses.unregistered.is_power_of_two() {
                let line = format!(
                    "a frame of service #{} arrived before its registration ({} so far)",
                    buf.service, self.losses.unregistered
                );
                self.out.warn(&line);
            }
            self.pool.give(buf);
            return Ok(());
        };
        let (signal, source) = (ch.desc.signal, ch.desc.source);
        // A frame the subscriber loop validated comes without its payload (`Screen`).
        let verdict = match buf.checked {
            true => Ok(()),
            false => frame_tensors(signal, &buf.header, &buf.payload, &self.opts.limits, source)
                .map(|_| ()),
        };
        if let Err(e) = verdict {
            let name = ch.desc.name.clone();
            // A rejected frame of a VLA service still arrived: its step is no hole, when its
            // identity can be read (its source is its service's).
            let c = common(&buf.header);
            let vla = steps_every_step(signal, source);
            let readable = buf.header.len() >= core::mem::size_of::<Common>()
                && source.is_some_and(|s| c.source == s as u32);
            if vla && readable {
                self.count_missed(buf.service, c.episode, c.step);
            }
            self.reject(&buf, &name, e.kind(), &e.to_string())?;
            self.pool.give(buf);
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
            self.out.w.metadata(meta::MODEL, m)?;
        }
        let key = StepKey {
            episode: c.episode,
            step: c.step,
        };
        if steps_every_step(signal, source) {
            self.count_missed(buf.service, c.episode, c.step);
        }
        match signal {
            Signal::Hidden | Signal::KVis | Signal::QAct => {
                // Each frame is written once: with its tensors when the policy keeps them, else
                // as its header (a hidden frame's header travels in its pooled record).
                if signal == Signal::Hidden {
                    self.pooled(&buf)?;
                }
                match self.opts.tensors {
                    TensorPolicy::All => self.write_frame(&buf, true)?,
                    TensorPolicy::Window => return self.hold(key, buf),
                    TensorPolicy::Pooled if signal == Signal::Hidden => {}
                    TensorPolicy::None | TensorPolicy::Pooled => self.write_frame(&buf, false)?,
                }
            }
            Signal::AttentionMap => {
                self.write_frame(&buf, true)?;
                self.images(&buf)?;
            }
            Signal::Stats => {
                self.write_frame(&buf, true)?;
                self.latencies(&buf)?;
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
        self.pool.give(buf);
        Ok(())
    }

    /// Offers a full-tensor frame to the flight recorder: written now inside an open window,
    /// else held; what leaves the ring is written as headers.
    fn hold(&mut self, key: StepKey, buf: FrameBuf) -> Result<(), RecordError> {
        let mut aged = std::mem::take(&mut self.flight.aged);
        let bytes = buf.payload.len() as u64;
        let now = self
            .flight
            .ring
            .offer(key, buf, bytes, &mut |b| aged.push(b));
        self.flight.discarded += aged.len() as u64;
        let r = self.unwritten(&mut aged);
        self.flight.aged = aged;
        r?;
        if let Some(b) = now {
            self.flight.frames += 1;
            let r = self.write_frame(&b, true);
            self.pool.give(b);
            r?;
        }
        Ok(())
    }

    /// Counts steps a VLA service skipped within an episode: a re-run repeats a step, a lost
    /// frame leaves a hole, a late start misses the first steps.
    pub(super) fn count_missed(&mut self, service: usize, episode: u64, step: u64) {
        if let Some(ch) = self.services.get_mut(service).and_then(Option::as_mut) {
            self.losses.missing(ch.steps.see(episode, step));
        }
    }

    pub(super) fn triggered(&self, signal: Signal, header: &[u8]) -> bool {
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

    pub(super) fn trigger(&mut self, key: StepKey) -> Result<(), RecordError> {
        self.triggers += 1;
        if self.opts.tensors == TensorPolicy::Window {
            let mut released = std::mem::take(&mut self.flight.aged);
            self.flight.ring.trigger(key, &mut |b| released.push(b));
            let mut r = Ok(());
            for b in released.drain(..) {
                self.flight.frames += 1;
                if r.is_ok() {
                    r = self.write_frame(&b, true);
                }
                self.pool.give(b);
            }
            self.flight.aged = released;
            r?;
        }
        self.flush_for_trigger()
    }

    /// A trigger's frames are flushed at once, unless the file was flushed less than a quarter
    /// of the flush period ago: then at that quarter, with every trigger until it. Every flush
    /// ends an MCAP chunk, whose index the writer keeps in memory until the file is finished
    /// (one per channel in the chunk, BTreeMap nodes: ≈ 1 KB). One flush per trigger made
    /// 1 690 chunks of 21 KB in the tiny demo's first 200 s and grew the recorder by 12.8 MB
    /// in a 30-minute soak; now at most four trigger flushes a second.
    fn flush_for_trigger(&mut self) -> Result<(), RecordError> {
        let soonest = self
            .flushed_at
            .saturating_add(self.opts.flush_ns.max(1_000_000) / 4);
        if self.out.now_ns() >= soonest {
            return self.flush();
        }
        self.trigger_flush_at.get_or_insert(soonest);
        Ok(())
    }

    /// Writes frames that left the flight recorder's ring outside any window: as headers
    /// (hidden frames not at all — their pooled record has the header), then pools them.
    pub(super) fn unwritten(&mut self, aged: &mut Vec<FrameBuf>) -> Result<(), RecordError> {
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
            self.pool.give(b);
        }
        r
    }
}

/// Whether a service carries every step of an episode, so a step it skips is a loss: the
/// base VLA's signals. The stronger model answers only the steps it is asked about.
fn steps_every_step(signal: Signal, source: Option<Source>) -> bool {
    source == Some(Source::Base)
        && matches!(
            signal,
            Signal::Hidden | Signal::KVis | Signal::QAct | Signal::Action
        )
}
