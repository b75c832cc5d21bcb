//! The contract rendered as protobuf, for vigil's MCAP logs.
//!
//! Every contract struct becomes a protobuf message with one field per struct field, numbered
//! in declaration order from 1, and every signal a `<Name>Frame` message holding its header and
//! the payload's tensors. [`plans`] maps each struct field to its wire form (the table a codec
//! walks) and [`render`] writes the `.proto` file from the same table, so the file, the
//! encoder and the decoder cannot disagree; a test keeps the committed file current.
//!
//! Types: `u32`→`uint32`, `u64`→`uint64`, `i32`→`int32`, `f32`→`float`, `f64`→`double`,
//! `[T; N]`→`repeated` (packed, always N entries), `[u8; N]`→`bytes`, a contract struct→its
//! message, `[S; N]`→`repeated S` (always N entries).

use core::fmt::Write;

use crate::mirror::{structs, StructInfo};
use crate::service::Signal;
use crate::SCHEMA_VERSION;

/// Protobuf package of the rendered file.
pub const PACKAGE: &str = "vigil.v1";
/// Path of the rendered file under the proto include root.
pub const FILE: &str = "vigil/v1/frames.proto";

/// Wire form of one scalar element.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scalar {
    U32,
    U64,
    I32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Scalar> {
        Some(match s {
            "u32" => Scalar::U32,
            "u64" => Scalar::U64,
            "i32" => Scalar::I32,
            "f32" => Scalar::F32,
            "f64" => Scalar::F64,
            _ => return None,
        })
    }

    pub const fn size(self) -> usize {
        match self {
            Scalar::U32 | Scalar::I32 | Scalar::F32 => 4,
            Scalar::U64 | Scalar::F64 => 8,
        }
    }

    pub const fn proto(self) -> &'static str {
        match self {
            Scalar::U32 => "uint32",
            Scalar::U64 => "uint64",
            Scalar::I32 => "int32",
            Scalar::F32 => "float",
            Scalar::F64 => "double",
        }
    }
}

/// What one struct field is on the wire.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    Scalar(Scalar),
    /// `[T; count]` of a scalar, packed.
    Packed(Scalar, usize),
    /// `[u8; count]` as `bytes`.
    Bytes(usize),
    /// A nested contract struct (index into [`plans`]), `count` times (1 for a plain field).
    Message {
        plan: usize,
        count: usize,
        repeated: bool,
    },
}

/// One field of a struct plan.
#[derive(Clone, Debug)]
pub struct FieldPlan {
    pub name: &'static str,
    pub number: u32,
    pub offset: usize,
    pub kind: Kind,
    pub doc: &'static str,
}

/// One contract struct as a protobuf message.
#[derive(Clone, Debug)]
pub struct StructPlan {
    pub name: &'static str,
    pub type_name: &'static str,
    pub size: usize,
    pub doc: &'static str,
    pub fields: Vec<FieldPlan>,
}

/// A field type the mapping does not know: a contract change that needs this module too.
#[derive(Debug, thiserror::Error)]
#[error("{owner}.{field}: type {ty} has no protobuf mapping")]
pub struct Unmapped {
    pub owner: &'static str,
    pub field: &'static str,
    pub ty: String,
}

fn kind(all: &[StructInfo], ty: &str) -> Option<Kind> {
    if let Some(s) = Scalar::parse(ty) {
        return Some(Kind::Scalar(s));
    }
    let by_name = |n: &str| all.iter().position(|s| s.name == n);
    if let Some(inner) = ty.strip_prefix('[').and_then(|t| t.strip_suffix(']')) {
        let (elem, count) = inner.split_once(';')?;
        let count: usize = count.trim().parse().ok()?;
        let elem = elem.trim();
        if elem == "u8" {
            return Some(Kind::Bytes(count));
        }
        if let Some(s) = Scalar::parse(elem) {
            return Some(Kind::Packed(s, count));
        }
        let plan = by_name(elem)?;
        return Some(Kind::Message {
            plan,
            count,
            repeated: true,
        });
    }
    by_name(ty).map(|plan| Kind::Message {
        plan,
        count: 1,
        repeated: false,
    })
}

