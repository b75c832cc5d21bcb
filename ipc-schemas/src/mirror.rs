//! Renders the contract for other readers: the Python ctypes mirror and the Markdown reference.
//!
//! Both come from the same tables ([`Contract::fields`], [`CodeEnum::variants`],
//! [`BitSet::bits`], [`Signal`]), so neither can drift from the Rust definitions; tests compare
//! the committed files with a fresh rendering, and the Python test suite checks that ctypes'
//! own layout computation agrees with Rust's offsets.

use core::fmt::Write;

use crate::layout::{BitSet, CodeEnum, Contract, Field, Variant};
use crate::service::{self, Scope, Signal};
use crate::*;

/// A contract struct's layout, for rendering and for the cross-language layout test.
#[derive(Debug, Clone)]
pub struct StructInfo {
    pub name: &'static str,
    pub type_name: &'static str,
    pub size: usize,
    pub align: usize,
    pub doc: &'static str,
    pub fields: Vec<Field>,
}

/// A code enum or bit set, for rendering.
#[derive(Debug, Clone)]
pub struct CodeInfo {
    pub name: &'static str,
    pub doc: &'static str,
    pub is_bits: bool,
    pub variants: &'static [Variant],
}

fn info<T: Contract>(name: &'static str) -> StructInfo {
    StructInfo {
        name,
        type_name: T::TYPE_NAME,
        size: T::size(),
        align: T::align(),
        doc: T::doc(),
        fields: T::fields(),
    }
}

macro_rules! structs {
    ($($t:ident),* $(,)?) => { vec![$(info::<$t>(stringify!($t))),*] };
}

/// Every contract struct, dependencies first.
pub fn structs() -> Vec<StructInfo> {
    structs![
        Common,
        TokenRange,
        HiddenHeader,
        CameraTokens,
        KVisHeader,
        QActHeader,
        ActionHeader,
        Pose,
        ActionDecoding,
        CameraInfo,
        ObjectBox,
        ContextHeader,
        RobotStateHeader,
        EpisodeHeader,
        OperatorHeader,
        MonitorHeader,
        MapCamera,
        AttentionMapHeader,
        CommandHeader,
        StageRecord,
        DecisionHeader,
        RerunHeader,
        StatsHeader,
        TruthHeader,
        TraceHeader,
    ]
}

fn code<T: CodeEnum>() -> CodeInfo {
    CodeInfo {
        name: T::NAME,
        doc: T::doc(),
        is_bits: false,
        variants: T::variants(),
    }
}

fn bits<T: BitSet>() -> CodeInfo {
    CodeInfo {
        name: T::NAME,
        doc: T::doc(),
        is_bits: true,
        variants: T::bits(),
    }
}

/// Every code enum and bit set.
pub fn codes() -> Vec<CodeInfo> {
    vec![
        code::<Source>(),
        code::<Dtype>(),
        code::<RopeStyle>(),
        code::<ActionSpace>(),
        code::<RotationRepr>(),
        code::<DeltaFrame>(),
        code::<CameraMount>(),
        code::<CameraConvention>(),
        code::<ObjectKind>(),
        code::<EpisodeEvent>(),
        code::<Outcome>(),
        code::<Judge>(),
        code::<OperatorCommand>(),
        code::<Phase>(),
        code::<Decision>(),
        code::<Verdict>(),
        code::<Stage>(),
        code::<StageOutcome>(),
        code::<ObservationMode>(),
        code::<Sampling>(),
        code::<ProcessKind>(),
        code::<FailureMode>(),
        code::<Cause>(),
        code::<Counter>(),
        code::<AlertCode>(),
        code::<LatchCode>(),
        bits::<Validity>(),
        bits::<Trigger>(),
        bits::<Reason>(),
        bits::<Violation>(),
        bits::<Purified>(),
        bits::<CommandFlags>(),
    ]
}

fn header_struct_name(signal: Signal) -> &'static str {
    let tn = signal.header_type_name();
    let start = tn.find("::").map_or(0, |i| i + 2);
    let end = tn.rfind('/').unwrap_or(tn.len());
    &tn[start..end]
}

fn one_line(doc: &str) -> String {
    doc.split_whitespace().collect::<Vec<_>>().join(" ")
}

