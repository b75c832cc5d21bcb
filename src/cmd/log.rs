//! `vigil log info FILE` and `vigil log recover FILE OUT`: what a log holds, and a complete
//! file rebuilt from a damaged one (a killed recorder's file has no summary).

use std::collections::BTreeMap;
use std::path::PathBuf;

use clap::{Args as ClapArgs, Subcommand};
use serde::Serialize;
use serde_json::json;
use vigil::logfile::reader::{recover, ChannelInfo, LogReader, MessageMeta, Visitor};

use super::emit;
use super::outln;
use crate::Failure;

#[derive(Subcommand, Debug)]
pub enum LogCommand {
    /// Channels, message counts, duration, metadata and attachments of a log.
    Info(InfoArgs),
    /// Rewrite what is readable of a damaged log as a complete, indexed file.
    Recover(RecoverArgs),
}

#[derive(ClapArgs, Debug)]
pub struct InfoArgs {
    /// The MCAP file.
    pub file: PathBuf,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(ClapArgs, Debug)]
pub struct RecoverArgs {
    /// The damaged MCAP file.
    pub file: PathBuf,
    /// Where to write the recovered file.
    pub out: PathBuf,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize, Default)]
struct ChannelStats {
    topic: String,
    schema: String,
    messages: u64,
    bytes: u64,
    first_ns: Option<u64>,
    last_ns: Option<u64>,
    metadata: BTreeMap<String, String>,
}

#[derive(Default)]
struct Info {
    channels: BTreeMap<u16, ChannelStats>,
    metadata: Vec<serde_json::Value>,
    attachments: Vec<serde_json::Value>,
    out_of_order: u64,
    last: u64,
}

impl Visitor for Info {
    fn metadata(&mut self, name: &str, map: &BTreeMap<String, String>) -> Result<(), String> {
        self.metadata.push(json!({"name": name, "metadata": map}));
        Ok(())
    }
    fn attachment(&mut self, a: &mcap::Attachment<'_>) -> Result<(), String> {
        self.attachments
            .push(json!({"name": a.name, "media_type": a.media_type, "bytes": a.data.len()}));
        Ok(())
    }
    fn channel(&mut self, c: &ChannelInfo) -> Result<(), String> {
        self.channels.insert(
            c.id,
            ChannelStats {
                topic: c.topic.clone(),
                schema: c.schema_name.clone(),
                metadata: c.metadata.clone(),
                ..Default::default()
            },
        );
        Ok(())
    }
    fn message(&mut self, c: &ChannelInfo, m: MessageMeta, data: &[u8]) -> Result<(), String> {
        if m.log_time < self.last {
            self.out_of_order += 1;
        }
        self.last = self.last.max(m.log_time);
        if let Some(s) = self.channels.get_mut(&c.id) {
            s.messages += 1;
            s.bytes += data.len() as u64;
            s.first_ns = Some(s.first_ns.map_or(m.log_time, |f| f.min(m.log_time)));
            s.last_ns = Some(s.last_ns.map_or(m.log_time, |l| l.max(m.log_time)));
        }
        Ok(())
    }
}

pub fn run(c: LogCommand) -> Result<(), Failure> {
    match c {
        LogCommand::Info(a) => info(&a),
        LogCommand::Recover(a) => recover_cmd(&a),
    }
}

fn info(a: &InfoArgs) -> Result<(), Failure> {
    let mut reader = LogReader::open(&a.file).map_err(Failure::usage)?;
    let mut v = Info::default();
    let report = reader.read(&mut v).map_err(Failure::usage)?;
    let first = v.channels.values().filter_map(|c| c.first_ns).min();
    let last = v.channels.values().filter_map(|c| c.last_ns).max();
    let duration_s = first.zip(last).map(|(f, l)| (l - f) as f64 / 1e9);
    let channels: Vec<_> = v.channels.values().collect();
    if a.json {
        emit(&json!({
            "file": a.file, "complete": reader.complete(), "summary_problem": reader.summary_problem,
            "read": report, "messages": report.messages, "start_ns": first, "end_ns": last,
            "duration_s": duration_s, "out_of_order": v.out_of_order, "channels": channels,
            "metadata": v.metadata, "attachments": v.attachments,
        }));
        return Ok(());
    }
    outln!("file:      {}", a.file.display());
    match &reader.summary_problem {
        None => outln!("complete:  yes (read through the index, in log-time order)"),
        Some(p) => outln!(
            "complete:  NO — {p}; read linearly{} (run `vigil log recover`)",
            report
                .stopped
                .as_ref()
                .map_or(String::new(), |s| format!(", stopped at: {s}"))
        ),
    }
    outln!("messages:  {}", report.messages);
    outln!(
        "duration:  {}",
        duration_s.map_or("-".into(), |d| format!("{d:.3} s"))
    );
    outln!(
        "\n{:<36} {:>8} {:>12}  schema",
        "topic",
        "messages",
        "bytes"
    );
    for c in &channels {
        outln!(
            "{:<36} {:>8} {:>12}  {}",
            c.topic,
            c.messages,
            c.bytes,
            c.schema
        );
    }
    for m in &v.metadata {
        outln!("\nmetadata {}:", m["name"]);
        if let Some(map) = m["metadata"].as_object() {
            for (k, val) in map {
                outln!("  {k} = {}", val.as_str().unwrap_or_default());
            }
        }
    }
    for at in &v.attachments {
        outln!(
            "attachment {} ({}, {} bytes)",
            at["name"],
            at["media_type"],
            at["bytes"]
        );
    }
    Ok(())
}

fn recover_cmd(a: &RecoverArgs) -> Result<(), Failure> {
    if a.out == a.file {
        return Err(Failure::usage(anyhow::anyhow!("OUT must differ from FILE")));
    }
    let r = recover(&a.file, &a.out).map_err(Failure::usage)?;
    if a.json {
        emit(&json!({"file": a.file, "out": a.out, "recovered": r}));
    } else {
        outln!(
            "recovered {} messages on {} channels, {} metadata records and {} attachments into {}{}",
            r.read.messages,
            r.channels,
            r.metadata,
            r.attachments,
            a.out.display(),
            r.read.stopped.as_ref().map_or(String::new(), |s| format!(" (input stopped at: {s})"))
        );
    }
    Ok(())
}
