//! A ring of timestamped samples from a stream that does not know the VLA's steps — the robot
//! controller's `robot_state` — matched to a step by the nearest `t_capture_ns` within a
//! tolerance (DESIGN §1). The router keeps the tool's state in one; the sidecar keeps whole
//! `robot_state` frames (tool pose and wrist-camera poses).
//!
//! Data flow: [`TimeRing::push`] files a sample as it arrives, keeping at most one per half
//! tolerance so a 1 kHz controller cannot flood the ring before a chunk captured 100 ms
//! earlier is judged; [`TimeRing::at`] finds the sample nearest a capture time;
//! [`TimeRing::current`] gives the one that arrived last when it is still recent. Fixed
//! capacity, filled in place: nothing allocates after [`TimeRing::new`].

/// A sample with a time, CLOCK_MONOTONIC ns.
pub trait Timed: Copy {
    fn t_ns(&self) -> u64;
}

impl Timed for ipc_schemas::RobotStateHeader {
    fn t_ns(&self) -> u64 {
        self.common.t_capture_ns
    }
}

/// Most samples a ring keeps (configuration checks keep real spans well below).
pub const MAX_SAMPLES: usize = 1 << 16;

/// Samples by time over a span, at most one per spacing.
#[derive(Clone, Debug)]
pub struct TimeRing<T> {
    samples: Vec<T>,
    /// Where the next sample goes.
    head: usize,
    len: usize,
    spacing_ns: u64,
    /// The sample that arrived last, whatever its timestamp.
    latest: Option<T>,
}

impl<T: Timed> TimeRing<T> {
    /// A ring that keeps samples `span_ns` back, spaced at half the matching tolerance so any
    /// time in the span has a kept sample within the tolerance of it (when the stream reports
    /// at least that often). `blank` fills the preallocated slots.
    pub fn new(span_ns: u64, tolerance_ns: u64, blank: T) -> TimeRing<T> {
        let spacing_ns = (tolerance_ns / 2).max(1);
        let cap = span_ns.div_ceil(spacing_ns).saturating_add(3);
        let cap = usize::try_from(cap).unwrap_or(usize::MAX).min(MAX_SAMPLES);
        TimeRing {
            samples: vec![blank; cap],
            head: 0,
            len: 0,
            spacing_ns,
            latest: None,
        }
    }

    /// Slots preallocated.
    pub fn capacity(&self) -> usize {
        self.samples.len()
    }

    fn newest(&self) -> Option<&T> {
        let cap = self.samples.len();
        (self.len > 0)
            .then(|| self.samples.get((self.head + cap - 1) % cap))
            .flatten()
    }

    /// Files a sample that arrived at `now`; false (nothing filed) when it claims a time more
    /// than `tolerance_ns` in the future: such a sample would otherwise be the nearest match,
    /// or the newest, for ever. A sample less than the spacing after the newest kept one (or
    /// older than it: late deliveries add nothing a match needs) only becomes the latest.
    pub fn push(&mut self, s: T, now: u64, tolerance_ns: u64) -> bool {
        if s.t_ns() > now.saturating_add(tolerance_ns) {
            return false;
        }
        // The latest by arrival, not by its own timestamp: the stream's last word, which
        // `current` then refuses when it is not recent.
        self.latest = Some(s);
        let keep = self
            .newest()
            .is_none_or(|n| s.t_ns() >= n.t_ns().saturating_add(self.spacing_ns));
        if keep {
            let cap = self.samples.len();
            if let Some(slot) = self.samples.get_mut(self.head) {
                *slot = s;
                self.head = (self.head + 1) % cap;
                self.len = (self.len + 1).min(cap);
            }
        }
        true
    }

    fn iter(&self) -> impl Iterator<Item = &T> {
        let cap = self.samples.len();
        (0..self.len).filter_map(move |k| self.samples.get((self.head + cap - 1 - k) % cap))
    }

    /// The sample nearest `t_ns`, within `tolerance_ns`.
    pub fn at(&self, t_ns: u64, tolerance_ns: u64) -> Option<T> {
        self.iter()
            .chain(self.latest.as_ref())
            .map(|r| (r.t_ns().abs_diff(t_ns), r))
            .filter(|(d, _)| *d <= tolerance_ns)
            .min_by_key(|(d, _)| *d)
            .map(|(_, r)| *r)
    }

    /// The sample that arrived last, when it is within `tolerance_ns` of `now`; None when the
    /// stream's last report is stale.
    pub fn current(&self, now: u64, tolerance_ns: u64) -> Option<T> {
        self.latest
            .filter(|r| r.t_ns().abs_diff(now) <= tolerance_ns)
    }

    /// Forgets every sample (a new run of the stream).
    pub fn clear(&mut self) {
        (self.head, self.len, self.latest) = (0, 0, None);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Clone, Copy, Debug, Default, PartialEq)]
    struct At(u64);

    impl Timed for At {
        fn t_ns(&self) -> u64 {
            self.0
        }
    }

    const MS: u64 = 1_000_000;

    #[test]
    fn a_1_khz_stream_keeps_a_match_for_every_capture_in_the_span() {
        let (span, tol) = (600 * MS, 50 * MS);
        let mut ring = TimeRing::new(span, tol, At::default());
        let t0 = 10_000 * MS;
        for k in 0..=2_000 {
            assert!(ring.push(At(t0 + k * MS), t0 + k * MS, tol));
        }
        let now = t0 + 2_000 * MS;
        for back in (0..=span - 2 * tol).step_by(MS as usize) {
            let got = ring.at(now - back, tol).map(|r| r.0);
            assert!(
                got.is_some_and(|t| t.abs_diff(now - back) <= tol / 2 + MS),
                "{back}: {got:?}"
            );
        }
        assert!(ring.capacity() < 40, "{}", ring.capacity());
        assert!(!ring.push(At(now + tol + 1), now, tol), "from the future");
        assert_eq!(ring.current(now, tol), Some(At(now)));
        assert!(ring.current(now + tol + 1, tol).is_none(), "stale");
        assert!(ring.at(now + 2 * tol, tol).is_none(), "nothing near");
        ring.clear();
        assert!(ring.at(now, tol).is_none() && ring.current(now, tol).is_none());
    }

    #[test]
    fn a_late_delivery_is_the_latest_but_not_kept() {
        let tol = 10 * MS;
        let mut ring = TimeRing::new(100 * MS, tol, At::default());
        assert!(ring.push(At(50 * MS), 50 * MS, tol));
        assert!(ring.push(At(20 * MS), 51 * MS, tol));
        assert_eq!(ring.current(25 * MS, tol), Some(At(20 * MS)));
        assert_eq!(ring.at(50 * MS, tol), Some(At(50 * MS)));
    }
}
