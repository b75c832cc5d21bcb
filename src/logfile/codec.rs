//! Protobuf wire codec of frames: a header's `#[repr(C)]` bytes ⇄ its protobuf message, and a
//! frame's payload ⇄ named tensors.
//!
//! The codec walks the field plans of [`ipc_schemas::proto`] (the same table the `.proto` file
//! is rendered from), so a header is written field by field without a hand-written twin per
//! struct, and decoding gives back the exact bytes that crossed shared memory (a test proves it
//! for every signal). The payload's tensors come from [`frame_tensors`] (in `sections.rs`);
//! the writer encodes into a reused buffer and allocates nothing per frame. A reader decodes a
//! frame's tensors owned ([`Codec::decode_frame`]) or borrowed from the message
//! ([`Codec::decode_frame_view`]: replay copies each tensor once, into the payload it rebuilds).

use ipc_schemas::proto::{plans, FieldPlan, Kind, Scalar, StructPlan, Unmapped};
use ipc_schemas::Signal;

pub use super::sections::{frame_tensors, TensorRef, Tensors};
use prost::encoding::{
    decode_key, decode_varint, encode_key, encode_varint, encoded_len_varint, key_len, WireType,
};

/// Why a message could not be decoded.
#[derive(Debug, thiserror::Error)]
pub enum CodecError {
    #[error("malformed protobuf in {message}: {why}")]
    Malformed { message: &'static str, why: String },
    #[error("{message}.{field}: {got} entries, the struct holds {max}")]
    TooMany {
        message: &'static str,
        field: &'static str,
        got: usize,
        max: usize,
    },
    #[error("frame message has no header")]
    NoHeader,
    #[error("{signal} header of {got} bytes, the contract's is {expected}")]
    HeaderSize {
        signal: &'static str,
        expected: usize,
        got: usize,
    },
    #[error(transparent)]
    Unmapped(#[from] Unmapped),
}

impl From<prost::DecodeError> for CodecError {
    fn from(e: prost::DecodeError) -> Self {
        CodecError::Malformed {
            message: "frame",
            why: e.to_string(),
        }
    }
}

/// Encoder and decoder of every contract struct, built once from the plans.
#[derive(Debug, Clone)]
pub struct Codec {
    plans: Vec<StructPlan>,
    headers: Vec<(Signal, usize)>,
}

const LEN: WireType = WireType::LengthDelimited;

fn scalar_bits(s: Scalar, b: &[u8]) -> u64 {
    let mut w = [0u8; 8];
    w[..s.size()].copy_from_slice(&b[..s.size()]);
    let raw = u64::from_le_bytes(w);
    match s {
        // proto int32 is the sign-extended 64-bit varint.
        Scalar::I32 => i64::from(raw as u32 as i32) as u64,
        _ => raw,
    }
}

fn scalar_wire(s: Scalar) -> WireType {
    match s {
        Scalar::F32 => WireType::ThirtyTwoBit,
        Scalar::F64 => WireType::SixtyFourBit,
        _ => WireType::Varint,
    }
}

fn scalar_len(s: Scalar, v: u64) -> usize {
    match s {
        Scalar::F32 => 4,
        Scalar::F64 => 8,
        _ => encoded_len_varint(v),
    }
}

fn put_scalar(s: Scalar, v: u64, out: &mut Vec<u8>) {
    match s {
        Scalar::F32 => out.extend_from_slice(&(v as u32).to_le_bytes()),
        Scalar::F64 => out.extend_from_slice(&v.to_le_bytes()),
        _ => encode_varint(v, out),
    }
}

impl Codec {
    pub fn new() -> Result<Codec, CodecError> {
        let plans = plans()?;
        let headers = Signal::ALL
            .iter()
            .filter_map(|&s| {
                let name = ipc_schemas::proto::header_struct(s);
                plans.iter().position(|p| p.name == name).map(|i| (s, i))
            })
            .collect();
        Ok(Codec { plans, headers })
    }

    fn header_plan(&self, signal: Signal) -> &StructPlan {
        let i = self
            .headers
            .iter()
            .find(|(s, _)| *s == signal)
            .map_or(0, |(_, i)| *i);
        &self.plans[i]
    }

    fn packed_len(s: Scalar, n: usize, b: &[u8]) -> usize {
        match s {
            Scalar::F32 | Scalar::F64 => n * s.size(),
            _ => (0..n)
                .map(|i| encoded_len_varint(scalar_bits(s, &b[i * s.size()..])))
                .sum(),
        }
    }

    fn struct_len(&self, p: &StructPlan, b: &[u8]) -> usize {
        p.fields
            .iter()
            .map(|f| self.field_len(f, &b[f.offset..]))
            .sum()
    }

    fn field_len(&self, f: &FieldPlan, b: &[u8]) -> usize {
        let k = key_len(f.number);
        match f.kind {
            Kind::Scalar(s) => {
                let v = scalar_bits(s, b);
                if v == 0 {
                    0
                } else {
                    k + scalar_len(s, v)
                }
            }
            Kind::Packed(s, n) => {
                let l = Self::packed_len(s, n, b);
                k + encoded_len_varint(l as u64) + l
            }
            Kind::Bytes(n) => k + encoded_len_varint(n as u64) + n,
            Kind::Message { plan, count, .. } => {
                let p = &self.plans[plan];
                (0..count)
                    .map(|i| {
                        let l = self.struct_len(p, &b[i * p.size..]);
                        k + encoded_len_varint(l as u64) + l
                    })
                    .sum()
            }
        }
    }

    fn write_struct(&self, p: &StructPlan, b: &[u8], out: &mut Vec<u8>) {
        for f in &p.fields {
            let b = &b[f.offset..];
            match f.kind {
                Kind::Scalar(s) => {
                    let v = scalar_bits(s, b);
                    if v != 0 {
                        encode_key(f.number, scalar_wire(s), out);
                        put_scalar(s, v, out);
                    }
                }
                Kind::Packed(s, n) => {
                    encode_key(f.number, LEN, out);
                    encode_varint(Self::packed_len(s, n, b) as u64, out);
                    for i in 0..n {
                        put_scalar(s, scalar_bits(s, &b[i * s.size()..]), out);
                    }
                }
                Kind::Bytes(n) => {
                    encode_key(f.number, LEN, out);
                    encode_varint(n as u64, out);
                    out.extend_from_slice(&b[..n]);
                }
                Kind::Message { plan, count, .. } => {
                    let p = &self.plans[plan];
                    for i in 0..count {
                        let sub = &b[i * p.size..];
                        encode_key(f.number, LEN, out);
                        encode_varint(self.struct_len(p, sub) as u64, out);
                        self.write_struct(p, sub, out);
                    }
                }
            }
        }
    }

    /// Appends the frame message of `signal` (header as field 1, tensors as field 2) to `out`.
    /// A header that is not exactly the signal's size is an error and appends nothing.
    pub fn encode_frame(
        &self,
        signal: Signal,
        header: &[u8],
        tensors: &Tensors,
        out: &mut Vec<u8>,
    ) -> Result<(), CodecError> {
        self.encode_header_field(1, signal, header, out)?;
        for t in tensors.iter() {
            encode_tensor(2, t, out);
        }
        Ok(())
    }

    /// Appends a header message alone (as a nested message of field `number`) to `out`; a
    /// header of the wrong size is an error and appends nothing.
    pub fn encode_header_field(
        &self,
        number: u32,
        signal: Signal,
        header: &[u8],
        out: &mut Vec<u8>,
    ) -> Result<(), CodecError> {
        let p = self.header_plan(signal);
        if header.len() != p.size {
            return Err(CodecError::HeaderSize {
                signal: signal.as_str(),
                expected: p.size,
                got: header.len(),
            });
        }
        encode_key(number, LEN, out);
        encode_varint(self.struct_len(p, header) as u64, out);
        self.write_struct(p, header, out);
        Ok(())
    }

    fn read_struct(
        &self,
        p: &StructPlan,
        mut buf: &[u8],
        out: &mut [u8],
    ) -> Result<(), CodecError> {
        let malformed = |why: String| CodecError::Malformed {
            message: p.name,
            why,
        };
        let mut seen = [0usize; 64];
        while !buf.is_empty() {
            let (number, wire) = decode_key(&mut buf)?;
            let Some((fi, f)) = p
                .fields
                .iter()
                .enumerate()
                .find(|(_, f)| f.number == number)
            else {
                skip(wire, &mut buf)?;
                continue;
            };
            let dst = &mut out[f.offset..];
            let idx = &mut seen[fi.min(63)];
            match f.kind {
                Kind::Scalar(s) => {
                    let v = read_scalar(s, wire, &mut buf)
                        .ok_or_else(|| malformed(format!("{}: wire type {wire:?}", f.name)))?;
                    dst[..s.size()].copy_from_slice(&v.to_le_bytes()[..s.size()]);
                }
                Kind::Packed(s, n) => {
                    let mut one = |v: u64, idx: &mut usize| -> Result<(), CodecError> {
                        if *idx >= n {
                            return Err(CodecError::TooMany {
                                message: p.name,
                                field: f.name,
                                got: *idx + 1,
                                max: n,
                            });
                        }
                        dst[*idx * s.size()..][..s.size()]
                            .copy_from_slice(&v.to_le_bytes()[..s.size()]);
                        *idx += 1;
                        Ok(())
                    };
                    if wire == LEN {
                        let mut sub = take_len(&mut buf).map_err(|w| malformed(w.to_string()))?;
                        while !sub.is_empty() {
                            let v = read_scalar(s, scalar_wire(s), &mut sub)
                                .ok_or_else(|| malformed(format!("{}: truncated", f.name)))?;
                            one(v, idx)?;
                        }
                    } else {
                        let v = read_scalar(s, wire, &mut buf)
                            .ok_or_else(|| malformed(format!("{}: wire type {wire:?}", f.name)))?;
                        one(v, idx)?;
                    }
                }
                Kind::Bytes(n) => {
                    let sub = take_len(&mut buf).map_err(|w| malformed(w.to_string()))?;
                    if sub.len() > n {
                        return Err(CodecError::TooMany {
                            message: p.name,
                            field: f.name,
                            got: sub.len(),
                            max: n,
                        });
                    }
                    dst[..sub.len()].copy_from_slice(sub);
                }
                Kind::Message { plan, count, .. } => {
                    if wire != LEN {
                        return Err(malformed(format!("{}: wire type {wire:?}", f.name)));
                    }
                    let sub = take_len(&mut buf).map_err(|w| malformed(w.to_string()))?;
                    if *idx >= count {
                        return Err(CodecError::TooMany {
                            message: p.name,
                            field: f.name,
                            got: *idx + 1,
                            max: count,
                        });
                    }
                    let sp = &self.plans[plan];
                    self.read_struct(sp, sub, &mut dst[*idx * sp.size..][..sp.size])?;
                    *idx += 1;
                }
            }
        }
        Ok(())
    }

    /// Decodes a frame message of `signal` into the header's exact bytes and its tensors.
    pub fn decode_frame(&self, signal: Signal, buf: &[u8]) -> Result<Frame, CodecError> {
        let f = self.decode_frame_view(signal, buf)?;
        Ok(Frame {
            signal,
            header: f.header,
            tensors: f.tensors.iter().map(TensorView::to_tensor).collect(),
        })
    }

    /// [`Self::decode_frame`] with every tensor's bytes borrowed from `buf`: what replay uses,
    /// so a 4 MB `k_vis` is copied once, into the payload it rebuilds, not twice.
    pub fn decode_frame_view<'a>(
        &self,
        signal: Signal,
        mut buf: &'a [u8],
    ) -> Result<Frame<TensorView<'a>>, CodecError> {
        let p = self.header_plan(signal);
        let mut header = vec![0u8; p.size];
        let mut tensors = Vec::new();
        let mut has_header = false;
        while !buf.is_empty() {
            let (number, wire) = decode_key(&mut buf)?;
            match (number, wire) {
                (1, LEN) => {
                    let sub = take_len(&mut buf).map_err(bad_frame)?;
                    self.read_struct(p, sub, &mut header)?;
                    has_header = true;
                }
                (2, LEN) => {
                    let sub = take_len(&mut buf).map_err(bad_frame)?;
                    tensors.push(decode_tensor_view(sub)?);
                }
                _ => skip(wire, &mut buf)?,
            }
        }
        if !has_header {
            return Err(CodecError::NoHeader);
        }
        Ok(Frame {
            signal,
            header,
            tensors,
        })
    }

