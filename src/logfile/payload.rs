//! A logged frame's payload rebuilt from its tensors: the inverse of [`super::sections`]. The
//! log keeps each payload section as a named tensor; the header (logged whole) says where each
//! section lies, and the contract's payloads have no gaps, so placing every section at its
//! offset gives back the bytes that crossed shared memory. Replay feeds these to the monitor.

use ipc_schemas::*;

use super::codec::{Tensor, TensorView};

/// What [`assemble`] reads of a logged tensor: its name and its bytes.
pub trait Logged {
    fn name(&self) -> &[u8];
    fn bytes(&self) -> &[u8];
}

impl Logged for Tensor {
    fn name(&self) -> &[u8] {
        self.name.as_bytes()
    }
    fn bytes(&self) -> &[u8] {
        &self.data
    }
}

impl Logged for TensorView<'_> {
    fn name(&self) -> &[u8] {
        self.name
    }
    fn bytes(&self) -> &[u8] {
        self.data
    }
}

/// Why a payload cannot be rebuilt.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PayloadError {
    #[error("the {signal} header is {found} bytes, the contract's is {expected}")]
    HeaderSize {
        signal: &'static str,
        found: usize,
        expected: usize,
    },
    #[error("the {signal} frame was logged without its `{section}` tensor (a log recorded with `--tensors none`, `pooled` or outside a `window` keeps headers only)")]
    Missing {
        signal: &'static str,
        section: &'static str,
    },
    #[error(
        "the {signal} frame's `{section}` tensor has {found} bytes, its header says {expected}"
    )]
    Length {
        signal: &'static str,
        section: &'static str,
        found: usize,
        expected: u64,
    },
    #[error(
        "the {signal} frame's `{section}` section lies past any payload this machine can hold"
    )]
    Offset {
        signal: &'static str,
        section: &'static str,
    },
    #[error("the {signal} frame's `{section}` section ends at byte {end}, past the contract's payload limit of {limit} bytes (a frame that size was never sent)")]
    TooLarge {
        signal: &'static str,
        section: &'static str,
        end: u64,
        limit: u64,
    },
}

