//! Where `vigil replay` writes: one CSV row per attempt, and a vigil log of the replayed
//! results through the same recorder `vigil record` uses (so Foxglove, `vigil log` and the
//! Python readers open it like any other log).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use ipc_schemas::*;
use serde_json::json;
use vigil::clock::ManualClock;
use vigil::logfile::reader::run_metadata;
use vigil::logfile::recorder::{RecordOptions, Recorder, ServiceDesc, TensorPolicy};
use vigil::logfile::writer::{LogWriter, WriterOptions};
use vigil::logfile::{meta, LOG_FORMAT};
use vigil::offline::replay::{Row, RowKey};

use crate::Failure;

/// The CSV's columns, in order.
const COLUMNS: &[&str] = &[
    "run",
    "source",
    "episode",
    "step",
    "attempt",
    "comparison",
    "chunk_digest",
    "thresholds_version",
    "d_t",
    "c_t",
    "lift",
    "vision_share",
    "safe_score",
    "attn_entropy",
    "p_hat_x",
    "p_hat_y",
    "p_hat_z",
    "phase",
    "valid",
    "triggers",
    "reasons",
    "safe_alarm",
    "features_attempt",
    "live_triggers",
    "live_reasons",
    "outcome",
    "judged_by",
    "task_id",
    "failure_mode",
    "truth_phase",
    "cause",
];

/// One row per attempt; codes as their names, bit sets as integers (the contract's bits),
/// floats in the shortest form that reads back to the same f32 (`NaN`, `inf` as such),
/// absent values empty.
pub struct CsvOut {
    path: PathBuf,
    w: BufWriter<File>,
}

