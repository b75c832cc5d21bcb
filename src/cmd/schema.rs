//! `vigil schema`: prints the contract for third parties and for the cross-language tests.

use clap::{Args as ClapArgs, ValueEnum};

use super::{out, outln};
use crate::Failure;

/// What to print.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Format {
    /// The whole contract as JSON: schema version, payload block, layouts (type names, sizes,
    /// alignments, field offsets), integer codes and bit sets, and services with their QoS.
    Json,
    /// The byte-by-byte Markdown reference.
    Markdown,
    /// The Python ctypes mirror.
    Python,
}

#[derive(ClapArgs, Debug)]
pub struct Args {
    /// Output format.
    #[arg(long, value_enum, default_value = "markdown")]
    pub format: Format,
}

pub fn run(args: &Args) -> Result<(), Failure> {
    let text = match args.format {
        Format::Json => contract_json()?,
        Format::Markdown => ipc_schemas::mirror::markdown(),
        Format::Python => ipc_schemas::mirror::python(),
    };
    out!("{text}");
    if !text.ends_with('\n') {
        outln!();
    }
    Ok(())
}

/// The contract as one JSON document (layouts come from the crate's own rendering).
fn contract_json() -> Result<String, Failure> {
    use ipc_schemas::service::{self, Scope};
    use ipc_schemas::{mirror, Signal, SCHEMA_VERSION};
    use serde_json::{json, Map, Value};

    let layouts: Value = serde_json::from_str(&mirror::layout_json())?;
    let codes: Map<String, Value> = mirror::codes()
        .into_iter()
        .map(|c| {
            let variants: Vec<Value> = c
                .variants
                .iter()
                .map(|v| json!({"name": v.name, "code": v.code, "doc": v.doc}))
                .collect();
            let kind = if c.is_bits { "bits" } else { "code" };
            (
                c.name.to_string(),
                json!({"kind": kind, "doc": c.doc, "variants": variants}),
            )
        })
        .collect();
    let services: Map<String, Value> = Signal::ALL
        .iter()
        .map(|&sig| {
            let q = sig.qos();
            let segment = if sig.scope() == Scope::Shared {
                service::SHARED_SEGMENT
            } else {
                "<source>"
            };
            let layer = if sig.layered() { "/<layer>" } else { "" };
            (
                sig.as_str().to_string(),
                json!({
                    "name": format!("<prefix>/<robot>/{segment}/{}{layer}", sig.as_str()),
                    "header": sig.header_type_name(),
                    "shared": sig.scope() == Scope::Shared,
                    "layered": sig.layered(),
                    "qos": {
                        "max_publishers": q.max_publishers,
                        "max_subscribers": q.max_subscribers,
                        "max_nodes": q.max_nodes,
                        "history_size": q.history_size,
                        "subscriber_max_buffer_size": q.subscriber_max_buffer_size,
                        "subscriber_max_borrowed_samples": q.subscriber_max_borrowed_samples,
                        "max_loaned_samples": q.max_loaned_samples,
                        "max_listeners": q.max_listeners,
                        "samples_per_publisher": q.samples_per_publisher(),
                    },
                }),
            )
        })
        .collect();
    let doc = json!({
        "schema_version": SCHEMA_VERSION,
        "payload_block": {
            "type_name": service::PAYLOAD_BLOCK_TYPE_NAME,
            "size": service::PAYLOAD_ALIGNMENT,
            "align": service::PAYLOAD_ALIGNMENT,
        },
        "events": {
            "sent": service::EVENT_SENT,
            "notifier_dead": service::EVENT_NOTIFIER_DEAD,
            "notifier_created": service::EVENT_NOTIFIER_CREATED,
            "notifier_dropped": service::EVENT_NOTIFIER_DROPPED,
        },
        "layouts": layouts,
        "codes": codes,
        "services": services,
    });
    Ok(serde_json::to_string_pretty(&doc)?)
}
