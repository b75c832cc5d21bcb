//! The writing thread of the recording pipeline: per-frame validation, the tensor policy, the
//! flight recorder and triggers, timed flushes and the recorder's own counters.

use super::*;

pub(super) struct Channels {
    pub(super) desc: ServiceDesc,
    /// Last (episode, step) of a VLA service, for counting missed steps.
    pub(super) last_step: Option<(u64, u64)>,
    pub(super) frame: ChannelHandle,
    pub(super) pooled: Option<ChannelHandle>,
    pub(super) latency: Option<ChannelHandle>,
    pub(super) images: [Option<ChannelHandle>; 4],
}

pub(super) struct State {
    pub(super) w: LogWriter,
    pub(super) opts: RecordOptions,
    pub(super) clock: Arc<dyn Clock>,
    pub(super) codec: Codec,
    pub(super) free: Sender<FrameBuf>,
    pub(super) counters: Arc<Counters>,
    pub(super) services: Vec<Option<Channels>>,
    pub(super) window: FlightRecorder<FrameBuf>,
    pub(super) stats: ChannelHandle,
    pub(super) rejects: ChannelHandle,
    pub(super) log: ChannelHandle,
    pub(super) scratch: Vec<u8>,
    pub(super) means: Vec<f32>,
    /// Reused list of frames leaving the flight recorder.
    pub(super) aged: Vec<FrameBuf>,
    pub(super) models: Vec<(Option<Source>, u64)>,
    pub(super) decision_seen: bool,
    pub(super) last_ns: u64,
    pub(super) written: u64,
    pub(super) rejected: u64,
    pub(super) triggers: u64,
    pub(super) window_frames: u64,
    pub(super) window_discarded: u64,
    pub(super) steps_missed: u64,
    /// Loss counters last reported in a log line.
    pub(super) reported_lost: (u64, u64),
    /// A write failed (full disk, I/O error): frames are dropped and counted until a new file
    /// can be opened.
    pub(super) broken: bool,
    pub(super) write_errors: u64,
    pub(super) lost_to_errors: u64,
}

pub(super) fn common(header: &[u8]) -> Common {
    header
        .get(..core::mem::size_of::<Common>())
        .and_then(|b| bytemuck::try_pod_read_unaligned(b).ok())
        .unwrap_or_default()
}

