//! Per-service tallies for `vigil inspect`: frames, rate, payload sizes, the last header, and
//! rejections by reason after validating every frame as a receiver would (without a model to
//! compare `model_id` with).

use std::collections::BTreeMap;

use ipc_schemas::validate::validate_raw;
use ipc_schemas::{Expect, Limits, Signal, Source};

/// Frames seen on one service.
#[derive(Clone, Debug, Default)]
pub struct Tally {
    pub frames: u64,
    pub rejected: BTreeMap<&'static str, u64>,
    pub payload_last: usize,
    pub payload_total: u64,
    pub first_ns: Option<u64>,
    pub last_ns: Option<u64>,
    pub last_header: Vec<u8>,
}

impl Tally {
    /// Counts one frame received at `now_ns`, validating it as a receiver of `signal` from
    /// `source` would.
    pub fn add(
        &mut self,
        signal: Signal,
        source: Option<Source>,
        header: &[u8],
        payload: &[u8],
        now_ns: u64,
    ) {
        self.frames += 1;
        self.payload_last = payload.len();
        self.payload_total += payload.len() as u64;
        self.first_ns.get_or_insert(now_ns);
        self.last_ns = Some(now_ns);
        self.last_header.clear();
        self.last_header.extend_from_slice(header);
        let expect = Expect {
            source,
            model_id: None,
        };
        if let Err(e) = validate_raw(signal, header, payload, &Limits::default(), &expect) {
            *self.rejected.entry(e.kind()).or_default() += 1;
        }
    }

    /// Frames per second between the first and the last frame (from three frames on: two
    /// frames may be a kept history sample and its successor, microseconds apart).
    pub fn rate_hz(&self) -> Option<f64> {
        match (self.first_ns, self.last_ns) {
            (Some(a), Some(b)) if b > a && self.frames > 2 => {
                Some((self.frames - 1) as f64 * 1e9 / (b - a) as f64)
            }
            _ => None,
        }
    }

    pub fn payload_mean(&self) -> Option<f64> {
        (self.frames > 0).then(|| self.payload_total as f64 / self.frames as f64)
    }
}
