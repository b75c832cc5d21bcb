//! One head loaded for inference: its validated manifest and its graph on the process's backend
//! ([`super::engine`]), with the input tensors it reuses every call.
//!
//! [`Head::load`] reads `<kind>.json`, loads the ONNX file it names, and refuses the pair unless
//! the file's SHA-256, input and output names and shapes match the manifest. A call copies one
//! step's pooled features into the preallocated input tensor, runs the graph and copies the
//! first output into a preallocated buffer; a streaming head (the SAFE LSTM) also copies its new
//! state into the state inputs, so the next call continues the episode and [`Head::reset`] starts
//! a new one. What the backend itself allocates per call is measured in `perf/` (`heads_latency`)
//! and bounded by `tests/alloc`.

use std::path::{Path, PathBuf};

use super::backend::{self, Backend, BackendError};
use super::engine::{Engine, LoadError};
use super::manifest::{Manifest, ManifestError};

/// Why a head could not be loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum HeadError {
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    #[error(transparent)]
    Backend(#[from] BackendError),
    #[error("{p}: {source}", p = .path.display())]
    ReadOnnx {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{p}: {backend} cannot load the graph: {detail}", p = .path.display())]
    Session {
        path: PathBuf,
        backend: &'static str,
        detail: String,
    },
    #[error("{p}: {detail}", p = .path.display())]
    Interface { path: PathBuf, detail: String },
    #[error("{kind}: {got} features, the head reads {want}")]
    Dims {
        kind: String,
        got: usize,
        want: usize,
    },
    #[error("{kind}: feature {index} is {value}: a head scores finite features only")]
    NonFinite {
        kind: String,
        index: usize,
        value: f32,
    },
    #[error("{kind}: the {backend} run failed: {detail}")]
    Run {
        kind: String,
        backend: &'static str,
        detail: String,
    },
}

/// A loaded head, ready to score one step per call.
pub struct Head {
    manifest: Manifest,
    model_id: u64,
    path: PathBuf,
    backend: &'static str,
    /// The graph, with the features input, then (streaming heads) the state inputs, in the
    /// graph's order.
    engine: Engine,
    /// For each state input, the index of the output that feeds it.
    state_from: Vec<usize>,
    out: Vec<f32>,
}

impl Head {
    /// Loads the head whose manifest is `manifest_path` on `backend`.
    pub fn load(manifest_path: &Path, backend: &Backend) -> Result<Head, HeadError> {
        backend::init(backend)?;
        let (manifest, model_id) = Manifest::read(manifest_path)?;
        let onnx_path = manifest_path
            .parent()
            .unwrap_or(Path::new("."))
            .join(&manifest.onnx);
        let bytes = std::fs::read(&onnx_path).map_err(|source| HeadError::ReadOnnx {
            path: onnx_path.clone(),
            source,
        })?;
        let (engine, ins, outs) = Engine::load(backend, &bytes).map_err(|e| match e {
            LoadError::Session(detail) => HeadError::Session {
                path: onnx_path.clone(),
                backend: backend.name(),
                detail,
            },
            LoadError::Interface(detail) => HeadError::Interface {
                path: manifest_path.to_path_buf(),
                detail,
            },
        })?;
        manifest.check_onnx(manifest_path, &onnx_path, &bytes, &ins, &outs)?;
        let state_from = state_outputs(&manifest).map_err(|detail| HeadError::Interface {
            path: manifest_path.to_path_buf(),
            detail,
        })?;
        let width = manifest.outputs[0].shape.iter().product::<i64>().max(0) as usize;
        Ok(Head {
            model_id,
            path: manifest_path.to_path_buf(),
            backend: backend.name(),
            engine,
            state_from,
            out: vec![0.0; width],
            manifest,
        })
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    pub fn kind(&self) -> &str {
        &self.manifest.kind
    }

    /// Features per call (the pooled hidden state's width).
    pub fn dim(&self) -> usize {
        self.engine.input(0).len()
    }

    /// The `model_id` the head was trained on.
    pub fn model_id(&self) -> u64 {
        self.model_id
    }

    /// Refuses frames whose `model_id` is not the head's.
    pub fn check_model_id(&self, frames: u64) -> Result<(), HeadError> {
        Ok(self
            .manifest
            .check_model_id(&self.path, self.model_id, frames)?)
    }

    /// Whether the head carries state from step to step (call [`Head::reset`] per episode).
    pub fn streaming(&self) -> bool {
        !self.state_from.is_empty()
    }

    /// Values of the state a streaming head carries from call to call (its state inputs in
    /// order, flattened); 0 for a stateless head.
    pub fn state_len(&self) -> usize {
        (1..self.engine.input_count())
            .map(|i| self.engine.input(i).len())
            .sum()
    }

    /// Sets the state the next call starts from (`state_len` values, as [`Head::state_into`]
    /// wrote them): a caller that keeps several candidate histories — the sidecar scoring
    /// re-runs of a step — restores the one it scores from.
    pub fn set_state(&mut self, from: &[f32]) -> Result<(), HeadError> {
        if from.len() != self.state_len() {
            return Err(HeadError::Dims {
                kind: self.manifest.kind.clone(),
                got: from.len(),
                want: self.state_len(),
            });
        }
        let mut at = 0;
        for i in 1..self.engine.input_count() {
            let dst = self.engine.input_mut(i);
            dst.copy_from_slice(&from[at..at + dst.len()]);
            at += dst.len();
        }
        Ok(())
    }

    /// Writes the state the last call left (what the next call would start from) into the
    /// first `state_len` values of `to`.
    pub fn state_into(&self, to: &mut [f32]) {
        let mut at = 0;
        for i in 1..self.engine.input_count() {
            let src = self.engine.input(i);
            if let Some(dst) = to.get_mut(at..at + src.len()) {
                dst.copy_from_slice(src);
            }
            at += src.len();
        }
    }

    /// Starts a new episode: the state goes back to zeros.
    pub fn reset(&mut self) {
        for i in 1..self.engine.input_count() {
            self.engine.input_mut(i).fill(0.0);
        }
    }

    /// Scores one step: returns the first output (the probe's target in metres, a SAFE head's
    /// p_fail). Non-finite or wrongly sized features are refused before the graph runs, and the
    /// state stays as it was.
    pub fn run(&mut self, features: &[f32]) -> Result<&[f32], HeadError> {
        let kind = || self.manifest.kind.clone();
        if features.len() != self.dim() {
            return Err(HeadError::Dims {
                kind: kind(),
                got: features.len(),
                want: self.dim(),
            });
        }
        if let Some((index, &value)) = features.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(HeadError::NonFinite {
                kind: kind(),
                index,
                value,
            });
        }
        self.engine.input_mut(0).copy_from_slice(features);
        let Head {
            engine,
            state_from,
            out,
            backend,
            manifest,
            ..
        } = self;
        engine
            .run(out, state_from)
            .map_err(|detail| HeadError::Run {
                kind: manifest.kind.clone(),
                backend,
                detail,
            })?;
        Ok(&self.out)
    }
}

/// For a streaming manifest, which output feeds each state input (inputs after the first);
/// without `state`, the head must have one input.
fn state_outputs(m: &Manifest) -> Result<Vec<usize>, String> {
    let Some(state) = &m.state else {
        return if m.inputs.len() == 1 {
            Ok(Vec::new())
        } else {
            Err(format!(
                "{} inputs and no `state`: only a streaming head has more than one",
                m.inputs.len()
            ))
        };
    };
    if state.inputs.len() != state.outputs.len() || state.initial != "zeros" {
        return Err("`state` needs as many outputs as inputs and `initial` \"zeros\"".into());
    }
    let names: Vec<&str> = m.inputs[1..].iter().map(|p| p.name.as_str()).collect();
    if names != state.inputs.iter().map(String::as_str).collect::<Vec<_>>() || names.len() > 2 {
        return Err(format!(
            "`state.inputs` {:?} must be the inputs after the features, {names:?} (two at most)",
            state.inputs
        ));
    }
    state
        .outputs
        .iter()
        .zip(&m.inputs[1..])
        .map(|(o, input)| {
            let i = m
                .outputs
                .iter()
                .position(|p| &p.name == o)
                .filter(|&i| i > 0)
                .ok_or_else(|| format!("state output {o:?} is not an output after the score"))?;
            if m.outputs[i].shape != input.shape {
                return Err(format!(
                    "state output {o:?} has shape {:?}, input {:?} {:?}",
                    m.outputs[i].shape, input.name, input.shape
                ));
            }
            Ok(i)
        })
        .collect()
}
