//! Episodes from vigil logs: the `monitor` results (live ones, or a replay's), the `episode`
//! end frames' outcomes and, when the simulator ran, the `truth` frames' failure modes — read
//! with the log reader and reduced to [`Episode`]s for calibration. Episode ids repeat across
//! runs, so an episode is keyed by its run (the `vigil.run` record's recorder pid and start
//! time, which the files of a rotated set share; else the file) and its id.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use ipc_schemas::*;
use serde::Serialize;

use super::Episode;
use crate::logfile::codec::Codec;
use crate::logfile::meta;
use crate::logfile::reader::{
    run_metadata, ChannelInfo, LogReader, MessageMeta, ReadError, Visitor,
};

/// Why logs could not be read into episodes.
#[derive(Debug, thiserror::Error)]
pub enum LogsError {
    #[error("{path}: {source}", path = .path.display())]
    Read {
        path: PathBuf,
        source: Box<ReadError>,
    },
    #[error("{}: no `{}` record: not a vigil log", .0.display(), meta::RUN)]
    NotVigil(PathBuf),
    #[error("{0}")]
    Codec(String),
    #[error("the logs hold no `monitor` results of the base VLA (was a sidecar running, or replay them first)")]
    NoResults,
    #[error("none of the {0} episodes with results has an outcome (`episode` end frame with success or failure): record the episode events, or label them")]
    NoOutcomes(usize),
}

/// What the logs held, and what was left out.
#[derive(Debug, Default, Serialize)]
pub struct Collected {
    #[serde(skip)]
    pub episodes: Vec<Episode>,
    /// Per run, the `model_id`s the base VLA's frames carried (the recorder's `vigil.model`
    /// records; a replay's run record): empty when the log does not say.
    pub models: BTreeMap<String, BTreeSet<u64>>,
    /// Episodes with results but no outcome (no end frame, or `unknown`): left out.
    pub without_outcome: usize,
    /// Frames that could not be decoded: left out, counted.
    pub unreadable: u64,
    pub files: usize,
}

#[derive(Default)]
struct Pending {
    results: Vec<MonitorHeader>,
    outcome: Option<Outcome>,
    mode: Option<FailureMode>,
}

struct Reading<'a> {
    codec: &'a Codec,
    run: String,
    episodes: &'a mut BTreeMap<(String, u64), Pending>,
    models: BTreeSet<u64>,
    unreadable: &'a mut u64,
}

fn read<H: bytemuck::Pod>(bytes: &[u8]) -> Option<H> {
    bytemuck::try_pod_read_unaligned(bytes.get(..core::mem::size_of::<H>())?).ok()
}

impl Visitor for Reading<'_> {
    fn metadata(&mut self, name: &str, map: &BTreeMap<String, String>) -> Result<(), String> {
        if name == meta::MODEL && map.get("source").map(String::as_str) == Some("base") {
            let id = map.get("model_id").map(|s| s.trim_start_matches("0x"));
            if let Some(m) = id.and_then(|h| u64::from_str_radix(h, 16).ok()) {
                self.models.insert(m);
            }
        }
        Ok(())
    }

    fn message(&mut self, c: &ChannelInfo, _: MessageMeta, data: &[u8]) -> Result<(), String> {
        if c.metadata.get(meta::KIND).map(String::as_str) != Some("frame") {
            return Ok(());
        }
        let Some(signal @ (Signal::Monitor | Signal::Episode | Signal::Truth | Signal::Hidden)) =
            c.signal
        else {
            return Ok(());
        };
        let Ok(header) = self.codec.decode_frame_header(signal, data) else {
            *self.unreadable += 1;
            return Ok(());
        };
        let key = |ep: u64| (self.run.clone(), ep);
        match signal {
            Signal::Monitor => match read::<MonitorHeader>(&header) {
                Some(m) if m.common.source == Source::Base as u32 && m.common.attempt == 0 => {
                    self.episodes
                        .entry(key(m.common.episode))
                        .or_default()
                        .results
                        .push(m);
                }
                Some(_) => {}
                None => *self.unreadable += 1,
            },
            Signal::Episode => match read::<EpisodeHeader>(&header) {
                Some(h) if EpisodeEvent::try_from(h.event) == Ok(EpisodeEvent::End) => {
                    self.episodes
                        .entry(key(h.common.episode))
                        .or_default()
                        .outcome = Outcome::try_from(h.outcome).ok();
                }
                Some(_) => {}
                None => *self.unreadable += 1,
            },
            _ => match read::<TruthHeader>(&header) {
                Some(t) if t.common.source == Source::Base as u32 => {
                    let p = self.episodes.entry(key(t.common.episode)).or_default();
                    if p.mode.is_none() {
                        p.mode = FailureMode::try_from(t.failure_mode).ok();
                    }
                }
                Some(_) => {}
                None => *self.unreadable += 1,
            },
        }
        Ok(())
    }
}