/// Every contract struct's plan, in [`structs`] order (dependencies first).
pub fn plans() -> Result<Vec<StructPlan>, Unmapped> {
    let all = structs();
    all.iter()
        .map(|s| {
            let fields = s
                .fields
                .iter()
                .enumerate()
                .map(|(i, f)| {
                    let kind = kind(&all, &f.rust_type).ok_or_else(|| Unmapped {
                        owner: s.name,
                        field: f.name,
                        ty: f.rust_type.clone(),
                    })?;
                    Ok(FieldPlan {
                        name: f.name,
                        number: i as u32 + 1,
                        offset: f.offset,
                        kind,
                        doc: f.doc,
                    })
                })
                .collect::<Result<Vec<_>, Unmapped>>()?;
            Ok(StructPlan {
                name: s.name,
                type_name: s.type_name,
                size: s.size,
                doc: s.doc,
                fields,
            })
        })
        .collect()
}

/// The struct name of a signal's header (`HiddenHeader`).
pub fn header_struct(signal: Signal) -> &'static str {
    let tn = signal.header_type_name();
    let start = tn.find("::").map_or(0, |i| i + 2);
    let end = tn.rfind('/').unwrap_or(tn.len());
    &tn[start..end]
}

/// The frame message name of a signal (`HiddenFrame`).
pub fn frame_message(signal: Signal) -> String {
    let h = header_struct(signal);
    format!("{}Frame", h.strip_suffix("Header").unwrap_or(h))
}

fn comment(o: &mut String, indent: &str, doc: &str) {
    let line = doc.split_whitespace().collect::<Vec<_>>().join(" ");
    if !line.is_empty() {
        let _ = writeln!(o, "{indent}// {line}");
    }
}

/// The `.proto` file (`ipc-schemas/proto/vigil/v1/frames.proto`).
pub fn render() -> Result<String, Unmapped> {
    let plans = plans()?;
    let mut o = String::new();
    let _ = writeln!(
        o,
        "// Rendered from the ipc-schemas crate (src/proto.rs). Do not edit: change the Rust\n\
         // definitions and run `VIGIL_UPDATE_MIRRORS=1 cargo test -p ipc-schemas`.\n\
         // Contract schema version {SCHEMA_VERSION}: message Foo mirrors the #[repr(C)] struct Foo\n\
         // field by field; fixed arrays always carry all their entries."
    );
    let _ = writeln!(o, "syntax = \"proto3\";\n\npackage {PACKAGE};\n");
    o.push_str(
        "// A tensor in its native dtype: little-endian, row-major, `shape` outermost first.\n\
         message Tensor {\n  // Section name, e.g. `hidden`, `k`, `positions`, `camera0`.\n  \
         string name = 1;\n  // f32, f16, bf16, i32 or u8.\n  string dtype = 2;\n  \
         repeated uint64 shape = 3;\n  bytes data = 4;\n}\n",
    );
    for p in &plans {
        let _ = writeln!(o);
        comment(&mut o, "", p.doc);
        let _ = writeln!(o, "// ipc type name: {}, {} bytes.", p.type_name, p.size);
        let _ = writeln!(o, "message {} {{", p.name);
        for f in &p.fields {
            comment(&mut o, "  ", f.doc);
            let ty = match f.kind {
                Kind::Scalar(s) => s.proto().to_string(),
                Kind::Packed(s, _) => format!("repeated {}", s.proto()),
                Kind::Bytes(_) => "bytes".to_string(),
                Kind::Message {
                    plan,
                    repeated: true,
                    ..
                } => format!("repeated {}", plans[plan].name),
                Kind::Message { plan, .. } => plans[plan].name.to_string(),
            };
            let _ = writeln!(o, "  {ty} {} = {};", f.name, f.number);
        }
        let _ = writeln!(o, "}}");
    }
    for &signal in Signal::ALL {
        let _ = writeln!(
            o,
            "\n// One `{}` frame: its header and the payload's tensors.\nmessage {} {{\n  {} header = 1;\n  repeated Tensor tensors = 2;\n}}",
            signal.as_str(),
            frame_message(signal),
            header_struct(signal)
        );
    }
    Ok(o)
}