    /// The header of a frame message of `signal`, its tensors skipped undecoded (a reader that
    /// needs only headers — calibration, counts — does not pay for megabytes of `k_vis`).
    pub fn decode_frame_header(
        &self,
        signal: Signal,
        mut buf: &[u8],
    ) -> Result<Vec<u8>, CodecError> {
        while !buf.is_empty() {
            let (number, wire) = decode_key(&mut buf)?;
            if (number, wire) == (1, LEN) {
                let sub = take_len(&mut buf).map_err(bad_frame)?;
                return self.decode_header(signal, sub);
            }
            skip(wire, &mut buf)?;
        }
        Err(CodecError::NoHeader)
    }

    /// Decodes a header message alone (the bytes of a nested header field).
    pub fn decode_header(&self, signal: Signal, buf: &[u8]) -> Result<Vec<u8>, CodecError> {
        let p = self.header_plan(signal);
        let mut header = vec![0u8; p.size];
        self.read_struct(p, buf, &mut header)?;
        Ok(header)
    }
}

fn bad_frame(why: &'static str) -> CodecError {
    CodecError::Malformed {
        message: "frame",
        why: why.to_string(),
    }
}

/// A decoded frame: the header exactly as it crossed shared memory, and its tensors (owned,
/// or [`TensorView`]s borrowed from the message).
#[derive(Debug, Clone, PartialEq)]
pub struct Frame<T = Tensor> {
    pub signal: Signal,
    pub header: Vec<u8>,
    pub tensors: Vec<T>,
}

