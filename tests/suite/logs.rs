//! Helpers of the recording tests: isolated environments, the Python dump, and a visitor that
//! lists each frame message's step and whether it carried tensors.

#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use ipc_schemas::*;
use prost::Message;
use serde_json::Value;
use vigil::ipc::{create_node, IpcEnv, SignalPublisher, SignalSubscriber};
use vigil::logfile::codec::Codec;
use vigil::logfile::reader::{ChannelInfo, MessageMeta, Visitor};
use vigil::logfile::{pb, STATS_TOPIC};

use crate::common::{Env, Proc};

pub fn ipc_env(env: &Env) -> IpcEnv {
    IpcEnv {
        config_file: None,
        prefix: Some(env.iox_prefix.clone()),
        root: Some(env.root.clone()),
    }
}

pub fn out_dir(env: &Env) -> PathBuf {
    let d = PathBuf::from(&env.root).join("logs");
    std::fs::create_dir_all(&d).expect("log dir");
    d
}

pub fn python() -> PathBuf {
    let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let p = std::env::var_os("VIGIL_PYTHON")
        .map_or_else(|| repo.join(".venv/bin/python"), PathBuf::from);
    assert!(p.exists(), "{} missing: run scripts/setup.sh", p.display());
    p
}

/// Runs `python -m vigil_tools.log FILE` and returns its JSON lines.
pub fn python_dump(file: &Path) -> Vec<Value> {
    let out = Command::new(python())
        .args(["-m", "vigil_tools.log"])
        .arg(file)
        .output()
        .expect("python runs");
    assert!(
        out.status.success(),
        "python dump failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("json line"))
        .collect()
}

pub fn hex64(v: u64) -> String {
    format!("{v:016x}")
}

pub fn send_step<H: SignalHeader>(
    p: &SignalPublisher<H>,
    f: &vigil::examples::RawFrame,
    episode: u64,
    step: u64,
) -> usize {
    let mut h: H = bytemuck::pod_read_unaligned(&f.header);
    let c = h.common_mut();
    c.episode = episode;
    c.step = step;
    p.send(&h, &f.payload).expect("send")
}

/// Per topic: (step, has tensors) of every frame message, read with vigil's own reader.
#[derive(Default)]
pub struct Steps {
    pub by_topic: BTreeMap<String, Vec<(u64, u64, bool)>>,
    pub stats: Vec<pb::RecorderStats>,
    pub messages: u64,
}

impl Visitor for Steps {
    fn message(&mut self, c: &ChannelInfo, _m: MessageMeta, data: &[u8]) -> Result<(), String> {
        self.messages += 1;
        if c.topic == STATS_TOPIC {
            self.stats
                .push(pb::RecorderStats::decode(data).map_err(|e| e.to_string())?);
        }
        let kind = c.metadata.get("vigil.kind").map(String::as_str);
        let Some(signal) = c.signal else {
            return Ok(());
        };
        let (header, tensors) = match kind {
            Some("frame") => {
                let f = Codec::new()
                    .map_err(|e| e.to_string())?
                    .decode_frame(signal, data)
                    .map_err(|e| e.to_string())?;
                (f.header, !f.tensors.is_empty())
            }
            Some("pooled") => {
                let p = pb::PooledHidden::decode(data).map_err(|e| e.to_string())?;
                let c_ = p
                    .header
                    .and_then(|h| h.common)
                    .ok_or("pooled record without header")?;
                self.by_topic.entry(c.topic.clone()).or_default().push((
                    c_.episode,
                    c_.step,
                    !p.roles.is_empty(),
                ));
                return Ok(());
            }
            _ => return Ok(()),
        };
        let common: Common =
            bytemuck::pod_read_unaligned(&header[..core::mem::size_of::<Common>()]);
        self.by_topic.entry(c.topic.clone()).or_default().push((
            common.episode,
            common.step,
            tensors,
        ));
        Ok(())
    }
}

pub fn steps_of(v: &Steps, topic: &str, episode: u64) -> Vec<(u64, bool)> {
    v.by_topic
        .get(topic)
        .map(|f| {
            f.iter()
                .filter(|(e, _, _)| *e == episode)
                .map(|&(_, s, t)| (s, t))
                .collect()
        })
        .unwrap_or_default()
}

/// Starts `vigil record --out OUT --json ARGS…` and waits until it is recording.
pub fn start_record(env: &Env, out: &Path, args: &[&str]) -> Proc {
    let out = out.to_string_lossy().into_owned();
    let mut all = vec!["record", "--out", &out, "--json"];
    all.extend_from_slice(args);
    let mut rec = env.spawn(&all);
    rec.wait_event("recording");
    rec
}

/// SIGTERMs a recorder, asserts it exited cleanly and rejected nothing (every frame vigil's
/// processes publish must pass the contract), and returns its summary line.
pub fn stop_record(rec: &mut Proc) -> Value {
    stop_record_expecting_rejects(rec, 0)
}

/// [`stop_record`] for a test that sends `rejects` invalid frames on purpose.
pub fn stop_record_expecting_rejects(rec: &mut Proc, rejects: u64) -> Value {
    rec.signal("TERM");
    let summary = rec.wait_event("summary");
    assert!(rec.wait().success(), "{}", rec.stderr_text());
    assert_eq!(
        summary["record"]["rejected"],
        rejects,
        "the recorder rejected frames: {summary}; stderr: {}",
        rec.stderr_text()
    );
    summary
}

/// The counters `vigil record` publishes on `stats` (with `--stats-ms`): what a test waits on
/// instead of sleeping.
pub struct RecorderCounters {
    sub: SignalSubscriber<StatsHeader>,
    _node: iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    pub last: [u64; N_COUNTERS],
}

impl RecorderCounters {
    /// Subscribes to the `stats` service of `env`'s robot0.
    pub fn open(env: &Env) -> RecorderCounters {
        let node = create_node("test-stats", &ipc_env(env)).expect("node").node;
        let name = service_name(&env.prefix, "robot0", None, Signal::Stats, None).expect("name");
        RecorderCounters {
            sub: SignalSubscriber::open_named(&node, &name, "test-stats").expect("subscriber"),
            _node: node,
            last: [0; N_COUNTERS],
        }
    }

    /// Waits (on the listener, within the hang guard) until the recorder reports `counter` at
    /// least `n`; returns every counter of that report.
    pub fn wait_until(&mut self, counter: Counter, n: u64) -> [u64; N_COUNTERS] {
        let deadline = std::time::Instant::now() + crate::common::HANG_GUARD;
        loop {
            while let Some(s) = self.sub.receive().expect("receive") {
                let h = s.header();
                if h.process == u32::from(ProcessKind::Record) {
                    self.last = h.counters;
                }
            }
            if self.last[counter as usize] >= n {
                return self.last;
            }
            assert!(
                std::time::Instant::now() < deadline,
                "the recorder never reported {counter:?} >= {n}: {:?}",
                self.last
            );
            self.sub.wait(core::time::Duration::from_millis(100));
        }
    }
}
