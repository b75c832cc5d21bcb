//! `vigil attn-select` over logs the offline simulator writes with `--tensors all`: it finds the
//! layer and head the simulator designates (read here from `truth`, which attn-select itself
//! never reads), on a one-camera GQA profile and on pi0's three cameras (two on the wrist,
//! posed per step by `robot_state`) with one KV head; the file it writes loads back; logs
//! without attention tensors and bad flags exit 2 with the reason.

use crate::common;
use crate::logs;

use std::collections::BTreeSet;
use std::path::Path;

use common::Env;
use ipc_schemas::{QActHeader, Signal, TruthHeader};
use logs::out_dir;
use serde_json::Value;
use vigil::attention_select::choice::AttentionChoice;
use vigil::logfile::codec::Codec;
use vigil::logfile::reader::{ChannelInfo, LogReader, MessageMeta, Visitor};

/// What the simulator designates, from `truth`, and each layer's `q_act` model_id.
#[derive(Default)]
struct Truth {
    designated: BTreeSet<(u32, u32)>,
    model_ids: BTreeSet<(u32, u64)>,
    codec: Option<Codec>,
}

impl Visitor for Truth {
    fn message(&mut self, c: &ChannelInfo, _: MessageMeta, data: &[u8]) -> Result<(), String> {
        let codec = self.codec.as_ref().ok_or("codec")?;
        match c.signal {
            Some(Signal::Truth) => {
                let f = codec
                    .decode_frame(Signal::Truth, data)
                    .map_err(|e| e.to_string())?;
                let h: TruthHeader =
                    bytemuck::try_pod_read_unaligned(&f.header).map_err(|e| e.to_string())?;
                self.designated
                    .insert((h.attention_layer, h.attention_head));
            }
            Some(Signal::QAct) => {
                let f = codec
                    .decode_frame(Signal::QAct, data)
                    .map_err(|e| e.to_string())?;
                let h: QActHeader =
                    bytemuck::try_pod_read_unaligned(&f.header).map_err(|e| e.to_string())?;
                self.model_ids.insert((h.layer, h.common.model_id));
            }
            _ => {}
        }
        Ok(())
    }
}

fn truth(log: &Path) -> Truth {
    let mut t = Truth {
        codec: Some(Codec::new().expect("codec")),
        ..Truth::default()
    };
    LogReader::open(log)
        .expect("open")
        .read(&mut t)
        .expect("read");
    t
}

fn offline(env: &Env, out: &Path, args: &[&str]) {
    let out_s = out.to_string_lossy().into_owned();
    let mut all = vec!["sim", "--offline", "--out", &out_s, "--prefix", &env.prefix];
    all.extend_from_slice(args);
    let o = env.vigil(&all).output().expect("vigil runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

fn select(env: &Env, log: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let (log, out) = (log.to_string_lossy(), out.to_string_lossy());
    let mut args = vec!["attn-select", &log, "--out", &out];
    args.extend_from_slice(extra);
    env.vigil(&args).output().expect("vigil runs")
}

/// Runs the whole path on `profile` and checks the choice against the simulator's truth.
fn finds_the_designated_head(test: &str, profile: &str, episodes: &str) {
    let env = Env::new(test);
    let dir = out_dir(&env);
    let log = dir.join("val.mcap");
    offline(
        &env,
        &log,
        &[
            "--profile",
            profile,
            "--episodes",
            episodes,
            "--seed",
            "7",
            "--tensors",
            "all",
        ],
    );
    let out = dir.join("attention.toml");
    let o = select(&env, &log, &out, &["--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary: Value =
        serde_json::from_slice(o.stdout.trim_ascii()).expect("one JSON object on stdout");

    let choice = AttentionChoice::load(&out).expect("attention.toml loads");
    let t = truth(&log);
    assert_eq!(t.designated.len(), 1, "{:?}", t.designated);
    let designated = *t.designated.first().expect("truth");
    assert_eq!((choice.layer, choice.head), designated, "{summary}");
    let n_heads = vigil::sim::profile::Profile::by_name(profile)
        .map(|p| p.n_heads as u32)
        .ok();
    assert_eq!(
        choice.n_heads, n_heads,
        "the layer's query heads, for the sidecar's GQA lookup"
    );
    assert_eq!(summary["layer"], choice.layer);
    assert_eq!(summary["head"], choice.head);
    // The model_id is the chosen layer's queries'.
    let id = t
        .model_ids
        .iter()
        .find(|(l, _)| *l == choice.layer)
        .map(|(_, id)| *id)
        .expect("q_act of the chosen layer");
    assert_eq!(choice.model_id(), id);
    // Every (layer, head) of the profile was ranked, and the winner stands clear.
    let layers: BTreeSet<u32> = t.model_ids.iter().map(|(l, _)| *l).collect();
    let ranking = &choice.selection.ranking;
    let heads = ranking.iter().filter(|c| c.layer == choice.layer).count();
    assert_eq!(ranking.len(), layers.len() * heads, "{ranking:?}");
    assert!(choice.selection.margin_se > 2.0, "{summary}");
    assert!(ranking[0].lift > ranking[1].lift, "{ranking:?}");
    assert!(choice.selection.counts.scored > 0);
}

#[test]
fn finds_the_designated_layer_and_head_tiny() {
    finds_the_designated_head("attnsel_tiny", "tiny", "40");
}

#[test]
fn finds_the_designated_layer_and_head_pi0_wrist_cameras_mqa() {
    finds_the_designated_head("attnsel_pi0", "pi0", "6");
}

#[test]
fn logs_without_attention_and_bad_flags_exit_2() {
    let env = Env::new("attnsel_bad");
    let dir = out_dir(&env);
    let log = dir.join("pooled.mcap");
    offline(
        &env,
        &log,
        &[
            "--profile",
            "tiny",
            "--episodes",
            "3",
            "--tensors",
            "pooled",
        ],
    );
    let out = dir.join("attention.toml");
    let o = select(&env, &log, &out, &[]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--tensors all"), "{err}");
    assert!(!out.exists());

    let o = select(&env, &dir.join("missing.mcap"), &out, &[]);
    assert_eq!(o.status.code(), Some(2));
    let not_mcap = dir.join("not.mcap");
    std::fs::write(&not_mcap, b"hello").expect("write");
    let o = select(&env, &not_mcap, &out, &[]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("MCAP"));
    let o = select(&env, &log, &out, &["--radius-patches", "nan"]);
    assert_eq!(o.status.code(), Some(2));
}
