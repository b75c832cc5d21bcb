//! The flight recorder of the `window` tensor policy: full tensors of the K steps before and
//! the K steps after every trigger, and nothing else.
//!
//! Full-tensor frames are offered with their step key. Outside a window they are held in a ring
//! covering the last K steps (plus [`SLACK`] steps, because a step's trigger arrives after
//! its frames and a pipelined VLA may already have published the next step); older frames are
//! handed back for reuse. A trigger at step s releases the held frames of steps s−K…s and opens
//! the window through s+K, during which offered frames are written at once; a trigger inside an
//! open window extends it. Windows never cross episodes. The ring is bounded in frames and in
//! payload bytes whatever the publisher's step numbers do; frames pushed out early are counted
//! as evicted. The type is pure and generic over the held item, so it is tested without files
//! or shared memory.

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
    ring: VecDeque<(StepKey, u64, T)>,
    /// Payload bytes held in the ring.
    held_bytes: u64,
    max_frames: usize,
    max_bytes: u64,
    /// Frames pushed out early to stay within the bounds.
    evicted: u64,
    /// Open window: episode and the inclusive step range written directly.
    open: Option<(u64, u64, u64)>,
}

impl<T> FlightRecorder<T> {
    /// A recorder of K steps before and after each trigger that holds at most `max_frames`
    /// frames and `max_bytes` payload bytes, whatever the step numbers do (a step that never
    /// advances, or jumps): beyond either bound the oldest frames are evicted and counted.
    pub fn new(k: u64, max_frames: usize, max_bytes: u64) -> Self {
        let max_frames = max_frames.max(1);
        FlightRecorder {
            k,
            // Reserve up front so holding frames does not allocate; beyond a few thousand
            // entries let the ring grow on demand instead of reserving memory never used.
            ring: VecDeque::with_capacity(max_frames.min(4096)),
            held_bytes: 0,
            max_frames,
            max_bytes,
            evicted: 0,
            open: None,
        }
    }

    fn in_window(&self, key: StepKey) -> bool {
        self.open
            .is_some_and(|(e, lo, hi)| e == key.episode && (lo..=hi).contains(&key.step))
    }

    fn pop_front(&mut self, discard: &mut impl FnMut(T)) -> bool {
        match self.ring.pop_front() {
            Some((_, bytes, item)) => {
                self.held_bytes = self.held_bytes.saturating_sub(bytes);
                discard(item);
                true
            }
            None => false,
        }
    }

    /// Offers a full-tensor frame of step `key` with `bytes` of payload: returns it when it
    /// falls in an open window (write it now), else holds it; frames that age out or are
    /// evicted are passed to `discard` (a frame larger than the whole ring at once).
    pub fn offer(
        &mut self,
        key: StepKey,
        item: T,
        bytes: u64,
        discard: &mut impl FnMut(T),
    ) -> Option<T> {
        if self.in_window(key) {
            return Some(item);
        }
        let keep_from = key.step.saturating_sub(self.k.saturating_add(SLACK));
        while let Some((old, _, _)) = self.ring.front() {
            if old.episode == key.episode && old.step >= keep_from {
                break;
            }
            self.pop_front(discard);
        }
        if bytes > self.max_bytes {
            self.evicted += 1;
            discard(item);
            return None;
        }
        while self.ring.len() >= self.max_frames
            || self.held_bytes.saturating_add(bytes) > self.max_bytes
        {
            if !self.pop_front(discard) {
                break;
            }
            self.evicted += 1;
        }
        self.held_bytes = self.held_bytes.saturating_add(bytes);
        self.ring.push_back((key, bytes, item));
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
                if let Some((_, bytes, item)) = self.ring.remove(i) {
                    self.held_bytes = self.held_bytes.saturating_sub(bytes);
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

    /// Payload bytes held.
    pub fn held_bytes(&self) -> u64 {
        self.held_bytes
    }

    /// Frames evicted so far to stay within the bounds.
    pub fn evicted(&self) -> u64 {
        self.evicted
    }

    /// Empties the ring into `discard` (at the end of a run).
    pub fn clear(&mut self, discard: &mut impl FnMut(T)) {
        while self.pop_front(discard) {}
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
        let mut fr = FlightRecorder::new(k, 64, u64::MAX);
        let mut written = Vec::new();
        let mut pending: Vec<u64> = Vec::new();
        for s in 0..steps {
            for _ in 0..per_step {
                if let Some(item) = fr.offer(key(s), s, 1, &mut |_| {}) {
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
        let mut fr = FlightRecorder::new(2, 8, u64::MAX);
        let mut discarded = Vec::new();
        for s in 0..5 {
            assert!(fr
                .offer(key(s), (1, s), 1, &mut |i| discarded.push(i))
                .is_none());
        }
        let next = StepKey {
            episode: 2,
            step: 0,
        };
        assert!(fr
            .offer(next, (2, 0), 1, &mut |i| discarded.push(i))
            .is_none());
        assert_eq!(discarded.len(), 5, "the old episode's frames are released");
        let mut written = Vec::new();
        fr.trigger(next, &mut |i| written.push(i));
        assert_eq!(written, vec![(2, 0)]);
    }

    #[test]
    fn a_step_that_never_advances_stays_within_the_frame_bound() {
        let mut fr = FlightRecorder::new(3, 10, u64::MAX);
        let mut discarded = 0;
        for i in 0..1000u64 {
            assert!(fr.offer(key(5), i, 1, &mut |_| discarded += 1).is_none());
            assert!(fr.held() <= 10);
        }
        assert_eq!(fr.held(), 10);
        assert_eq!(fr.evicted(), 990);
        assert_eq!(discarded, 990, "every evicted frame is handed back");
    }

    #[test]
    fn the_byte_bound_holds_and_an_oversized_frame_is_evicted_at_once() {
        let mut fr = FlightRecorder::new(100, 1000, 100);
        let mut discarded = Vec::new();
        for s in 0..50u64 {
            fr.offer(key(s), s, 30, &mut |i| discarded.push(i));
            assert!(fr.held_bytes() <= 100, "{} bytes held", fr.held_bytes());
        }
        assert_eq!(fr.held(), 3);
        assert_eq!(fr.evicted(), 47);
        assert!(fr
            .offer(key(60), 60, 101, &mut |i| discarded.push(i))
            .is_none());
        assert_eq!(discarded.last(), Some(&60));
        assert_eq!(fr.evicted(), 48);
    }

    #[test]
    fn steps_that_jump_or_go_backwards_neither_panic_nor_grow_the_ring() {
        let mut fr = FlightRecorder::new(u64::MAX, 8, u64::MAX);
        let steps = [0, u64::MAX, 3, u64::MAX - 1, 0, 1 << 63, 2];
        for (i, &s) in steps.iter().cycle().take(200).enumerate() {
            fr.offer(key(s), i, 1, &mut |_| {});
            assert!(fr.held() <= 8);
        }
        let mut written = 0;
        fr.trigger(key(u64::MAX), &mut |_| written += 1);
        fr.trigger(key(0), &mut |_| written += 1);
        assert!(written <= 8);
    }
}
