//! `vigil attn-select LOG...`: a thin adapter from vigil's log reader to
//! [`vigil::attention_select::Selector`]: decodes `context`, `robot_state`, `episode`, `k_vis` and
//! `q_act` frames (never `truth`), pairs each step's keys and queries per layer, prints the
//! ranking and writes the choice to `attention.toml`.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::anyhow;
use ipc_schemas::{
    Common, ContextHeader, EpisodeHeader, KVisHeader, QActHeader, RobotStateHeader, Signal, Source,
};
use serde_json::json;
use vigil::attention_select::choice::AttentionChoice;
use vigil::attention_select::maps::MapBuilder;
use vigil::attention_select::{Config, Ranking, Selector};
use vigil::diag::Level;
use vigil::logfile::codec::{Codec, Frame};
use vigil::logfile::reader::{ChannelInfo, LogReader, MessageMeta, Visitor};

use super::{emit, outln, parse_source};
use crate::Failure;

/// Choose the attention layer and head: rank every (layer, head) by its attention mass on the
/// target region — the tool position at each successful episode's first gripper close,
/// projected into every camera — over the approach steps of rollouts logged with
/// `--tensors all`, and write the best to an `attention.toml` the sidecar reads.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Logs with `q_act` and `k_vis` tensors (`vigil record --tensors all`, or `vigil sim
    /// --offline --tensors all`), read in the order given.
    #[arg(required = true)]
    pub logs: Vec<PathBuf>,
    /// Where to write the choice (`attention.toml` in the sidecar's model directory).
    #[arg(long)]
    pub out: PathBuf,
    /// The model source whose frames are read: base or strong.
    #[arg(long, default_value = "base", value_parser = parse_source)]
    pub source: Source,
    /// Target region Ω: patches within this many patch widths of the projected target.
    #[arg(long, default_value_t = 1.5, value_parser = radius)]
    pub radius_patches: f32,
    /// Rows of the ranking to print.
    #[arg(long, default_value_t = 8)]
    pub top: usize,
    /// Print the result as one JSON object.
    #[arg(long)]
    pub json: bool,
}

fn radius(s: &str) -> Result<f32, String> {
    super::bounded_f32(s, 0.0, 64.0, " patches")
}

/// Largest number of steps kept waiting for their other half (keys or queries).
const MAX_PENDING: usize = 256;

/// Why frames were skipped, with a count and the first message of each reason.
#[derive(Default)]
struct Skipped(BTreeMap<&'static str, (u64, String)>);

impl Skipped {
    fn add(&mut self, why: &'static str, detail: impl FnOnce() -> String) {
        let e = self.0.entry(why).or_insert_with(|| (0, detail()));
        e.0 += 1;
    }
}

struct Reader {
    codec: Codec,
    source: Source,
    builder: MapBuilder,
    selector: Selector,
    /// A step's first half by (episode, step, layer): keys or queries.
    pending: BTreeMap<(u64, u64, u32), Frame>,
    skipped: Skipped,
}

fn header<H: bytemuck::Pod>(f: &Frame) -> Option<H> {
    bytemuck::try_pod_read_unaligned(&f.header).ok()
}

fn tensor<'a>(f: &'a Frame, name: &str) -> &'a [u8] {
    f.tensors
        .iter()
        .find(|t| t.name == name)
        .map_or(&[][..], |t| &t.data[..])
}

impl Reader {
    fn pair(&mut self, common: Common, layer: u32, f: Frame) {
        if !self.selector.wants(common.episode) {
            return;
        }
        let key = (common.episode, common.step, layer);
        let Some(other) = self.pending.remove(&key) else {
            if self.pending.len() >= MAX_PENDING {
                self.pending.pop_first();
                self.skipped.add("unpaired", || {
                    "a step's keys or queries never arrived".into()
                });
            }
            self.pending.insert(key, f);
            return;
        };
        let (k, q) = match (f.signal, other.signal) {
            (Signal::KVis, Signal::QAct) => (f, other),
            (Signal::QAct, Signal::KVis) => (other, f),
            _ => {
                self.skipped.add("duplicate", || {
                    format!("two {} frames for one step", f.signal.as_str())
                });
                self.pending.insert(key, f);
                return;
            }
        };
        let (Some(kh), Some(qh)) = (header::<KVisHeader>(&k), header::<QActHeader>(&q)) else {
            self.skipped
                .add("header", || "a header of the wrong size".into());
            return;
        };
        let maps = self.builder.maps(
            &kh,
            (tensor(&k, "k"), tensor(&k, "positions")),
            &qh,
            (tensor(&q, "q"), tensor(&q, "positions"), tensor(&q, "lse")),
        );
        match maps {
            Ok(m) => self
                .selector
                .maps(common.episode, common.step, common.t_capture_ns, m),
            Err(e) => self.skipped.add("maps", || e.to_string()),
        }
    }
}

