//! Lines to stdout and stderr that never block the caller. A live process writes its events
//! (JSON on stdout) and diagnostics (stderr) from the loop that decides; a write(2) to a pipe
//! nobody reads blocks once the pipe's 64 KB are full, and the loop with it — a router stuck
//! in `write` approves nothing. So, once [`start`] has run (the `vigil` binary calls it first
//! thing), a line is formatted into a fixed ring buffer allocated at start-up and a writer
//! thread copies the ring to the file descriptor; when the reader stalls the ring fills and
//! further lines are dropped whole and counted ([`dropped`]), never half-written. [`flush`]
//! waits, for a bounded time, until what was queued before it is written, so a one-shot
//! command's output and a process's summary are not lost on a healthy pipe and a dead one
//! cannot hang the exit. Lines keep the order of direct writes across the two streams: what
//! went to stderr before a stdout line is written before it. Before [`start`] (the library in
//! tests, other embedders) a line is written directly, as `eprintln!` would.

use std::collections::VecDeque;
use std::fmt::Write as _;
use std::io::Write as _;
use std::sync::{Condvar, Mutex, OnceLock};
use std::time::{Duration, Instant};

/// Which stream a line goes to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stream {
    Stdout = 0,
    Stderr = 1,
}

/// Bytes a stream may hold unwritten: far more than a burst of events, far less than anything
/// that matters to the process's memory.
const RING_BYTES: usize = 256 << 10;
/// Bytes the writer takes out of the ring per write(2).
const CHUNK_BYTES: usize = 16 << 10;
/// Longest the stdout writer waits for stderr to write what was queued before its chunk.
const ORDER_WAIT: Duration = Duration::from_millis(200);

struct Ring {
    buf: VecDeque<u8>,
    /// Bytes ever queued and ever written (so a flush can wait for its own position).
    queued: u64,
    written: u64,
    dropped: u64,
    /// A flush timed out and the writer has not caught up since: later flushes do not wait.
    stalled: bool,
}

struct Outlet {
    stream: Stream,
    ring: Mutex<Ring>,
    /// Signalled when bytes are queued (the writer waits on it) and when they are written
    /// (flushes wait on it).
    has_bytes: Condvar,
    wrote: Condvar,
}

static OUTLETS: OnceLock<[Outlet; 2]> = OnceLock::new();

/// Allocates both rings and starts their writer threads; later calls do nothing. When a thread
/// cannot be started, that stream stays direct.
pub fn start() {
    let outlets =
        OUTLETS.get_or_init(|| [Outlet::new(Stream::Stdout), Outlet::new(Stream::Stderr)]);
    static STARTED: OnceLock<()> = OnceLock::new();
    STARTED.get_or_init(|| {
        for o in outlets {
            let name = match o.stream {
                Stream::Stdout => "vigil-stdout",
                Stream::Stderr => "vigil-stderr",
            };
            if std::thread::Builder::new()
                .name(name.into())
                .spawn(move || o.write_forever())
                .is_err()
            {
                // The ring is never drained: mark it so lines go direct instead.
                if let Ok(mut r) = o.ring.lock() {
                    r.buf = VecDeque::new();
                }
            }
        }
    });
}

fn outlet(stream: Stream) -> Option<&'static Outlet> {
    let o = &OUTLETS.get()?[stream as usize];
    Some(o)
}

/// Queues one line (a newline is added). Never blocks on the reader: returns false, and counts
/// the line, when the stream's ring has no room for all of it.
pub fn line(stream: Stream, args: std::fmt::Arguments<'_>) -> bool {
    line_within(stream, args, Duration::ZERO)
}

/// [`line`], waiting up to `wait` for room when the ring is full (a one-shot command's output
/// to a slow reader: back-pressure, as a blocking write gives, but bounded; until the writer
/// catches up after a wait that ran out, later calls do not wait).
pub fn line_within(stream: Stream, args: std::fmt::Arguments<'_>, wait: Duration) -> bool {
    match outlet(stream) {
        Some(o) => o.line(args, wait),
        None => {
            direct(stream, args);
            true
        }
    }
}

/// Waits until every line queued on `stream` before this call is written, or `timeout` has
/// passed (then returns false; until the writer catches up, later flushes return at once).
pub fn flush(stream: Stream, timeout: Duration) -> bool {
    outlet(stream).is_none_or(|o| o.flush(timeout))
}

/// Lines dropped so far on `stream` because its reader did not keep up.
pub fn dropped(stream: Stream) -> u64 {
    outlet(stream)
        .and_then(|o| o.ring.lock().ok().map(|r| r.dropped))
        .unwrap_or(0)
}

fn direct(stream: Stream, args: std::fmt::Arguments<'_>) {
    let _ = match stream {
        Stream::Stdout => {
            let mut out = std::io::stdout().lock();
            writeln!(out, "{args}").and_then(|()| out.flush())
        }
        Stream::Stderr => writeln!(std::io::stderr().lock(), "{args}"),
    };
}

/// Formats into the ring's free space; refuses (and the caller rolls back) what does not fit.
struct Room<'a> {
    buf: &'a mut VecDeque<u8>,
    limit: usize,
}

impl std::fmt::Write for Room<'_> {
    fn write_str(&mut self, s: &str) -> std::fmt::Result {
        if self.buf.len() + s.len() > self.limit {
            return Err(std::fmt::Error);
        }
        self.buf.extend(s.as_bytes());
        Ok(())
    }
}

