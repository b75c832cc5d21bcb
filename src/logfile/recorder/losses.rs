//! What did not make it into the log, counted: holes in VLA step sequences (including the steps
//! before the first frame of an episode), rejects, frames of services the writing thread had
//! no registration for, frames that could not be encoded. Queue drops, receive errors and
//! flight-recorder evictions are counted where they happen and reported here with the rest.
//!
//! Step numbers come from the publisher and are not trusted: every sum saturates, a step that
//! goes backwards or repeats (a re-run) counts nothing, and a new episode starts its own
//! sequence, so no header makes the arithmetic panic or wrap, in debug builds too.

/// Where a VLA service's step sequence stands.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Sequence {
    /// (episode, highest step) of the last frame seen.
    last: Option<(u64, u64)>,
}

/// How many steps a frame of `(episode, step)` shows missing.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Missing {
    /// Steps skipped between the last frame of this episode and this one.
    pub hole: u64,
    /// Steps before this frame when it is the first of its episode on the service.
    pub at_start: u64,
}

impl Sequence {
    /// Accounts for a frame of `(episode, step)`.
    pub fn see(&mut self, episode: u64, step: u64) -> Missing {
        match self.last {
            Some((e, s)) if e == episode => {
                if step > s {
                    self.last = Some((e, step));
                    // step > s, so step - s ≥ 1.
                    Missing {
                        hole: step - s - 1,
                        at_start: 0,
                    }
                } else {
                    Missing::default()
                }
            }
            _ => {
                self.last = Some((episode, step));
                Missing {
                    hole: 0,
                    at_start: step,
                }
            }
        }
    }
}

/// The writing thread's loss counters.
#[derive(Clone, Debug, Default)]
pub struct Losses {
    pub rejected: u64,
    /// Every missing step, holes and starts.
    pub steps_missed: u64,
    pub steps_missed_start: u64,
    pub unregistered: u64,
    pub encode_errors: u64,
    /// The counters as last reported in a log line.
    reported: [u64; 7],
}

/// Counters kept elsewhere that are reported with the losses.
#[derive(Clone, Copy, Debug, Default)]
pub struct External {
    pub dropped_queue: u64,
    pub receive_errors: u64,
    pub window_evicted: u64,
}

impl Losses {
    pub fn missing(&mut self, m: Missing) {
        self.steps_missed = self
            .steps_missed
            .saturating_add(m.hole)
            .saturating_add(m.at_start);
        self.steps_missed_start = self.steps_missed_start.saturating_add(m.at_start);
    }

    /// A line describing every loss so far, when any counter changed since the last one.
    pub fn report(&mut self, ext: External) -> Option<String> {
        let now = [
            ext.dropped_queue,
            self.steps_missed,
            self.steps_missed_start,
            ext.window_evicted,
            self.unregistered,
            ext.receive_errors,
            self.encode_errors,
        ];
        if now == self.reported {
            return None;
        }
        self.reported = now;
        Some(format!(
            "losses so far: {} frames dropped (writer queue full), {} steps missing ({} of them \
             before an episode's first recorded frame), {} flight-recorder frames evicted early, \
             {} frames of unregistered services, {} receive errors, {} encode errors",
            now[0], now[1], now[2], now[3], now[4], now[5], now[6]
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn holes_starts_repeats_and_new_episodes() {
        let mut s = Sequence::default();
        assert_eq!(s.see(1, 3).at_start, 3, "steps 0-2 were never seen");
        assert_eq!(s.see(1, 4), Missing::default());
        assert_eq!(s.see(1, 4), Missing::default(), "a re-run repeats a step");
        assert_eq!(s.see(1, 7).hole, 2);
        assert_eq!(s.see(1, 2), Missing::default(), "backwards counts nothing");
        assert_eq!(s.see(1, 8).hole, 0, "and does not move the sequence back");
        assert_eq!(s.see(2, 0), Missing::default(), "a new episode from step 0");
        assert_eq!(s.see(2, 1), Missing::default());
    }

    #[test]
    fn extreme_steps_saturate_instead_of_wrapping() {
        let mut s = Sequence::default();
        let mut l = Losses::default();
        l.missing(s.see(1, u64::MAX));
        assert_eq!(l.steps_missed_start, u64::MAX);
        l.missing(s.see(1, u64::MAX));
        l.missing(s.see(1, 0));
        l.missing(s.see(2, u64::MAX));
        assert_eq!(l.steps_missed, u64::MAX);
        let mut s = Sequence::default();
        s.see(3, 0);
        assert_eq!(s.see(3, u64::MAX).hole, u64::MAX - 1);
    }

    #[test]
    fn a_report_is_made_only_when_something_changed() {
        let mut l = Losses::default();
        assert!(l.report(External::default()).is_none());
        l.unregistered += 1;
        assert!(l.report(External::default()).is_some());
        assert!(l.report(External::default()).is_none());
        let ext = External {
            receive_errors: 1,
            ..External::default()
        };
        assert!(l
            .report(ext)
            .is_some_and(|r| r.contains("1 receive errors")));
    }
}
