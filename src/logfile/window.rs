//! The flight recorder of the `window` tensor policy: full tensors of the K steps before and
//! the K steps after every trigger, and nothing else.
//!
//! Full-tensor frames are offered with their step key. Outside a window they are held in a ring
//! covering the last K steps (plus [`SLACK`] steps, because a step's trigger arrives after
//! its frames and a pipelined VLA may already have published the next step); older frames are
//! handed back for reuse. A trigger at step s releases the held frames of steps s−K…s and opens
//! the window through s+K, during which offered frames are written at once; a trigger inside an
//! open window extends it. Windows never cross episodes. The type is pure and generic over the
//! held item, so it is tested without files or shared memory.

use std::collections::VecDeque;

/// Steps held beyond K, for triggers that arrive after the next step's frames.
pub const SLACK: u64 = 2;

/// A step's identity within a run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct StepKey {
    pub episode: u64,
    pub step: u64,
}

/// See the module docs.
#[derive(Debug)]
pub struct FlightRecorder<T> {
    k: u64,
    ring: VecDeque<(StepKey, T)>,
    /// Open window: episode and the inclusive step range written directly.
    open: Option<(u64, u64, u64)>,
}

impl<T> FlightRecorder<T> {
    /// A recorder of K steps before and after each trigger; `capacity` frames are reserved.
    pub fn new(k: u64, capacity: usize) -> Self {
        FlightRecorder {
            k,
            ring: VecDeque::with_capacity(capacity),
            open: None,
        }
    }

    fn in_window(&self, key: StepKey) -> bool {
        self.open
            .is_some_and(|(e, lo, hi)| e == key.episode && (lo..=hi).contains(&key.step))
    }

    /// Offers a full-tensor frame of step `key`: returns it when it falls in an open window
    /// (write it now), else holds it; frames that age out are passed to `discard`.
    pub fn offer(&mut self, key: StepKey, item: T, discard: &mut impl FnMut(T)) -> Option<T> {
        if self.in_window(key) {
            return Some(item);
        }
        let keep_from = key.step.saturating_sub(self.k + SLACK);
        while let Some((old, _)) = self.ring.front() {
            if old.episode == key.episode && old.step >= keep_from {
                break;
            }
            if let Some((_, item)) = self.ring.pop_front() {
                discard(item);
            }
        }
        self.ring.push_back((key, item));
        None
    }

    /// A trigger at step `key`: passes the held frames of steps key−K…key+K to `write`, in
    /// arrival order, and opens (or extends) the window through key+K.
    pub fn trigger(&mut self, key: StepKey, write: &mut impl FnMut(T)) {
        let lo = key.step.saturating_sub(self.k);
        let hi = key.step.saturating_add(self.k);
        self.open = match self.open {
            Some((e, olo, ohi)) if e == key.episode && lo <= ohi.saturating_add(1) => {
                Some((e, olo.min(lo), ohi.max(hi)))
            }
            _ => Some((key.episode, lo, hi)),
        };
        let mut i = 0;
        while i < self.ring.len() {
            let k = self.ring[i].0;
            if self.in_window(k) {
                if let Some((_, item)) = self.ring.remove(i) {
                    write(item);
                }
            } else {
                i += 1;
            }
        }
    }

    /// Frames held.
    pub fn held(&self) -> usize {
        self.ring.len()
    }

    /// Empties the ring into `discard` (at the end of a run).
    pub fn clear(&mut self, discard: &mut impl FnMut(T)) {
        while let Some((_, item)) = self.ring.pop_front() {
            discard(item);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(step: u64) -> StepKey {
        StepKey { episode: 1, step }
    }

    /// Runs `steps` steps of `per_step` frames, triggering after the frames of each step in
    /// `triggers` have arrived (`late`: after the next step's frames too); returns the steps
    /// written, in order.
    fn run(k: u64, steps: u64, per_step: usize, triggers: &[u64], late: bool) -> Vec<u64> {
        let mut fr = FlightRecorder::new(k, 64);
        let mut written = Vec::new();
        let mut pending: Vec<u64> = Vec::new();
        for s in 0..steps {
            for _ in 0..per_step {
                if let Some(item) = fr.offer(key(s), s, &mut |_| {}) {
                    written.push(item);
                }
            }
            for t in std::mem::take(&mut pending) {
                fr.trigger(key(t), &mut |i| written.push(i));
            }
            if triggers.contains(&s) {
                if late {
                    pending.push(s);
                } else {
                    fr.trigger(key(s), &mut |i| written.push(i));
                }
            }
        }
        written
    }

    fn steps(ranges: &[std::ops::RangeInclusive<u64>], per_step: usize) -> Vec<u64> {
        ranges
            .iter()
            .flat_map(|r| r.clone().flat_map(|s| std::iter::repeat_n(s, per_step)))
            .collect()
    }

    #[test]
    fn writes_exactly_k_before_and_after() {
        assert_eq!(
            run(3, 40, 2, &[10, 25], false),
            steps(&[7..=13, 22..=28], 2)
        );
    }

    #[test]
    fn late_triggers_still_write_exactly_the_window() {
        assert_eq!(run(3, 40, 3, &[10, 25], true), steps(&[7..=13, 22..=28], 3));
    }

    #[test]
    fn overlapping_triggers_merge_without_duplicates() {
        assert_eq!(run(2, 30, 1, &[10, 12], false), steps(&[8..=14], 1));
    }

    #[test]
    fn trigger_near_the_start_is_clipped() {
        assert_eq!(run(4, 20, 1, &[1], false), steps(&[0..=5], 1));
    }

    #[test]
    fn windows_do_not_cross_episodes() {
        let mut fr = FlightRecorder::new(2, 8);
        let mut discarded = Vec::new();
        for s in 0..5 {
            assert!(fr
                .offer(key(s), (1, s), &mut |i| discarded.push(i))
                .is_none());
        }
        let next = StepKey {
            episode: 2,
            step: 0,
        };
        assert!(fr.offer(next, (2, 0), &mut |i| discarded.push(i)).is_none());
        assert_eq!(discarded.len(), 5, "the old episode's frames are released");
        let mut written = Vec::new();
        fr.trigger(next, &mut |i| written.push(i));
        assert_eq!(written, vec![(2, 0)]);
    }
}
