//! Frames as bytes: what a process read from shared memory or a log, before its header is a
//! typed value. The sidecar and replay hand frames to the monitor through here, so both read
//! headers the same way.

use ipc_schemas::*;

use super::{Frame, Monitor, ResultSink};
use crate::clock::Clock;

impl<C: Clock> Monitor<C> {
    /// Files one frame given as the bytes that crossed shared memory (or a log): the header
    /// is read by value (a header of the wrong size is rejected as `header_size`), a signal
    /// the monitor does not read is counted as `unused`.
    pub fn raw_frame(&mut self, signal: Signal, h: &[u8], p: &[u8], sink: &mut dyn ResultSink) {
        fn read<H: bytemuck::Pod>(bytes: &[u8]) -> Option<H> {
            bytemuck::try_pod_read_unaligned(bytes).ok()
        }
        macro_rules! go {
            ($H:ty, $v:ident) => {
                match read::<$H>(h) {
                    Some(x) => self.frame(Frame::$v(&x, p), sink),
                    None => self.counters.reject("header_size"),
                }
            };
        }
        match signal {
            Signal::Hidden => go!(HiddenHeader, Hidden),
            Signal::KVis => go!(KVisHeader, KVis),
            Signal::QAct => go!(QActHeader, QAct),
            Signal::Action => go!(ActionHeader, Action),
            Signal::Context => go!(ContextHeader, Context),
            Signal::RobotState => go!(RobotStateHeader, RobotState),
            Signal::Decision => go!(DecisionHeader, Decision),
            _ => self.counters.unused += 1,
        }
    }
}
