//! The sidecar's join: which attempt each arriving frame belongs to, when an attempt has all it
//! needs, and when it has waited long enough. A fixed number of slots, each holding one open
//! attempt — identified by (episode, step, attempt, source), docs/ARCHITECTURE.md — and the
//! caller's per-attempt state `S` (partial results: the probe's p̂, rotated keys, the chunk's
//! digest…).
//!
//! Data flow: every valid frame is [`Join::file`]d under its attempt's key and one part (a bit
//! the caller assigns: a hidden layer, `k_vis`, `q_act`, `action`); the first frame of an
//! attempt opens a slot with the parts it needs and its deadline. The caller computes into the
//! slot's state as each part arrives and [`Join::close`]s the slot once it publishes the
//! result: when [`Join::complete`], when [`Join::expired`] (published with what it has and
//! `missing_input`), or when every slot is busy and a new attempt must evict the oldest. A
//! closed key is remembered, so a late or repeated frame is counted and can never open the
//! same attempt twice: every attempt gets one result. Nothing here allocates after
//! [`Join::new`].

use ipc_schemas::Source;

/// The join's parts (bit numbers).
pub mod part {
    /// `hidden` of the probe's layer (and of the SAFE head's, when they share it).
    pub const PROBE: u8 = 0;
    /// `hidden` of the SAFE head's layer, when it is another than the probe's.
    pub const SAFE: u8 = 1;
    pub const K_VIS: u8 = 2;
    pub const Q_ACT: u8 = 3;
    pub const ACTION: u8 = 4;
}

/// An attempt's identity (docs/ARCHITECTURE.md).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Key {
    pub episode: u64,
    pub step: u64,
    pub attempt: u32,
    pub source: Source,
}

/// Keys of closed attempts remembered to refuse their late frames: at 50 Hz with a few
/// attempts per step, several seconds.
pub const CLOSED_KEYS: usize = 512;

/// Steps behind the newest of a source's episode still accepted: older frames are refused as
/// late even when their key has left the closed ring (and the hole bitmap is this wide).
pub const STEP_WINDOW: u64 = 64;

/// What filing a frame did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Filed {
    /// The frame opened its attempt in this slot.
    Opened(usize),
    /// The frame joined its open attempt in this slot.
    Joined(usize),
    /// This part of the attempt had already arrived: ignored (the first copy counts).
    Duplicate(usize),
    /// The attempt was already closed (published), or its step is older than
    /// [`STEP_WINDOW`]: ignored.
    Late,
    /// Every slot is busy: publish and [`Join::close`] this slot (the attempt opened first),
    /// then file the frame again.
    Full(usize),
}

/// What the join has counted since it started.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct JoinCounters {
    pub opened: u64,
    pub completed: u64,
    pub expired: u64,
    pub evicted: u64,
    pub duplicates: u64,
    pub late: u64,
    /// Steps of the base VLA's sequence that never opened an attempt (a step that opens late
    /// takes its hole back). The stronger model answers only the steps it is asked for, so its
    /// sequence has no holes to count.
    pub holes: u64,
}

struct Slot<S> {
    key: Option<Key>,
    required: u32,
    arrived: u32,
    opened_ns: u64,
    deadline_ns: u64,
    state: S,
}

/// Where one source's step sequence stands, for late frames and holes.
#[derive(Clone, Copy, Default)]
struct Sequence {
    episode: Option<u64>,
    newest: u64,
    /// Bit i: step `newest - i` opened an attempt.
    seen: u64,
}

/// The join buffer; `S` is the caller's per-attempt state, reused from slot to slot.
pub struct Join<S> {
    slots: Vec<Slot<S>>,
    closed: Box<[Option<Key>; CLOSED_KEYS]>,
    closed_next: usize,
    sequences: [Sequence; 3],
    pub counters: JoinCounters,
}

/// How a slot was closed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Closed {
    Complete,
    Expired,
    Evicted,
}

impl<S> Join<S> {
    /// A join of `capacity` slots (at least 1), each with the state `make()` gives.
    pub fn new(capacity: usize, mut make: impl FnMut() -> S) -> Join<S> {
        let slots = (0..capacity.max(1))
            .map(|_| Slot {
                key: None,
                required: 0,
                arrived: 0,
                opened_ns: 0,
                deadline_ns: 0,
                state: make(),
            })
            .collect();
        Join {
            slots,
            closed: Box::new([None; CLOSED_KEYS]),
            closed_next: 0,
            sequences: [Sequence::default(); 3],
            counters: JoinCounters::default(),
        }
    }

    pub fn capacity(&self) -> usize {
        self.slots.len()
    }

    /// Files part `part` (0–31) of attempt `key` arriving at `now`. A new attempt needs the
    /// parts of `required` (bits) by `deadline_ns` (absolute, monotonic); both are ignored for
    /// an attempt already open. `part` is marked arrived only on `Opened` and `Joined`.
    pub fn file(&mut self, key: Key, part: u8, required: u32, deadline_ns: u64, now: u64) -> Filed {
        let bit = 1u32 << (part % 32);
        if let Some(i) = self.find(key) {
            let s = &mut self.slots[i];
            if s.arrived & bit != 0 {
                self.counters.duplicates += 1;
                return Filed::Duplicate(i);
            }
            s.arrived |= bit;
            return Filed::Joined(i);
        }
        if self.is_late(key) {
            self.counters.late += 1;
            return Filed::Late;
        }
        let Some(i) = self.slots.iter().position(|s| s.key.is_none()) else {
            return Filed::Full(self.oldest());
        };
        self.note_step(key);
        let s = &mut self.slots[i];
        s.key = Some(key);
        s.required = required;
        s.arrived = bit;
        s.opened_ns = now;
        s.deadline_ns = deadline_ns;
        self.counters.opened += 1;
        Filed::Opened(i)
    }