fn py_str(s: &str) -> String {
    format!("{s:?}")
}

/// The Python ctypes mirror (`ipc-schemas/python/vigil_ipc/_contract.py`).
pub fn python() -> String {
    let mut o = String::new();
    let _ = writeln!(
        o,
        "# Rendered from the ipc-schemas crate by `vigil schema --python`. Do not edit:"
    );
    let _ = writeln!(
        o,
        "# change the Rust definitions and render again (a test checks this file is current)."
    );
    let _ = writeln!(o, "\"\"\"ctypes mirror of vigil's shared-memory contract, schema version {SCHEMA_VERSION}.\"\"\"\n");
    let _ = writeln!(
        o,
        "import ctypes\nimport enum\nfrom dataclasses import dataclass\n"
    );
    let _ = writeln!(o, "SCHEMA_VERSION = {SCHEMA_VERSION}");
    let _ = writeln!(o, "PAYLOAD_ALIGNMENT = {}", service::PAYLOAD_ALIGNMENT);
    let _ = writeln!(
        o,
        "ROBOT_STATE_TOLERANCE_NS = {}",
        crate::ROBOT_STATE_TOLERANCE_NS
    );
    let _ = writeln!(o, "SHARED_SEGMENT = {}", py_str(service::SHARED_SEGMENT));
    for (n, v) in [
        ("EVENT_SENT", service::EVENT_SENT),
        ("EVENT_NOTIFIER_DEAD", service::EVENT_NOTIFIER_DEAD),
        ("EVENT_NOTIFIER_CREATED", service::EVENT_NOTIFIER_CREATED),
        ("EVENT_NOTIFIER_DROPPED", service::EVENT_NOTIFIER_DROPPED),
    ] {
        let _ = writeln!(o, "{n} = {v}");
    }
    for c in codes() {
        let base = if c.is_bits {
            "enum.IntFlag"
        } else {
            "enum.IntEnum"
        };
        let _ = writeln!(
            o,
            "\n\nclass {}({base}):\n    \"\"\"{}\"\"\"\n",
            c.name,
            one_line(c.doc)
        );
        for v in c.variants {
            let value = if c.is_bits {
                1u64 << v.code
            } else {
                u64::from(v.code)
            };
            let _ = writeln!(o, "    {} = {value}", v.name.to_uppercase());
        }
    }
    for s in structs() {
        let _ = writeln!(
            o,
            "\n\nclass {}(ctypes.Structure):\n    \"\"\"{}\"\"\"\n",
            s.name,
            one_line(s.doc)
        );
        let _ = writeln!(o, "    _fields_ = [");
        for f in &s.fields {
            let _ = writeln!(o, "        ({}, {}),", py_str(f.name), f.ctype);
        }
        let _ = writeln!(o, "    ]\n\n    @staticmethod\n    def type_name() -> str:");
        let _ = writeln!(
            o,
            "        \"\"\"iceoryx2 type name, identical to the Rust side.\"\"\""
        );
        let _ = writeln!(o, "        return {}", py_str(s.type_name));
    }
    let _ = writeln!(
        o,
        "\n\nclass PayloadBlock(ctypes.Structure):\n    \"\"\"One 64-byte block of a payload slice; \
         open services with payload_alignment(PAYLOAD_ALIGNMENT).\"\"\"\n"
    );
    let _ = writeln!(
        o,
        "    _fields_ = [(\"bytes\", (ctypes.c_uint8 * {}))]\n\n    @staticmethod\n    def type_name() -> str:",
        service::PAYLOAD_ALIGNMENT
    );
    let _ = writeln!(
        o,
        "        \"\"\"iceoryx2 type name, identical to the Rust side.\"\"\""
    );
    let _ = writeln!(
        o,
        "        return {}",
        py_str(service::PAYLOAD_BLOCK_TYPE_NAME)
    );
    let _ = writeln!(o, "\n\n@dataclass(frozen=True)\nclass Qos:\n    \"\"\"Quality of service of a signal; both sides must agree.\"\"\"\n");
    for f in [
        "max_publishers",
        "max_subscribers",
        "max_nodes",
        "history_size",
        "subscriber_max_buffer_size",
        "subscriber_max_borrowed_samples",
        "max_loaned_samples",
        "max_listeners",
    ] {
        let _ = writeln!(o, "    {f}: int");
    }
    let _ = writeln!(o, "\n\n@dataclass(frozen=True)\nclass SignalSpec:\n    \"\"\"One service of the contract.\"\"\"\n\n    name: str\n    header: type\n    shared: bool\n    layered: bool\n    qos: Qos\n");
    let _ = writeln!(o, "\nSIGNALS = {{");
    for &sig in Signal::ALL {
        let q = sig.qos();
        let _ = writeln!(
            o,
            "    {name}: SignalSpec({name}, {hdr}, {shared}, {layered}, Qos({}, {}, {}, {}, {}, {}, {}, {})),",
            q.max_publishers, q.max_subscribers, q.max_nodes, q.history_size,
            q.subscriber_max_buffer_size, q.subscriber_max_borrowed_samples,
            q.max_loaned_samples, q.max_listeners,
            name = py_str(sig.as_str()),
            hdr = header_struct_name(sig),
            shared = if sig.scope() == Scope::Shared { "True" } else { "False" },
            layered = if sig.layered() { "True" } else { "False" },
        );
    }
    let _ = writeln!(o, "}}");
    o
}