impl State {
    pub(super) fn new(
        mut w: LogWriter,
        opts: RecordOptions,
        clock: Arc<dyn Clock>,
        free: Sender<FrameBuf>,
        counters: Arc<Counters>,
    ) -> Result<State, RecordError> {
        let spec = |t: &str, k| ChannelSpec::new(t.to_string(), k, None, "");
        let stats = w.channel(spec(crate::logfile::STATS_TOPIC, ChannelKind::Stats), false);
        let rejects = w.channel(
            spec(crate::logfile::REJECTS_TOPIC, ChannelKind::Rejects),
            false,
        );
        let log = w.channel(spec(crate::logfile::LOG_TOPIC, ChannelKind::Log), false);
        let held = (opts.window as usize + crate::logfile::window::SLACK as usize + 1) * 16;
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
            steps_missed: 0,
            reported_lost: (0, 0),
            broken: false,
            write_errors: 0,
            lost_to_errors: 0,
        })
    }

    pub(super) fn run(
        &mut self,
        rx: Receiver<Job>,
        services: Receiver<(usize, ServiceDesc)>,
    ) -> Result<Summary, RecordError> {
        let every = self.opts.flush_ns.max(1_000_000);
        let mut next = self.clock.now_ns() + every;
        self.log_line(LogLevel::Info, "recording started")?;
        loop {
            let wait = Duration::from_nanos(next.saturating_sub(self.clock.now_ns()));
            let job = rx.recv_timeout(wait);
            while let Ok((i, desc)) = services.try_recv() {
                self.register(i, desc);
            }
            match job {
                Ok(Job::Frame(buf)) if self.broken => {
                    self.dequeued(&buf);
                    self.lost_to_errors += 1;
                    self.recycle(buf);
                }
                Ok(Job::Frame(buf)) => {
                    self.dequeued(&buf);
                    if let Err(e) = self.frame(buf) {
                        self.write_failed(&e);
                    }
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
            if self.clock.now_ns() >= next {
                if self.broken {
                    self.try_resume();
                } else if let Err(e) = self.flush_with_stats(rx.len()) {
                    self.write_failed(&e);
                }
                next = self.clock.now_ns() + every;
            }
        }
        if self.broken {
            self.try_resume();
        }
        let mut aged = std::mem::take(&mut self.aged);
        self.window.clear(&mut |b| aged.push(b));
        self.window_discarded += aged.len() as u64;
        if !self.broken {
            let end = self
                .unwritten(&mut aged)
                .and_then(|()| self.log_line(LogLevel::Info, "recording finished"))
                .and_then(|()| self.write_stats(0));
            if let Err(e) = end {
                self.write_failed(&e);
            }
        }
        let files = match self.w.finish() {
            Ok(files) => files,
            Err(e) if self.write_errors > 0 => {
                crate::log!(
                    crate::logging::Level::Error,
                    "vigil-record",
                    "finishing the log: {e}"
                );
                self.w.paths().to_vec()
            }
            Err(e) => return Err(e.into()),
        };
        Ok(Summary {
            files,
            received: self.counters.received.load(Ordering::Relaxed),
            dropped_queue: self.counters.dropped_queue.load(Ordering::Relaxed),
            written: self.written,
            rejected: self.rejected,
            triggers: self.triggers,
            window_frames: self.window_frames,
            window_discarded: self.window_discarded,
            steps_missed: self.steps_missed,
            write_errors: self.write_errors,
            lost_to_errors: self.lost_to_errors,
            bytes_written: self.w.bytes_written(),
        })
    }

    pub(super) fn register(&mut self, i: usize, desc: ServiceDesc) {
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
        let latency = (desc.signal == Signal::Stats).then(|| {
            let spec = ChannelSpec::new(
                format!("{}/latency", topic(desc.signal, desc.source, desc.layer)),
                ChannelKind::Latency,
                None,
                &desc.name,
            );
            self.w.channel(spec, false)
        });
        if self.services.len() <= i {
            self.services.resize_with(i + 1, || None);
        }
        self.services[i] = Some(Channels {
            desc,
            last_step: None,
            frame,
            pooled,
            latency,
            images: [None; 4],
        });
    }

    pub(super) fn recycle(&self, buf: FrameBuf) {
        let _ = self.free.try_send(buf);
    }

    pub(super) fn put(
        &mut self,
        h: ChannelHandle,
        log_ns: u64,
        publish_ns: u64,
    ) -> Result<(), RecordError> {
        self.last_ns = self.last_ns.max(log_ns);
        self.w.write(h, log_ns, publish_ns, &self.scratch)?;
        self.written += 1;
        Ok(())
    }

    /// Log time of the recorder's own records: now, unless frames received earlier are still
    /// queued, so that a file read in file order stays in log-time order.
    pub(super) fn own_time(&self, queued: usize) -> u64 {
        if queued == 0 {
            self.clock.now_ns().max(self.last_ns)
        } else {
            self.last_ns
        }
    }

    pub(super) fn log_line(&mut self, level: LogLevel, message: &str) -> Result<(), RecordError> {
        let now = self.own_time(0);
        self.scratch.clear();
        encode_log(now, level, "vigil-record", message, &mut self.scratch);
        self.put(self.log, now, now)
    }

    fn dequeued(&self, buf: &FrameBuf) {
        let len = buf.payload.len() as u64;
        self.counters.queued_bytes.fetch_sub(len, Ordering::Relaxed);
    }

    fn flush_with_stats(&mut self, queued: usize) -> Result<(), RecordError> {
        self.write_stats(queued)?;
        Ok(self.w.flush()?)
    }

    /// A write failed: stop writing this file, count, and say so once.
    pub(super) fn write_failed(&mut self, e: &RecordError) {
        self.write_errors += 1;
        if !self.broken {
            self.broken = true;
            crate::log!(
                crate::logging::Level::Error,
                "vigil-record",
                "{e}; dropping and counting frames until a new file can be written"
            );
        }
    }

    /// Opens the next file once the file system has room again.
    pub(super) fn try_resume(&mut self) {
        if !self.w.has_room() {
            return;
        }
        match self.w.restart(self.clock.now_ns()) {
            Ok(()) => {
                self.broken = false;
                let line = format!(
                    "resumed in {} after {} write errors; {} frames lost to them",
                    self.w
                        .paths()
                        .last()
                        .map_or_else(String::new, |p| p.display().to_string()),
                    self.write_errors,
                    self.lost_to_errors
                );
                crate::log!(crate::logging::Level::Warn, "vigil-record", "{line}");
                if let Err(e) = self.log_line(LogLevel::Warning, &line) {
                    self.write_failed(&e);
                }
            }
            Err(e) => self.write_failed(&e.into()),
        }
    }

    pub(super) fn write_stats(&mut self, queue_depth: usize) -> Result<(), RecordError> {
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
            steps_missed: self.steps_missed,
        };
        self.scratch.clear();
        s.encode(&mut self.scratch)
            .map_err(|e| CodecError::Malformed {
                message: "RecorderStats",
                why: e.to_string(),
            })?;
        self.put(self.stats, now, now)?;
        let lost = (s.dropped_queue, s.steps_missed);
        if lost != self.reported_lost {
            let line = format!(
                "{} frames dropped (writer queue full) and {} steps missing so far",
                lost.0, lost.1
            );
            crate::log!(crate::logging::Level::Warn, "vigil-record", "{line}");
            self.log_line(LogLevel::Warning, &line)?;
            self.reported_lost = lost;
        }
        Ok(())
    }

    /// Writes the frame message of `buf`, with or without its tensors.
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
        self.scratch.clear();
        self.codec
            .encode_frame(signal, &buf.header, &tensors, &mut self.scratch);
        self.put(frame, buf.recv_ns, common(&buf.header).t_publish_ns)
    }

    pub(super) fn frame(&mut self, buf: FrameBuf) -> Result<(), RecordError> {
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
        if matches!(
            signal,
            Signal::Hidden | Signal::KVis | Signal::QAct | Signal::Action
        ) {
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
        self.recycle(buf);
        Ok(())
    }

    /// Counts steps a VLA service skipped within an episode: a re-run repeats a step, a lost
    /// frame leaves a hole.
    pub(super) fn count_missed(&mut self, service: usize, episode: u64, step: u64) {
        let Some(ch) = self.services.get_mut(service).and_then(Option::as_mut) else {
            return;
        };
        if let Some((e, s)) = ch.last_step {
            if e == episode && step > s + 1 {
                self.steps_missed += step - s - 1;
            }
        }
        if ch.last_step.is_none_or(|(e, s)| e != episode || step > s) {
            ch.last_step = Some((episode, step));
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
            self.recycle(b);
        }
        r
    }
}