fn code<T: TryFrom<u32> + Copy>(v: u32, name: impl Fn(T) -> &'static str) -> &'static str {
    T::try_from(v).map_or("", name)
}

impl CsvOut {
    pub fn create(path: &Path) -> Result<CsvOut, anyhow::Error> {
        let f = File::create(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        let mut w = BufWriter::new(f);
        writeln!(w, "{}", COLUMNS.join(","))?;
        Ok(CsvOut {
            path: path.to_path_buf(),
            w,
        })
    }

    pub fn row(&mut self, run: usize, key: RowKey, row: &Row) -> std::io::Result<()> {
        let (source, episode, step, attempt) = key;
        let mut f: Vec<String> = vec![
            run.to_string(),
            code(source, Source::as_str).to_string(),
            episode.to_string(),
            step.to_string(),
            attempt.to_string(),
        ];
        f.push(row.comparison().map_or("", |c| c.as_str()).to_string());
        match &row.replayed {
            Some(m) => {
                f.push(format!("{:016x}", m.chunk_digest));
                f.push(m.thresholds_version.to_string());
                for v in [m.d_t, m.c_t, m.lift, m.vision_share, m.safe_score]
                    .into_iter()
                    .chain([m.attn_entropy])
                    .chain(m.p_hat)
                {
                    f.push(v.to_string());
                }
                f.push(code(m.phase, Phase::as_str).to_string());
                for v in [m.valid, m.triggers, m.reasons, m.safe_alarm] {
                    f.push(v.to_string());
                }
                f.push(m.features_attempt.to_string());
            }
            None => f.extend(std::iter::repeat_n(String::new(), 15)),
        }
        match &row.live {
            Some(l) => {
                f.push(l.triggers.to_string());
                f.push(l.reasons.to_string());
            }
            None => f.extend([String::new(), String::new()]),
        }
        let e = row.episode;
        f.push(e.outcome.map_or("", Outcome::as_str).to_string());
        f.push(e.judged_by.map_or("", Judge::as_str).to_string());
        f.push(if e.outcome.is_some() {
            e.task_id.to_string()
        } else {
            String::new()
        });
        match &row.truth {
            Some(t) => {
                f.push(code(t.failure_mode, FailureMode::as_str).to_string());
                f.push(code(t.phase, Phase::as_str).to_string());
                f.push(code(t.cause, Cause::as_str).to_string());
            }
            None => f.extend([String::new(), String::new(), String::new()]),
        }
        debug_assert_eq!(f.len(), COLUMNS.len());
        writeln!(self.w, "{}", f.join(","))
    }

    pub fn finish(mut self) -> Result<(), anyhow::Error> {
        self.w
            .flush()
            .map_err(|e| anyhow::anyhow!("{}: {e}", self.path.display()))
    }
}

/// The prefix and robot the first log was recorded under (the output log's service names).
pub fn services_of(path: &Path) -> (String, String) {
    let m = run_metadata(path).unwrap_or_default();
    let get = |k: &str, d: &str| m.get(k).cloned().unwrap_or_else(|| d.to_string());
    (get("prefix", "vigil"), get("robot", "robot0"))
}

/// The replayed results as a vigil log.
pub struct LogOut {
    recorder: Recorder,
    /// Service index of each source's `monitor` and `truth`, and of `episode`.
    monitor: [Option<usize>; 3],
    truth: [Option<usize>; 3],
    episode: usize,
}

impl LogOut {
    pub fn create(
        out: &Path,
        (prefix, robot): &(String, String),
        sources: &[Source],
        inputs: &[PathBuf],
        model_ids: &[u64],
    ) -> Result<LogOut, Failure> {
        let mut run = BTreeMap::new();
        let mut put = |k: &str, v: String| {
            run.insert(k.to_string(), v);
        };
        put("vigil_version", env!("CARGO_PKG_VERSION").into());
        put("schema_version", SCHEMA_VERSION.to_string());
        put(meta::LOG_FORMAT, LOG_FORMAT.into());
        put("prefix", prefix.clone());
        put("robot", robot.clone());
        put("tensors", "none".into());
        put("compression", "none".into());
        put("generator", "vigil replay".into());
        put(
            meta::MODEL_IDS,
            model_ids
                .iter()
                .map(|m| format!("{m:016x}"))
                .collect::<Vec<_>>()
                .join(","),
        );
        put(
            "replayed",
            inputs
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(","),
        );
        put(
            "clock",
            "log_time = the replayed result's publish time: the publish time of the frame that completed (or expired) its attempt".into(),
        );
        let wopts = WriterOptions {
            out: out.to_path_buf(),
            compression: None,
            chunk_size: 1024 * 1024,
            rotate_bytes: None,
            rotate_ns: None,
            sync: false,
        };
        let writer = LogWriter::create(wopts, meta::RUN, run, Vec::new(), 0)?;
        let ropts = RecordOptions {
            tensors: TensorPolicy::All,
            window: 0,
            window_frames: 1,
            window_bytes: 1,
            queue: 256,
            queue_bytes: 16_000_000,
            flush_ns: 1_000_000_000,
            limits: validate::Limits::default(),
            frame_clock: true,
        };
        let recorder = Recorder::spawn(writer, ropts, Arc::new(ManualClock::new(0)))?;
        let mut descs = Vec::new();
        let mut add = |signal: Signal, source: Option<Source>| -> Result<usize, Failure> {
            let name = service_name(prefix, robot, source, signal, None).map_err(Failure::usage)?;
            descs.push(ServiceDesc {
                name,
                signal,
                source,
                layer: None,
            });
            Ok(descs.len() - 1)
        };
        let (mut monitor, mut truth) = ([None; 3], [None; 3]);
        for &s in sources {
            monitor[s as usize % 3] = Some(add(Signal::Monitor, Some(s))?);
            truth[s as usize % 3] = Some(add(Signal::Truth, Some(s))?);
        }
        let episode = add(Signal::Episode, None)?;
        for (i, d) in descs.into_iter().enumerate() {
            recorder.register(i, d);
        }
        Ok(LogOut {
            recorder,
            monitor,
            truth,
            episode,
        })
    }

    pub fn row(&self, row: &Row) -> Result<(), String> {
        if let Some(m) = &row.replayed {
            if let Some(i) = self.monitor[m.common.source as usize % 3] {
                self.offer(i, m.common.t_publish_ns, bytemuck::bytes_of(m))?;
            }
        }
        if let Some(t) = &row.truth {
            if let Some(i) = self.truth[t.common.source as usize % 3] {
                self.offer(i, t.common.t_publish_ns, bytemuck::bytes_of(t))?;
            }
        }
        Ok(())
    }

    pub fn episode(&self, h: &EpisodeHeader) -> Result<(), String> {
        self.offer(self.episode, h.common.t_publish_ns, bytemuck::bytes_of(h))
    }

    fn offer(&self, index: usize, t_ns: u64, header: &[u8]) -> Result<(), String> {
        self.recorder
            .offer_wait(index, t_ns, header, &[])
            .map_err(|e| e.to_string())
    }

    /// Finishes the file; its path and the writer's counts.
    pub fn finish(self) -> Result<serde_json::Value, Failure> {
        let s = self.recorder.finish()?;
        if s.rejected + s.write_errors + s.encode_errors + s.lost_to_errors > 0 {
            return Err(anyhow::anyhow!(
                "the replay's log is incomplete: {} rejected, {} write errors, {} encode errors, {} frames lost",
                s.rejected,
                s.write_errors,
                s.encode_errors,
                s.lost_to_errors
            )
            .into());
        }
        Ok(json!({"files": s.files, "frames": s.written, "bytes": s.bytes_written}))
    }
}