/// An owned tensor.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Tensor {
    pub name: String,
    pub dtype: String,
    pub shape: Vec<u64>,
    pub data: Vec<u8>,
}

/// Appends `t` as a `vigil.v1.Tensor` in field `number`.
pub fn encode_tensor(number: u32, t: &TensorRef, out: &mut Vec<u8>) {
    let shape = &t.shape[..t.rank];
    let shape_len: usize = shape.iter().map(|&d| encoded_len_varint(d)).sum();
    let len = 1
        + encoded_len_varint(t.name.len() as u64)
        + t.name.len()
        + 1
        + encoded_len_varint(t.dtype.len() as u64)
        + t.dtype.len()
        + 1
        + encoded_len_varint(shape_len as u64)
        + shape_len
        + 1
        + encoded_len_varint(t.data.len() as u64)
        + t.data.len();
    encode_key(number, LEN, out);
    encode_varint(len as u64, out);
    for (n, s) in [(1, t.name.as_bytes()), (2, t.dtype.as_bytes())] {
        encode_key(n, LEN, out);
        encode_varint(s.len() as u64, out);
        out.extend_from_slice(s);
    }
    encode_key(3, LEN, out);
    encode_varint(shape_len as u64, out);
    for &d in shape {
        encode_varint(d, out);
    }
    encode_key(4, LEN, out);
    encode_varint(t.data.len() as u64, out);
    out.extend_from_slice(t.data);
}

