//! `vigil heads`: check a model directory against its manifests, and score features with it on
//! either runtime (the cross-backend tests and offline scoring use `eval`).

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use serde_json::{json, Value};
use vigil::heads::{Backend, ModelDir};

use super::outln;
use crate::Failure;

#[derive(Subcommand, Debug)]
pub enum HeadsCommand {
    /// Load every head of a model directory and check it against its manifest (SHA-256, input
    /// and output names and shapes, and with --model-id the frames' model_id); print what each
    /// head reads and writes.
    Check(CheckArgs),
    /// Score pooled features with every head of a model directory: reads a JSON file
    /// {"episodes": [[[f32; D] per step] per episode]} and prints each head's first output per
    /// step, the streaming heads restarted at each episode.
    Eval(EvalArgs),
}

/// The runtime that executes the heads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum BackendName {
    /// tract, built into vigil.
    Tract,
    /// ONNX Runtime loaded from --ort-lib (or ORT_DYLIB_PATH).
    Onnxruntime,
}

#[derive(Args, Debug)]
pub struct RuntimeArgs {
    /// Model directory (probe.json, safe_mlp.json, safe_lstm.json and their ONNX files).
    pub dir: PathBuf,
    /// Runtime for the heads.
    #[arg(long, value_enum, default_value = "tract")]
    pub backend: BackendName,
    /// ONNX Runtime shared library (for --backend onnxruntime; default: $ORT_DYLIB_PATH).
    #[arg(long)]
    pub ort_lib: Option<PathBuf>,
    /// The frames' model_id (16 hex digits): refuse heads trained on another model.
    #[arg(long, value_parser = model_id)]
    pub model_id: Option<u64>,
}

#[derive(Args, Debug)]
pub struct CheckArgs {
    #[command(flatten)]
    pub runtime: RuntimeArgs,
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    #[command(flatten)]
    pub runtime: RuntimeArgs,
    /// JSON file of features: {"episodes": [[[f32; D], ...], ...]}.
    #[arg(long)]
    pub features: PathBuf,
}

fn model_id(s: &str) -> Result<u64, String> {
    (s.len() == 16)
        .then(|| u64::from_str_radix(s, 16).ok())
        .flatten()
        .ok_or_else(|| format!("{s:?} is not 16 hex digits"))
}

pub fn run(c: HeadsCommand) -> Result<(), Failure> {
    match c {
        HeadsCommand::Check(a) => check(&a),
        HeadsCommand::Eval(a) => eval(&a),
    }
}

fn backend(a: &RuntimeArgs) -> Result<Backend, Failure> {
    backend_of(a.backend, a.ort_lib.as_deref())
}

/// The backend `name` names; ONNX Runtime from `lib`, else $ORT_DYLIB_PATH (missing: exit 2).
pub fn backend_of(name: BackendName, lib: Option<&std::path::Path>) -> Result<Backend, Failure> {
    Ok(match name {
        BackendName::Tract => Backend::Tract,
        BackendName::Onnxruntime => {
            let lib = lib
                .map(PathBuf::from)
                .or_else(|| std::env::var_os("ORT_DYLIB_PATH").map(PathBuf::from))
                .ok_or_else(|| {
                    Failure::usage(anyhow::anyhow!(
                        "--backend onnxruntime needs --ort-lib PATH or ORT_DYLIB_PATH"
                    ))
                })?;
            Backend::OnnxRuntime(lib)
        }
    })
}

/// Loads (and with --model-id, checks) the directory; every refusal is bad input: exit 2.
fn load(a: &RuntimeArgs) -> Result<ModelDir, Failure> {
    let dir = ModelDir::load(&a.dir, &backend(a)?).map_err(Failure::usage)?;
    if let Some(id) = a.model_id {
        dir.check_model_id(id).map_err(Failure::usage)?;
    }
    Ok(dir)
}

fn check(a: &CheckArgs) -> Result<(), Failure> {
    let dir = load(&a.runtime)?;
    for h in &dir.heads {
        let m = h.manifest();
        let ports = |ps: &[vigil::heads::manifest::Port]| -> Vec<Value> {
            ps.iter()
                .map(|p| json!({"name": p.name, "shape": p.shape}))
                .collect()
        };
        let line = json!({
            "head": m.kind,
            "backend": a.runtime.backend.to_possible_value().map(|v| v.get_name().to_string()),
            "model_id": m.model_id,
            "profile": m.profile,
            "layer": m.layer,
            "dim": h.dim(),
            "streaming": h.streaming(),
            "inputs": ports(&m.inputs),
            "outputs": ports(&m.outputs),
        });
        outln!("{line}");
    }
    Ok(())
}

fn read_features(path: &Path) -> Result<Vec<Vec<Vec<f32>>>, Failure> {
    #[derive(serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Features {
        episodes: Vec<Vec<Vec<f32>>>,
    }
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading {}", path.display()))
        .map_err(Failure::usage)?;
    let f: Features = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a features file", path.display()))
        .map_err(Failure::usage)?;
    Ok(f.episodes)
}

fn eval(a: &EvalArgs) -> Result<(), Failure> {
    let episodes = read_features(&a.features)?;
    let mut dir = load(&a.runtime)?;
    let mut scores = serde_json::Map::new();
    for h in &mut dir.heads {
        let mut per_episode = Vec::with_capacity(episodes.len());
        for (e, steps) in episodes.iter().enumerate() {
            h.reset();
            let mut out = Vec::with_capacity(steps.len());
            for (t, x) in steps.iter().enumerate() {
                let y = h
                    .run(x)
                    .with_context(|| format!("episode {e}, step {t}"))
                    .map_err(Failure::usage)?;
                out.push(y.to_vec());
            }
            per_episode.push(out);
        }
        scores.insert(h.kind().to_string(), json!(per_episode));
    }
    let backend = a
        .runtime
        .backend
        .to_possible_value()
        .map(|v| v.get_name().to_string());
    outln!("{}", json!({"backend": backend, "heads": scores}));
    Ok(())
}