    fn find(&self, key: Key) -> Option<usize> {
        self.slots.iter().position(|s| s.key == Some(key))
    }

    fn oldest(&self) -> usize {
        let mut best = 0;
        for (i, s) in self.slots.iter().enumerate() {
            if s.opened_ns < self.slots[best].opened_ns {
                best = i;
            }
        }
        best
    }

    fn is_late(&self, key: Key) -> bool {
        if self.closed.contains(&Some(key)) {
            return true;
        }
        let q = &self.sequences[key.source as usize % 3];
        q.episode == Some(key.episode) && key.step.saturating_add(STEP_WINDOW) <= q.newest
    }

    fn note_step(&mut self, key: Key) {
        let q = &mut self.sequences[key.source as usize % 3];
        let base = key.source == Source::Base;
        if q.episode != Some(key.episode) {
            *q = Sequence {
                episode: Some(key.episode),
                newest: key.step,
                seen: 1,
            };
            return;
        }
        if key.step > q.newest {
            let gap = key.step - q.newest;
            if base {
                // Steps between the newest and this one have opened nothing (yet).
                self.counters.holes = self.counters.holes.saturating_add(gap - 1);
            }
            q.seen = if gap >= 64 { 0 } else { q.seen << gap };
            q.seen |= 1;
            q.newest = key.step;
        } else {
            // Within the window (`is_late` refused older steps), so the shift fits.
            let bit = 1u64.checked_shl((q.newest - key.step) as u32).unwrap_or(0);
            if bit != 0 && q.seen & bit == 0 {
                q.seen |= bit;
                if base {
                    self.counters.holes = self.counters.holes.saturating_sub(1);
                }
            }
        }
    }

    /// The key of slot `i`, if it is open.
    pub fn key(&self, i: usize) -> Option<Key> {
        self.slots.get(i).and_then(|s| s.key)
    }

    /// Whether slot `i`'s attempt has every part it needs.
    pub fn complete(&self, i: usize) -> bool {
        self.slots
            .get(i)
            .is_some_and(|s| s.key.is_some() && s.arrived & s.required == s.required)
    }

    /// Parts of slot `i` that arrived (bits).
    pub fn arrived(&self, i: usize) -> u32 {
        self.slots.get(i).map_or(0, |s| s.arrived)
    }

    /// Parts slot `i` still waits for (bits).
    pub fn missing(&self, i: usize) -> u32 {
        self.slots.get(i).map_or(0, |s| s.required & !s.arrived)
    }

    /// When slot `i` opened (the arrival of its first frame).
    pub fn opened_ns(&self, i: usize) -> u64 {
        self.slots.get(i).map_or(0, |s| s.opened_ns)
    }

    /// An open slot whose deadline has passed at `now`, if any: the earliest first, and of
    /// equal deadlines the earliest step (an expired attempt is judged with what it has and
    /// scores its step in the history, so ties go in step order, not in slot order).
    pub fn expired(&self, now: u64) -> Option<usize> {
        self.slots
            .iter()
            .enumerate()
            .filter_map(|(i, s)| {
                let k = s.key.filter(|_| s.deadline_ns <= now)?;
                Some(((s.deadline_ns, k.episode, k.step, k.attempt), i))
            })
            .min()
            .map(|(_, i)| i)
    }

    /// The earliest deadline of an open slot: when the caller must wake up at the latest.
    pub fn next_deadline(&self) -> Option<u64> {
        self.slots
            .iter()
            .filter(|s| s.key.is_some())
            .map(|s| s.deadline_ns)
            .min()
    }

    /// Number of open attempts.
    pub fn open(&self) -> usize {
        self.slots.iter().filter(|s| s.key.is_some()).count()
    }

    pub fn state(&self, i: usize) -> &S {
        &self.slots[i].state
    }

    pub fn state_mut(&mut self, i: usize) -> &mut S {
        &mut self.slots[i].state
    }

    /// Closes slot `i` once its result is published, remembering its key; `how` is counted.
    /// Closing a free slot does nothing.
    pub fn close(&mut self, i: usize, how: Closed) {
        let Some(s) = self.slots.get_mut(i) else {
            return;
        };
        let Some(key) = s.key.take() else {
            return;
        };
        s.arrived = 0;
        s.required = 0;
        self.closed[self.closed_next] = Some(key);
        self.closed_next = (self.closed_next + 1) % CLOSED_KEYS;
        match how {
            Closed::Complete => self.counters.completed += 1,
            Closed::Expired => self.counters.expired += 1,
            Closed::Evicted => self.counters.evicted += 1,
        }
    }
}

#[cfg(test)]
mod tests;