/// The group an episode calibrates or is evaluated in.
pub fn group(success: bool, mode: Option<FailureMode>) -> String {
    match (success, mode) {
        (true, None | Some(FailureMode::None)) => "clean".into(),
        (false, None) => "failure".into(),
        (false, Some(FailureMode::None)) => "none_failed".into(),
        (_, Some(m)) => m.as_str().into(),
    }
}

/// Reads every log of `paths` into episodes, in (run, episode) order.
pub fn collect(paths: &[PathBuf], lift_window: u32) -> Result<Collected, LogsError> {
    let codec = Codec::new().map_err(|e| LogsError::Codec(e.to_string()))?;
    let mut episodes = BTreeMap::new();
    let mut runs: BTreeMap<String, BTreeSet<u64>> = BTreeMap::new();
    let mut unreadable = 0;
    for path in paths {
        let err = |source| LogsError::Read {
            path: path.clone(),
            source: Box::new(source),
        };
        let run = run_metadata(path).map_err(err)?;
        if run.is_empty() {
            return Err(LogsError::NotVigil(path.clone()));
        }
        // A recorder's files (a rotated set too) share its pid and start time; a derived log
        // (a replay, `vigil sim --offline`) has neither and is a run of its own.
        let id = match (run.get("pid"), run.get("started_unix_ns")) {
            (Some(pid), Some(t)) => format!("{pid}-{t}"),
            _ => path.display().to_string(),
        };
        let mut v = Reading {
            codec: &codec,
            run: id.clone(),
            episodes: &mut episodes,
            models: BTreeSet::new(),
            unreadable: &mut unreadable,
        };
        read_one(path, &mut v).map_err(err)?;
        // A replay's output holds no VLA frames: its run record names what they were.
        let named = run
            .get(meta::MODEL_IDS)
            .into_iter()
            .flat_map(|s| s.split(','));
        v.models
            .extend(named.filter_map(|h| u64::from_str_radix(h, 16).ok()));
        runs.entry(id).or_default().extend(v.models);
    }
    let with_results = episodes.values().filter(|p| !p.results.is_empty()).count();
    if with_results == 0 {
        return Err(LogsError::NoResults);
    }
    let mut out = Collected {
        models: runs,
        unreadable,
        files: paths.len(),
        ..Collected::default()
    };
    for ((run, ep), p) in episodes {
        if p.results.is_empty() {
            continue;
        }
        let success = match p.outcome {
            Some(Outcome::Success) => true,
            Some(Outcome::Failure) => false,
            _ => {
                out.without_outcome += 1;
                continue;
            }
        };
        out.episodes.push(Episode::from_results(
            &run,
            ep,
            success,
            &group(success, p.mode),
            &p.results,
            lift_window,
        ));
    }
    if out.episodes.is_empty() {
        return Err(LogsError::NoOutcomes(with_results));
    }
    Ok(out)
}

fn read_one(path: &Path, v: &mut Reading<'_>) -> Result<(), ReadError> {
    LogReader::open(path)?.read(v).map(|_| ())
}
