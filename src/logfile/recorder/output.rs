//! The writing thread's output: the log writer, the codec and one reused encoding buffer, the
//! recorder's own channels, and what happens when a write fails.
//!
//! Every record is encoded into `scratch` and written with [`Output::put`]. A failed write (a
//! full disk, an I/O error) marks the output broken: frames are then dropped and counted until
//! the file system has room again, when writing resumes in a new file of the set.

use super::*;

pub(super) struct Output {
    pub(super) w: LogWriter,
    pub(super) codec: Codec,
    pub(super) clock: Arc<dyn Clock>,
    /// The one buffer every record is encoded into.
    pub(super) scratch: Vec<u8>,
    pub(super) stats: ChannelHandle,
    pub(super) rejects: ChannelHandle,
    pub(super) log: ChannelHandle,
    /// Latest log time written, so the recorder's own records keep file order = time order.
    last_ns: u64,
    pub(super) written: u64,
    /// A write failed and no new file could be opened yet.
    broken: bool,
    pub(super) write_errors: u64,
    pub(super) lost_to_errors: u64,
    /// Time is the latest frame's log time ([`RecordOptions::frame_clock`]).
    frame_clock: bool,
}

impl Output {
    pub(super) fn new(
        mut w: LogWriter,
        clock: Arc<dyn Clock>,
        frame_clock: bool,
    ) -> Result<Output, RecordError> {
        let spec = |t: &str, k| ChannelSpec::new(t.to_string(), k, None, "");
        let stats = w.channel(spec(crate::logfile::STATS_TOPIC, ChannelKind::Stats), false);
        let rejects = w.channel(
            spec(crate::logfile::REJECTS_TOPIC, ChannelKind::Rejects),
            false,
        );
        let log = w.channel(spec(crate::logfile::LOG_TOPIC, ChannelKind::Log), false);
        Ok(Output {
            w,
            codec: Codec::new()?,
            clock,
            scratch: Vec::with_capacity(1 << 20),
            stats,
            rejects,
            log,
            last_ns: 0,
            written: 0,
            broken: false,
            write_errors: 0,
            lost_to_errors: 0,
            frame_clock,
        })
    }

    pub(super) fn now_ns(&self) -> u64 {
        if self.frame_clock {
            self.last_ns
        } else {
            self.clock.now_ns()
        }
    }

    pub(super) fn broken(&self) -> bool {
        self.broken
    }

    /// Writes `scratch` as a message of `h`.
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
            self.now_ns().max(self.last_ns)
        } else {
            self.last_ns
        }
    }

    /// Writes a `foxglove.Log` line.
    pub(super) fn log_line(&mut self, level: LogLevel, message: &str) -> Result<(), RecordError> {
        let now = self.own_time(0);
        self.scratch.clear();
        encode_log(now, level, "vigil-record", message, &mut self.scratch);
        self.put(self.log, now, now)
    }

    /// A line on stderr and, unless the output is broken, in the file.
    pub(super) fn warn(&mut self, line: &str) {
        crate::diag!(crate::diag::Level::Warn, "vigil-record", "{line}");
        if !self.broken {
            if let Err(e) = self.log_line(LogLevel::Warning, line) {
                self.write_failed(&e);
            }
        }
    }

    /// A write failed: stop writing this file, count, and say so once.
    pub(super) fn write_failed(&mut self, e: &RecordError) {
        self.write_errors += 1;
        if !self.broken {
            self.broken = true;
            crate::diag!(
                crate::diag::Level::Error,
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
        match self.w.restart(self.now_ns()) {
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
                self.warn(&line);
            }
            Err(e) => self.write_failed(&e.into()),
        }
    }

    /// Finishes the file set; after write errors, what could be written is kept.
    pub(super) fn finish(&mut self) -> Result<Vec<std::path::PathBuf>, RecordError> {
        match self.w.finish() {
            Ok(files) => Ok(files),
            Err(e) if self.write_errors > 0 => {
                crate::diag!(
                    crate::diag::Level::Error,
                    "vigil-record",
                    "finishing the log: {e}"
                );
                Ok(self.w.paths().to_vec())
            }
            Err(e) => Err(e.into()),
        }
    }
}