impl Visitor for Reader {
    fn message(&mut self, c: &ChannelInfo, _: MessageMeta, data: &[u8]) -> Result<(), String> {
        let Some(signal) = c.signal else {
            return Ok(());
        };
        if !matches!(
            signal,
            Signal::Context
                | Signal::RobotState
                | Signal::Episode
                | Signal::KVis
                | Signal::QAct
                | Signal::Action
        ) {
            return Ok(());
        }
        let f = match self.codec.decode_frame(signal, data) {
            Ok(f) => f,
            Err(e) => {
                self.skipped.add("decode", || format!("{}: {e}", c.topic));
                return Ok(());
            }
        };
        let common = f.header.get(..size_of::<Common>());
        let Some(common) = common.and_then(|b| bytemuck::try_pod_read_unaligned::<Common>(b).ok())
        else {
            self.skipped
                .add("header", || format!("{}: short header", c.topic));
            return Ok(());
        };
        let ours = common.source == u32::from(self.source);
        match signal {
            Signal::Context if ours => match header::<ContextHeader>(&f) {
                Some(h) => self.selector.context(&h),
                None => self.skipped.add("header", || "context".into()),
            },
            Signal::Action if ours => self.selector.action(common.model_id),
            Signal::RobotState => match header::<RobotStateHeader>(&f) {
                Some(h) => self.selector.robot_state(&h),
                None => self.skipped.add("header", || "robot_state".into()),
            },
            Signal::Episode => match header::<EpisodeHeader>(&f) {
                Some(h) => self.selector.episode(&h),
                None => self.skipped.add("header", || "episode".into()),
            },
            // Re-runs repeat a step; the first attempt is the policy's own.
            Signal::KVis | Signal::QAct if ours && common.attempt == 0 => {
                let layer = match signal {
                    Signal::KVis => header::<KVisHeader>(&f).map(|h| h.layer),
                    _ => header::<QActHeader>(&f).map(|h| h.layer),
                };
                match layer {
                    Some(layer) => self.pair(common, layer, f),
                    None => self.skipped.add("header", || c.topic.clone()),
                }
            }
            _ => {}
        }
        Ok(())
    }
}

pub fn run(a: &Args) -> Result<(), Failure> {
    let cfg = Config {
        radius_patches: a.radius_patches,
        ..Config::default()
    };
    let mut reader = Reader {
        codec: Codec::new().map_err(|e| anyhow!("log codec: {e}"))?,
        source: a.source,
        builder: MapBuilder::default(),
        selector: Selector::new(cfg),
        pending: BTreeMap::new(),
        skipped: Skipped::default(),
    };
    for path in &a.logs {
        let mut log = LogReader::open(path).map_err(Failure::usage)?;
        let report = log.read(&mut reader).map_err(Failure::usage)?;
        if let Some(why) = &report.stopped {
            vigil::diag!(
                Level::Warn,
                "attn-select",
                "{}: read stopped early: {why}",
                path.display()
            );
        }
    }
    for (why, (n, first)) in &reader.skipped.0 {
        vigil::diag!(
            Level::Warn,
            "attn-select",
            "skipped {n} frame(s) ({why}), first: {first}"
        );
    }
    let ranking = reader.selector.finish().map_err(Failure::usage)?;
    let choice = AttentionChoice::from_ranking(&ranking, a.radius_patches, &a.logs)
        .ok_or_else(|| Failure::usage(anyhow!("no candidate was scored")))?;
    choice.save(&a.out)?;
    report(a, &ranking, &choice);
    Ok(())
}

fn report(a: &Args, r: &Ranking, choice: &AttentionChoice) {
    if a.json {
        emit(&json!({
            "layer": choice.layer,
            "head": choice.head,
            "model_id": choice.model_id,
            "margin_se": r.margin_se,
            "radius_patches": choice.radius_patches,
            "out": a.out.display().to_string(),
            "counts": r.counts,
            "ranking": r.candidates,
        }));
        return;
    }
    outln!(
        "{:>4}  {:>5}  {:>4}  {:>16}  {:>6}  {:>5}  {:>8}",
        "rank",
        "layer",
        "head",
        "mass ± se",
        "lift",
        "share",
        "episodes"
    );
    for (i, c) in r.candidates.iter().take(a.top).enumerate() {
        let share = c.share.map_or("-".into(), |s| format!("{s:.3}"));
        outln!(
            "{:>4}  {:>5}  {:>4}  {:>8.4} ± {:<6.4}  {:>6.2}  {:>5}  {:>8}",
            i + 1,
            c.layer,
            c.head,
            c.mass,
            c.mass_se,
            c.lift,
            share,
            c.episodes
        );
    }
    outln!(
        "chose layer {} head {} (margin {:.1} standard errors over the runner-up; {} of {} \
         successful episodes scored) -> {}",
        choice.layer,
        choice.head,
        r.margin_se,
        r.counts.scored,
        r.counts.successful,
        a.out.display()
    );
}
