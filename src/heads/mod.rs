//! The learned monitors — the 3D-target probe and the SAFE heads — run on tract or ONNX Runtime
//! (docs/MONITORS.md §1, §3). A model directory holds each head as `<kind>.onnx` beside its
//! `vigil.model/1` manifest `<kind>.json` (written by `python -m vigil_train`, or by any framework
//! that keeps the contract in `monitor-models/README.md`).
//!
//! Data flow: [`backend::init`] picks the runtime once per process (tract built in, or ONNX
//! Runtime from a shared library); [`ModelDir::load`] reads every manifest of a directory and
//! loads each [`Head`], refusing any whose ONNX file, interface or `model_id` does not match
//! its manifest; the caller then feeds each step's pooled features to [`Head::run`].

pub mod backend;
mod engine;
mod ffi;
pub mod manifest;
mod run;
mod tract;

use std::path::{Path, PathBuf};

pub use backend::{Backend, BackendError};
pub use manifest::{Manifest, ManifestError};
pub use run::{Head, HeadError};

/// The heads vigil knows, by manifest file name.
pub const KINDS: [&str; 3] = ["probe", "safe_mlp", "safe_lstm"];

/// Why a model directory could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ModelDirError {
    #[error("{p}: no head manifest (probe.json, safe_mlp.json or safe_lstm.json)", p = .0.display())]
    Empty(PathBuf),
    #[error(transparent)]
    Head(#[from] HeadError),
    #[error("{p}: the manifest's kind is {found:?}, its file name says {expected:?}", p = .path.display())]
    Kind {
        path: PathBuf,
        expected: String,
        found: String,
    },
}

/// The heads of one model directory.
pub struct ModelDir {
    pub dir: PathBuf,
    pub heads: Vec<Head>,
}

impl ModelDir {
    /// Loads every known head found in `dir` on `backend`.
    pub fn load(dir: &Path, backend: &Backend) -> Result<ModelDir, ModelDirError> {
        let mut heads = Vec::new();
        for kind in KINDS {
            let path = dir.join(format!("{kind}.json"));
            if !path.exists() {
                continue;
            }
            let head = Head::load(&path, backend)?;
            if head.kind() != kind {
                return Err(ModelDirError::Kind {
                    path,
                    expected: kind.into(),
                    found: head.kind().into(),
                });
            }
            heads.push(head);
        }
        if heads.is_empty() {
            return Err(ModelDirError::Empty(dir.to_path_buf()));
        }
        Ok(ModelDir {
            dir: dir.to_path_buf(),
            heads,
        })
    }

    /// Refuses frames of another model than every head's.
    pub fn check_model_id(&self, frames: u64) -> Result<(), HeadError> {
        self.heads.iter().try_for_each(|h| h.check_model_id(frames))
    }

    pub fn head_mut(&mut self, kind: &str) -> Option<&mut Head> {
        self.heads.iter_mut().find(|h| h.kind() == kind)
    }
}