/// One section: tensor name, offset, length.
type Place = (&'static str, u64, u64);

fn read<H: bytemuck::Pod>(signal: Signal, header: &[u8]) -> Result<H, PayloadError> {
    bytemuck::try_pod_read_unaligned(header).map_err(|_| PayloadError::HeaderSize {
        signal: signal.as_str(),
        found: header.len(),
        expected: core::mem::size_of::<H>(),
    })
}

/// Where the header puts each section; a section of a tensor laid at offset 0 whose length
/// only the tensor knows (`hidden`, `command`, …) has length `u64::MAX`.
fn places(signal: Signal, header: &[u8]) -> Result<Vec<Place>, PayloadError> {
    const WHOLE: u64 = u64::MAX;
    Ok(match signal {
        Signal::Hidden => vec![("hidden", 0, WHOLE)],
        Signal::KVis => {
            let h: KVisHeader = read(signal, header)?;
            vec![
                ("k", h.k_offset, h.k_bytes),
                ("positions", h.pos_offset, h.pos_bytes),
            ]
        }
        Signal::QAct => {
            let h: QActHeader = read(signal, header)?;
            vec![
                ("q", h.q_offset, h.q_bytes),
                ("positions", h.pos_offset, h.pos_bytes),
                ("lse", h.lse_offset, h.lse_bytes),
            ]
        }
        Signal::Action => {
            let h: ActionHeader = read(signal, header)?;
            vec![
                ("actions", h.actions_offset, h.actions_bytes),
                ("entropy", h.entropy_offset, h.entropy_bytes),
            ]
        }
        Signal::Context => {
            let h: ContextHeader = read(signal, header)?;
            vec![("masks", h.mask_offset, h.mask_bytes)]
        }
        Signal::Command => vec![("chunk", 0, WHOLE)],
        Signal::Trace => vec![("trace", 0, WHOLE)],
        Signal::Stats => vec![("histograms", 0, WHOLE)],
        _ => Vec::new(),
    })
}

/// Rebuilds the payload of a `signal` frame from its logged header and tensors into `out`
/// (cleared first). Sections the header gives no bytes need no tensor; a `hidden` frame
/// logged without its tensor is an error, as is any other section it names and the log lacks.
/// `attention_map` frames (vigil's own output) are not rebuilt.
pub fn assemble<T: Logged>(
    signal: Signal,
    header: &[u8],
    tensors: &[T],
    out: &mut Vec<u8>,
) -> Result<(), PayloadError> {
    out.clear();
    let mut sections = Vec::new();
    for (section, offset, len) in places(signal, header)? {
        let t = tensors.iter().find(|t| t.name() == section.as_bytes());
        let Some(t) = t else {
            if len == 0 || (len == u64::MAX && !tensors_expected(signal)) {
                continue;
            }
            return Err(PayloadError::Missing {
                signal: signal.as_str(),
                section,
            });
        };
        let data = t.bytes();
        if len != u64::MAX && data.len() as u64 != len {
            return Err(PayloadError::Length {
                signal: signal.as_str(),
                section,
                found: data.len(),
                expected: len,
            });
        }
        let at = usize::try_from(offset)
            .ok()
            .filter(|o| o.checked_add(data.len()).is_some())
            .ok_or(PayloadError::Offset {
                signal: signal.as_str(),
                section,
            })?;
        // The header's offset is the log's word: bounded before anything is reserved, or a
        // damaged one would have the reader allocate (and zero) whatever it names.
        let end = (at + data.len()) as u64;
        let limit = Limits::default().max_payload_bytes;
        if end > limit {
            return Err(PayloadError::TooLarge {
                signal: signal.as_str(),
                section,
                end,
                limit,
            });
        }
        sections.push((at, data));
    }
    // Each byte written once: a section that starts at the end (the contract lays them out in
    // this order, without gaps) is appended, and only a gap is zero-filled.
    out.reserve(
        sections
            .iter()
            .map(|(at, d)| at + d.len())
            .max()
            .unwrap_or(0),
    );
    for (at, data) in sections {
        if at >= out.len() {
            out.resize(at, 0);
            out.extend_from_slice(data);
        } else {
            if out.len() < at + data.len() {
                out.resize(at + data.len(), 0);
            }
            out[at..at + data.len()].copy_from_slice(data);
        }
    }
    Ok(())
}

/// Whether a frame of `signal` always has a payload (an empty `command` or `stats` is valid).
fn tensors_expected(signal: Signal) -> bool {
    matches!(signal, Signal::Hidden)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::logfile::codec::{decode_tensor, encode_tensor};
    use crate::logfile::sections::frame_tensors;

    /// Every example frame of the contract: its sections, logged as tensors and rebuilt, are
    /// the payload that was sent, byte for byte.
    #[test]
    fn every_example_frame_round_trips_through_its_logged_tensors() {
        let limits = validate::Limits::default();
        let mut checked = 0;
        for &signal in Signal::ALL {
            if signal == Signal::AttentionMap {
                continue;
            }
            for source in [Source::Base, Source::Strong] {
                let f = crate::examples::example(signal, source, 7);
                let Ok(sections) =
                    frame_tensors(signal, &f.header, &f.payload, &limits, Some(source))
                else {
                    continue;
                };
                let mut logged = Vec::new();
                for t in sections.iter() {
                    let mut buf = Vec::new();
                    encode_tensor(2, t, &mut buf);
                    // encode_tensor writes the field key and length first.
                    let body = &buf[buf.len() - tensor_len(&buf)..];
                    logged.push(decode_tensor(body).expect("decode"));
                }
                let mut out = vec![0xAA; 3];
                assemble(signal, &f.header, &logged, &mut out).expect("assemble");
                assert_eq!(out, f.payload, "{signal:?} {source:?}");
                checked += 1;
            }
        }
        assert!(checked >= 10, "{checked} signals checked");
    }

    /// The length of the message after a field key and its varint length prefix.
    fn tensor_len(buf: &[u8]) -> usize {
        let mut i = 1;
        let (mut len, mut shift) = (0usize, 0);
        loop {
            let b = buf[i];
            len |= usize::from(b & 0x7f) << shift;
            i += 1;
            if b & 0x80 == 0 {
                return len;
            }
            shift += 7;
        }
    }

    #[test]
    fn a_frame_logged_without_its_tensors_says_so() {
        let f = crate::examples::example(Signal::KVis, Source::Base, 1);
        let err =
            assemble::<Tensor>(Signal::KVis, &f.header, &[], &mut Vec::new()).expect_err("missing");
        assert!(
            matches!(err, PayloadError::Missing { section: "k", .. }),
            "{err}"
        );
        let f = crate::examples::example(Signal::Hidden, Source::Base, 1);
        let err = assemble::<Tensor>(Signal::Hidden, &f.header, &[], &mut Vec::new())
            .expect_err("missing");
        assert!(err.to_string().contains("--tensors none"), "{err}");
        let short = Tensor {
            name: "hidden".into(),
            data: vec![0; 3],
            ..Default::default()
        };
        assert!(assemble(Signal::Hidden, &f.header, &[short], &mut Vec::new()).is_ok());
        let err =
            assemble::<Tensor>(Signal::KVis, &[0u8; 5], &[], &mut Vec::new()).expect_err("size");
        assert!(
            matches!(err, PayloadError::HeaderSize { found: 5, .. }),
            "{err}"
        );
    }

    /// A damaged or hostile header can name any offset: the reader refuses one past the
    /// contract's payload limit before reserving anything (it reserved and zero-filled up to
    /// the offset, 64 GB here).
    #[test]
    fn a_section_past_the_payload_limit_is_refused_before_anything_is_reserved() {
        let f = crate::examples::example(Signal::KVis, Source::Base, 1);
        let mut h: KVisHeader = bytemuck::pod_read_unaligned(&f.header);
        let k = Tensor {
            name: "k".into(),
            data: vec![0; h.k_bytes as usize],
            ..Default::default()
        };
        h.k_offset = 1 << 36;
        let mut out = Vec::new();
        let err =
            assemble(Signal::KVis, bytemuck::bytes_of(&h), &[k], &mut out).expect_err("too large");
        assert!(
            matches!(err, PayloadError::TooLarge { section: "k", .. }),
            "{err}"
        );
        assert!(err.to_string().contains("payload limit"), "{err}");
        assert_eq!(out.capacity(), 0, "nothing reserved");
    }
}