/// Decodes a `vigil.v1.Tensor` message.
pub fn decode_tensor(buf: &[u8]) -> Result<Tensor, CodecError> {
    decode_tensor_view(buf).map(|t| t.to_tensor())
}

/// A `vigil.v1.Tensor` whose name, dtype and bytes are borrowed from the message.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TensorView<'a> {
    pub name: &'a [u8],
    pub dtype: &'a [u8],
    pub shape: Vec<u64>,
    pub data: &'a [u8],
}

impl TensorView<'_> {
    pub fn to_tensor(&self) -> Tensor {
        let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
        Tensor {
            name: text(self.name),
            dtype: text(self.dtype),
            shape: self.shape.clone(),
            data: self.data.to_vec(),
        }
    }
}

/// Decodes a `vigil.v1.Tensor` in place.
pub fn decode_tensor_view(mut buf: &[u8]) -> Result<TensorView<'_>, CodecError> {
    let mut t = TensorView::default();
    while !buf.is_empty() {
        let (number, wire) = decode_key(&mut buf)?;
        match (number, wire) {
            (1, LEN) => t.name = take_len(&mut buf).map_err(bad_frame)?,
            (2, LEN) => t.dtype = take_len(&mut buf).map_err(bad_frame)?,
            (3, LEN) => {
                let mut sub = take_len(&mut buf).map_err(bad_frame)?;
                while !sub.is_empty() {
                    t.shape.push(decode_varint(&mut sub)?);
                }
            }
            (3, WireType::Varint) => t.shape.push(decode_varint(&mut buf)?),
            (4, LEN) => t.data = take_len(&mut buf).map_err(bad_frame)?,
            _ => skip(wire, &mut buf)?,
        }
    }
    Ok(t)
}

fn take_len<'a>(buf: &mut &'a [u8]) -> Result<&'a [u8], &'static str> {
    let n = decode_varint(buf).map_err(|_| "bad length")?;
    let n = usize::try_from(n).map_err(|_| "length overflows")?;
    if n > buf.len() {
        return Err("length runs past the message");
    }
    let (head, tail) = buf.split_at(n);
    *buf = tail;
    Ok(head)
}

fn read_scalar(s: Scalar, wire: WireType, buf: &mut &[u8]) -> Option<u64> {
    if wire != scalar_wire(s) {
        return None;
    }
    match s {
        Scalar::F32 | Scalar::F64 => {
            let n = s.size();
            let b = buf.get(..n)?;
            let mut w = [0u8; 8];
            w[..n].copy_from_slice(b);
            *buf = &buf[n..];
            Some(u64::from_le_bytes(w))
        }
        _ => decode_varint(buf).ok(),
    }
}

fn skip(wire: WireType, buf: &mut &[u8]) -> Result<(), CodecError> {
    let n = match wire {
        WireType::Varint => {
            decode_varint(buf)?;
            0
        }
        WireType::ThirtyTwoBit => 4,
        WireType::SixtyFourBit => 8,
        WireType::LengthDelimited => {
            take_len(buf).map_err(bad_frame)?;
            0
        }
        _ => return Err(bad_frame("group wire types are not supported")),
    };
    if n > buf.len() {
        return Err(bad_frame("field runs past the message"));
    }
    *buf = &buf[n..];
    Ok(())
}
