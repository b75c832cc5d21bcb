//! What the monitor counts: frames, faults by kind (rejected frames by their validation
//! reason, and the monitor's own: missing context, a head that failed, a target out of view),
//! and results by how they ended. Fixed-size, so counting never allocates.

use ipc_schemas::{MonitorHeader, Reason, Trigger, Validity};
use serde::ser::{Serialize, SerializeMap, Serializer};

use crate::sidecar::result::Ending;

/// Distinct fault kinds kept; a further kind is counted under `other`.
const KINDS: usize = 32;

/// Faults by kind: the validation reasons of `FrameError::kind` and the monitor's own.
#[derive(Clone, Copy, Debug)]
pub struct Faults {
    kinds: [(&'static str, u64); KINDS],
    len: usize,
    other: u64,
}

impl Default for Faults {
    fn default() -> Self {
        Faults {
            kinds: [("", 0); KINDS],
            len: 0,
            other: 0,
        }
    }
}

impl Faults {
    pub fn count(&mut self, kind: &'static str) {
        if let Some(k) = self.kinds[..self.len].iter_mut().find(|k| k.0 == kind) {
            k.1 += 1;
        } else if self.len < KINDS {
            self.kinds[self.len] = (kind, 1);
            self.len += 1;
        } else {
            self.other += 1;
        }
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

    pub fn iter(&self) -> impl Iterator<Item = (&'static str, u64)> + '_ {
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
pub struct Counters {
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

impl Counters {
    pub fn reject(&mut self, kind: &'static str) {
        self.faults.count(kind);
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