/// The byte-by-byte reference, inserted into `ipc-schemas/README.md` between markers.
pub fn markdown() -> String {
    let mut o = String::new();
    let _ = writeln!(o, "### Services\n");
    let _ = writeln!(
        o,
        "Payload element: `{}` ({} bytes, aligned to {}); a payload of `payload_len` bytes is \
         `ceil(payload_len / {})` blocks. Samples per publisher = max subscribers × (buffer + \
         borrowed) + history + loans: iceoryx2 preallocates that many frames of the publisher's \
         maximum size in its data segment.\n",
        service::PAYLOAD_BLOCK_TYPE_NAME,
        service::PAYLOAD_ALIGNMENT,
        service::PAYLOAD_ALIGNMENT,
        service::PAYLOAD_ALIGNMENT,
    );
    let _ = writeln!(
        o,
        "| signal | name | header | max publishers | max subscribers | history | subscriber buffer | borrowed | loans | samples per publisher |"
    );
    let _ = writeln!(o, "|---|---|---|---|---|---|---|---|---|---|");
    for &sig in Signal::ALL {
        let src = if sig.scope() == Scope::Shared {
            service::SHARED_SEGMENT
        } else {
            "<source>"
        };
        let layer = if sig.layered() { "/<layer>" } else { "" };
        let q = sig.qos();
        let _ = writeln!(
            o,
            "| `{s}` | `<prefix>/<robot>/{src}/{s}{layer}` | `{}` | {} | {} | {} | {} | {} | {} | {} |",
            sig.header_type_name(),
            q.max_publishers,
            q.max_subscribers,
            q.history_size,
            q.subscriber_max_buffer_size,
            q.subscriber_max_borrowed_samples,
            q.max_loaned_samples,
            q.samples_per_publisher(),
            s = sig.as_str(),
        );
    }
    let _ = writeln!(o, "\n### Structs\n");
    let _ = writeln!(
        o,
        "All little-endian; offsets and sizes in bytes; `reserved` fields are written as zero.\n"
    );
    for s in structs() {
        let _ = writeln!(
            o,
            "#### `{}` — type name `{}`, size {}, alignment {}\n",
            s.name, s.type_name, s.size, s.align
        );
        let _ = writeln!(o, "{}\n", one_line(s.doc));
        let _ = writeln!(
            o,
            "| offset | size | field | type | meaning |\n|---:|---:|---|---|---|"
        );
        for f in &s.fields {
            let _ = writeln!(
                o,
                "| {} | {} | `{}` | `{}` | {} |",
                f.offset,
                f.size,
                f.name,
                f.rust_type,
                one_line(f.doc).replace('|', "\\|")
            );
        }
        let _ = writeln!(o);
    }
    let _ = writeln!(o, "### Codes and bit sets\n");
    for c in codes() {
        let kind = if c.is_bits {
            "bits of a `u32`"
        } else {
            "`u32` code"
        };
        let _ = writeln!(o, "#### `{}` ({kind})\n\n{}\n", c.name, one_line(c.doc));
        let _ = writeln!(
            o,
            "| {} | name | meaning |\n|---:|---|---|",
            if c.is_bits { "bit" } else { "code" }
        );
        for v in c.variants {
            let _ = writeln!(o, "| {} | `{}` | {} |", v.code, v.name, one_line(v.doc));
        }
        let _ = writeln!(o);
    }
    o
}

