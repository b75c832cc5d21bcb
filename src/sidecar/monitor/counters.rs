//! What the monitor counts: frames, faults by kind (rejected frames by their validation
//! reason, and the monitor's own: missing context, a head that failed, a target out of view),
//! and results by how they ended. Each fault kind keeps what its latest occurrence said (the
//! validation error, or the kind's text from [`crate::sidecar::fault`]), so the process can log
//! the reason beside the count. Fixed-size, so counting never allocates.

use ipc_schemas::{FrameError, MonitorHeader, Reason, Trigger, Validity};
use serde::ser::{Serialize, SerializeMap, Serializer};

use crate::sidecar::fault;
use crate::sidecar::result::Ending;

/// Distinct fault kinds kept; a further kind is counted under `other`.
const KINDS: usize = 48;

/// What a fault's latest occurrence said.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Note {
    /// The kind's text ([`fault::text`]).
    Text(&'static str),
    /// The validation error, with its field and values.
    Frame(FrameError),
}

impl std::fmt::Display for Note {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Note::Text(t) => f.write_str(t),
            Note::Frame(e) => match fault::text(e.kind()) {
                Some(t) => write!(f, "{e} ({t})"),
                None => write!(f, "{e}"),
            },
        }
    }
}

/// Faults by kind: the validation reasons of `FrameError::kind` and the monitor's own.
#[derive(Clone, Copy, Debug)]
pub struct Faults {
    kinds: [(&'static str, u64, Note); KINDS],
    len: usize,
    other: u64,
}

impl Default for Faults {
    fn default() -> Self {
        Faults {
            kinds: [("", 0, Note::Text("")); KINDS],
            len: 0,
            other: 0,
        }
    }
}

impl Faults {
    /// Counts `kind` with what its occurrence said.
    pub fn count_with(&mut self, kind: &'static str, note: Note) {
        if let Some(k) = self.kinds[..self.len].iter_mut().find(|k| k.0 == kind) {
            (k.1, k.2) = (k.1 + 1, note);
        } else if self.len < KINDS {
            self.kinds[self.len] = (kind, 1, note);
            self.len += 1;
        } else {
            self.other += 1;
        }
    }

    /// Counts one of the monitor's own kinds (its text from [`fault::text`]).
    pub fn count(&mut self, kind: &'static str) {
        let text = fault::text(kind);
        debug_assert!(
            text.is_some(),
            "fault kind {kind:?} has no text in sidecar::fault"
        );
        self.count_with(kind, Note::Text(text.unwrap_or("")));
    }

    /// The count of `kind`.
    pub fn get(&self, kind: &str) -> u64 {
        self.kinds[..self.len]
            .iter()
            .find(|k| k.0 == kind)
            .map_or(0, |k| k.1)
    }

    pub fn total(&self) -> u64 {
        self.kinds[..self.len].iter().map(|k| k.1).sum::<u64>() + self.other
    }

    /// (kind, count) of every kind counted so far.
    pub fn iter(&self) -> impl Iterator<Item = (&'static str, u64)> + '_ {
        self.kinds[..self.len].iter().map(|k| (k.0, k.1))
    }

    /// (kind, count, what its latest occurrence said).
    pub fn notes(&self) -> impl Iterator<Item = (&'static str, u64, Note)> + '_ {
        self.kinds[..self.len].iter().copied()
    }
}

impl Serialize for Faults {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.len + 1))?;
        for (k, v) in self.iter() {
            m.serialize_entry(k, &v)?;
        }
        if self.other > 0 {
            m.serialize_entry("other", &self.other)?;
        }
        m.end()
    }
}

/// The monitor's counters.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct MonitorCounts {
    pub frames: u64,
    /// Frames of layers no model reads.
    pub unused: u64,
    pub faults: Faults,
    pub results: u64,
    /// Results with d_t and c_t valid, no trigger and no reason but a note: what the router
    /// may call safe.
    pub clean: u64,
    pub missing_input: u64,
    pub deadline_missed: u64,
    pub triggered: u64,
}

impl MonitorCounts {
    pub fn reject(&mut self, kind: &'static str) {
        self.faults.count(kind);
    }

    /// A frame the contract's validation refused.
    pub fn reject_frame(&mut self, e: &FrameError) {
        self.faults.count_with(e.kind(), Note::Frame(*e));
    }

    pub fn result(&mut self, m: &MonitorHeader, end: Ending) {
        self.results += 1;
        if m.reasons & Reason::MISSING_INPUT != 0 {
            self.missing_input += 1;
        }
        if end.deadline {
            self.deadline_missed += 1;
        }
        if m.triggers & (Trigger::DISTANCE | Trigger::ATTENTION | Trigger::SAFE) != 0 {
            self.triggered += 1;
        }
        let scored = Validity::DISTANCE | Validity::ATTENTION;
        let notes = Reason::FEATURES_FALLBACK | Reason::MOVING_AWAY;
        if m.valid & scored == scored && m.reasons & !notes == 0 && m.triggers == 0 {
            self.clean += 1;
        }
    }
}