impl Outlet {
    fn new(stream: Stream) -> Outlet {
        Outlet {
            stream,
            ring: Mutex::new(Ring {
                buf: VecDeque::with_capacity(RING_BYTES),
                queued: 0,
                written: 0,
                dropped: 0,
                stalled: false,
            }),
            has_bytes: Condvar::new(),
            wrote: Condvar::new(),
        }
    }

    fn line(&self, args: std::fmt::Arguments<'_>, wait: Duration) -> bool {
        let Ok(mut r) = self.ring.lock() else {
            return false;
        };
        if r.buf.capacity() == 0 {
            drop(r);
            direct(self.stream, args);
            return true;
        }
        let deadline = Instant::now() + if r.stalled { Duration::ZERO } else { wait };
        loop {
            let before = r.buf.len();
            let mut room = Room {
                buf: &mut r.buf,
                limit: RING_BYTES,
            };
            if writeln!(room, "{args}").is_ok() {
                r.queued += (r.buf.len() - before) as u64;
                drop(r);
                self.has_bytes.notify_one();
                return true;
            }
            r.buf.truncate(before);
            let left = deadline.saturating_duration_since(Instant::now());
            // A line longer than the ring never fits; no use waiting for it.
            if left.is_zero() || before == 0 {
                r.dropped += 1;
                r.stalled |= !wait.is_zero();
                return false;
            }
            r = match self.wrote.wait_timeout(r, left) {
                Ok((r, _)) => r,
                Err(_) => return false,
            };
        }
    }

    fn flush(&self, timeout: Duration) -> bool {
        let Ok(r) = self.ring.lock() else {
            return false;
        };
        let target = r.queued;
        let wait = if r.stalled { Duration::ZERO } else { timeout };
        let deadline = Instant::now() + wait;
        let mut r = r;
        while r.written < target {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                r.stalled = true;
                return false;
            }
            r = match self.wrote.wait_timeout(r, left) {
                Ok((r, _)) => r,
                Err(_) => return false,
            };
        }
        true
    }

    fn write_forever(&self) {
        let mut chunk = Vec::with_capacity(CHUNK_BYTES);
        loop {
            {
                let Ok(mut r) = self.ring.lock() else { return };
                while r.buf.is_empty() {
                    r = match self.has_bytes.wait(r) {
                        Ok(r) => r,
                        Err(_) => return,
                    };
                }
                let n = r.buf.len().min(CHUNK_BYTES);
                chunk.clear();
                chunk.extend(r.buf.drain(..n));
            }
            // A diagnostic printed before an event is on stderr before the event is on stdout,
            // as with direct writes (a reader that sees an event may look for its warning):
            // every stderr line queued before this chunk was taken is written first, unless
            // stderr's own reader is stalled.
            if self.stream == Stream::Stdout {
                if let Some(err) = outlet(Stream::Stderr) {
                    err.flush(ORDER_WAIT);
                }
            }
            // A closed or failing stream loses the bytes, as a closed pipe lost them before;
            // the process goes on either way.
            let _ = match self.stream {
                Stream::Stdout => {
                    let mut out = std::io::stdout().lock();
                    out.write_all(&chunk).and_then(|()| out.flush())
                }
                Stream::Stderr => std::io::stderr().lock().write_all(&chunk),
            };
            let Ok(mut r) = self.ring.lock() else { return };
            r.written += chunk.len() as u64;
            if r.written == r.queued {
                r.stalled = false;
            }
            drop(r);
            self.wrote.notify_all();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ring(o: &Outlet) -> std::sync::MutexGuard<'_, Ring> {
        o.ring.lock().expect("ring")
    }

    #[test]
    fn a_line_that_does_not_fit_is_dropped_whole_and_counted() {
        let o = Outlet::new(Stream::Stdout);
        let long = "x".repeat(RING_BYTES / 3);
        assert!(o.line(format_args!("{long}"), Duration::ZERO));
        assert!(o.line(format_args!("{long}"), Duration::ZERO));
        let kept = ring(&o).buf.len();
        assert_eq!(kept, 2 * (long.len() + 1));
        assert!(!o.line(format_args!("{long}{long}"), Duration::ZERO));
        assert_eq!(
            ring(&o).buf.len(),
            kept,
            "a dropped line leaves nothing behind"
        );
        assert_eq!(ring(&o).dropped, 1);
        assert!(
            o.line(format_args!("short"), Duration::ZERO),
            "a line that fits is still taken"
        );
        assert_eq!(ring(&o).queued, (kept + 6) as u64);
        assert!(ring(&o).buf.iter().rev().take(6).eq(b"\ntrohs".iter()));
    }

    #[test]
    fn a_flush_nobody_drains_gives_up_and_the_next_does_not_wait() {
        let o = Outlet::new(Stream::Stdout);
        assert!(
            o.flush(Duration::from_secs(5)),
            "nothing queued: nothing to wait for"
        );
        o.line(format_args!("event"), Duration::ZERO);
        assert!(!o.flush(Duration::from_millis(20)));
        let t = Instant::now();
        assert!(!o.flush(Duration::from_secs(30)));
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "a stalled stream is not waited on"
        );
    }
}