/// Layouts as JSON (hand-rendered to keep this crate free of serde), for the Python test.
pub fn layout_json() -> String {
    let mut o = String::from("{");
    for (i, s) in structs().iter().enumerate() {
        if i > 0 {
            o.push(',');
        }
        let _ = write!(
            o,
            "\"{}\":{{\"type_name\":\"{}\",\"size\":{},\"align\":{},\"fields\":[",
            s.name, s.type_name, s.size, s.align
        );
        for (j, f) in s.fields.iter().enumerate() {
            if j > 0 {
                o.push(',');
            }
            let _ = write!(
                o,
                "{{\"name\":\"{}\",\"offset\":{},\"size\":{}}}",
                f.name, f.offset, f.size
            );
        }
        o.push_str("]}");
    }
    o.push('}');
    o
}

/// Renders a header's raw bytes as JSON, field by field from the layout tables, for tools that
/// show any frame (`vigil inspect`). Floats that JSON cannot hold are the strings `"inf"`,
/// `"-inf"`, `"nan"`. `None` when the type name is unknown or the bytes are short.
pub fn header_json(type_name: &str, bytes: &[u8]) -> Option<String> {
    let all = structs();
    let s = all.iter().find(|s| s.type_name == type_name)?;
    let mut out = String::new();
    render_struct(&all, s, bytes, &mut out)?;
    Some(out)
}

fn render_struct(all: &[StructInfo], s: &StructInfo, bytes: &[u8], out: &mut String) -> Option<()> {
    if bytes.len() < s.size {
        return None;
    }
    out.push('{');
    for (i, f) in s.fields.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        let _ = write!(out, "\"{}\":", f.name);
        render_value(all, &f.rust_type, &bytes[f.offset..f.offset + f.size], out)?;
    }
    out.push('}');
    Some(())
}

fn render_value(all: &[StructInfo], ty: &str, bytes: &[u8], out: &mut String) -> Option<()> {
    if let Some(inner) = ty.strip_prefix('[').and_then(|t| t.strip_suffix(']')) {
        let (elem, n) = inner.rsplit_once("; ")?;
        let n: usize = n.parse().ok()?;
        let size = bytes.len().checked_div(n)?;
        out.push('[');
        for i in 0..n {
            if i > 0 {
                out.push(',');
            }
            render_value(all, elem, &bytes[i * size..(i + 1) * size], out)?;
        }
        out.push(']');
        return Some(());
    }
    let float = |v: f64, out: &mut String| {
        if v.is_finite() {
            let _ = write!(out, "{v}");
        } else {
            let _ = write!(
                out,
                "\"{}\"",
                if v.is_nan() {
                    "nan"
                } else if v > 0.0 {
                    "inf"
                } else {
                    "-inf"
                }
            );
        }
    };
    match ty {
        "u8" => write!(out, "{}", bytes.first()?).ok()?,
        "u16" => write!(out, "{}", u16::from_le_bytes(bytes.try_into().ok()?)).ok()?,
        "u32" => write!(out, "{}", u32::from_le_bytes(bytes.try_into().ok()?)).ok()?,
        "u64" => write!(out, "{}", u64::from_le_bytes(bytes.try_into().ok()?)).ok()?,
        "i32" => write!(out, "{}", i32::from_le_bytes(bytes.try_into().ok()?)).ok()?,
        "i64" => write!(out, "{}", i64::from_le_bytes(bytes.try_into().ok()?)).ok()?,
        "f32" => float(f64::from(f32::from_le_bytes(bytes.try_into().ok()?)), out),
        "f64" => float(f64::from_le_bytes(bytes.try_into().ok()?), out),
        name => render_struct(all, all.iter().find(|s| s.name == name)?, bytes, out)?,
    }
    Some(())
}
