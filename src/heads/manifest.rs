//! The manifest beside every head (`<kind>.json`, schema `vigil.model/1`, documented in
//! `monitor-models/README.md`): what the ONNX graph reads and writes, and what it was trained on.
//!
//! [`Manifest::read`] parses one; [`Manifest::check_onnx`] compares it with the ONNX file's bytes
//! (SHA-256) and with the inputs and outputs the backend reports for the loaded graph;
//! [`Manifest::check_model_id`] compares it with the `model_id` the hidden frames carry. Each
//! names the first thing that differs, so a user can tell a stale manifest from a wrong file.

use std::path::{Path, PathBuf};

use serde::Deserialize;
use sha2::{Digest, Sha256};

/// The schema this module reads.
pub const SCHEMA: &str = "vigil.model/1";

/// One tensor of the graph's interface, as the manifest states it.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Port {
    pub name: String,
    pub shape: Vec<i64>,
    pub dtype: String,
    /// What the tensor holds, in words.
    #[serde(default)]
    pub what: String,
}

/// A streaming head's state: which inputs take the previous call's which outputs.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct State {
    pub inputs: Vec<String>,
    pub outputs: Vec<String>,
    /// `zeros`: the state at an episode's first step.
    pub initial: String,
}

/// A `vigil.model/1` manifest. The descriptive parts (training, data, metrics) are kept as JSON.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub schema: String,
    /// `probe`, `safe_mlp` or `safe_lstm`.
    pub kind: String,
    /// The ONNX file, relative to the manifest.
    pub onnx: String,
    pub onnx_sha256: String,
    pub profile: Option<String>,
    /// The hidden frames' `model_id`, 16 hex digits.
    pub model_id: String,
    /// The `action` frames' `model_id` of the same model (its layer-0 id), 16 hex digits: the
    /// sidecar judges only chunks of the model the head was trained beside.
    #[serde(default)]
    pub action_model_id: Option<String>,
    pub source: String,
    pub layer: u32,
    pub tokens: Option<[u32; 2]>,
    pub inputs: Vec<Port>,
    pub outputs: Vec<Port>,
    #[serde(default)]
    pub state: Option<State>,
    #[serde(default)]
    pub normalisation: Option<serde_json::Value>,
    #[serde(default)]
    pub training: Option<serde_json::Value>,
    #[serde(default)]
    pub data: Option<serde_json::Value>,
    #[serde(default)]
    pub metrics: Option<serde_json::Value>,
    #[serde(default)]
    pub export_check_max_abs_m: Option<serde_json::Value>,
    #[serde(default)]
    pub versions: Option<serde_json::Value>,
    /// Initialisers stored in float16 (`python -m vigil_train half`) and how far that moved the
    /// outputs on logged features; absent: every weight is float32.
    #[serde(default)]
    pub precision: Option<serde_json::Value>,
}

/// Why a manifest was refused.
#[derive(Debug, thiserror::Error)]
pub enum ManifestError {
    #[error("{p}: {source}", p = .path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{p}: not a vigil.model/1 manifest: {source}", p = .path.display())]
    Parse {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{p}: schema {found:?}, this vigil reads {SCHEMA:?}", p = .path.display())]
    Schema { path: PathBuf, found: String },
    #[error("{p}: {field} {text:?} is not 16 hex digits", p = .path.display())]
    ModelIdText {
        path: PathBuf,
        field: &'static str,
        text: String,
    },
    #[error("{p}: onnx_sha256 says {manifest}, {o} hashes to {file}: the manifest and the model file do not belong together", p = .path.display(), o = .onnx.display())]
    Sha256 {
        path: PathBuf,
        onnx: PathBuf,
        manifest: String,
        file: String,
    },
    #[error("{p}: the manifest's {what} are {manifest}, the ONNX graph's are {graph}", p = .path.display())]
    Ports {
        path: PathBuf,
        what: &'static str,
        manifest: String,
        graph: String,
    },
    #[error("{p}: {detail}", p = .path.display())]
    Shape { path: PathBuf, detail: String },
    #[error("{p}: trained on model_id {manifest:016x}, the frames carry {frames:016x}: a head of another VLA (or layer, or pooling)", p = .path.display())]
    ModelId {
        path: PathBuf,
        manifest: u64,
        frames: u64,
    },
}

impl Manifest {
    /// Reads and parses `path`; checks the schema and the `model_id` text.
    pub fn read(path: &Path) -> Result<(Manifest, u64), ManifestError> {
        let text = std::fs::read_to_string(path).map_err(|source| ManifestError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let m: Manifest = serde_json::from_str(&text).map_err(|source| ManifestError::Parse {
            path: path.to_path_buf(),
            source,
        })?;
        if m.schema != SCHEMA {
            return Err(ManifestError::Schema {
                path: path.to_path_buf(),
                found: m.schema,
            });
        }
        let id = hex_id(path, "model_id", &m.model_id)?;
        if let Some(a) = &m.action_model_id {
            hex_id(path, "action_model_id", a)?;
        }
        Ok((m, id))
    }

    /// The `action` frames' `model_id` the manifest names, if it names one (checked by
    /// [`Manifest::read`]).
    pub fn action_id(&self) -> Option<u64> {
        self.action_model_id
            .as_deref()
            .and_then(|a| u64::from_str_radix(a, 16).ok())
    }

    /// Compares the manifest with the ONNX file's bytes and the graph's interface
    /// (`(name, shape)` of each input and output, in order, as the backend reports them).
    pub fn check_onnx(
        &self,
        path: &Path,
        onnx_path: &Path,
        bytes: &[u8],
        inputs: &[(String, Vec<i64>)],
        outputs: &[(String, Vec<i64>)],
    ) -> Result<(), ManifestError> {
        let file = hex::encode(Sha256::digest(bytes));
        if !file.eq_ignore_ascii_case(&self.onnx_sha256) {
            return Err(ManifestError::Sha256 {
                path: path.to_path_buf(),
                onnx: onnx_path.to_path_buf(),
                manifest: self.onnx_sha256.clone(),
                file,
            });
        }
        for (what, ports, graph) in [
            ("inputs", &self.inputs, inputs),
            ("outputs", &self.outputs, outputs),
        ] {
            let stated: Vec<(String, Vec<i64>)> = ports
                .iter()
                .map(|p| (p.name.clone(), p.shape.clone()))
                .collect();
            if stated != graph {
                return Err(ManifestError::Ports {
                    path: path.to_path_buf(),
                    what,
                    manifest: describe(&stated),
                    graph: describe(graph),
                });
            }
            if let Some(p) = ports.iter().find(|p| p.dtype != "float32") {
                return Err(ManifestError::Shape {
                    path: path.to_path_buf(),
                    detail: format!("{what} {:?} is {}: heads take float32", p.name, p.dtype),
                });
            }
        }
        Ok(())
    }

    /// Refuses frames of another model than the one the head was trained on.
    pub fn check_model_id(&self, path: &Path, mine: u64, frames: u64) -> Result<(), ManifestError> {
        if mine == frames {
            Ok(())
        } else {
            Err(ManifestError::ModelId {
                path: path.to_path_buf(),
                manifest: mine,
                frames,
            })
        }
    }
}

/// A `model_id` written as 16 hex digits.
fn hex_id(path: &Path, field: &'static str, text: &str) -> Result<u64, ManifestError> {
    (text.len() == 16)
        .then(|| u64::from_str_radix(text, 16).ok())
        .flatten()
        .ok_or_else(|| ManifestError::ModelIdText {
            path: path.to_path_buf(),
            field,
            text: text.to_string(),
        })
}

fn describe(ports: &[(String, Vec<i64>)]) -> String {
    let parts: Vec<String> = ports.iter().map(|(n, s)| format!("{n} {s:?}")).collect();
    format!("[{}]", parts.join(", "))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn manifest(
        edit: impl FnOnce(&mut serde_json::Value),
    ) -> Result<(Manifest, u64), ManifestError> {
        let mut v = serde_json::json!({
            "schema": SCHEMA, "kind": "safe_mlp", "onnx": "safe_mlp.onnx",
            "onnx_sha256": hex::encode(Sha256::digest(b"graph")), "profile": "tiny",
            "model_id": "00000000000000ff", "source": "base", "layer": 2, "tokens": null,
            "inputs": [{"name": "hidden_pooled", "shape": [1, 4], "dtype": "float32"}],
            "outputs": [{"name": "p_fail", "shape": [1, 1], "dtype": "float32"}],
        });
        edit(&mut v);
        let dir = std::env::temp_dir().join(format!("vigil-manifest-{}", std::process::id()));
        std::fs::create_dir_all(&dir).map_err(|source| ManifestError::Read {
            path: dir.clone(),
            source,
        })?;
        let path = dir.join(format!(
            "{}.json",
            xxhash_rust::xxh3::xxh3_64(v.to_string().as_bytes())
        ));
        std::fs::write(&path, v.to_string()).map_err(|source| ManifestError::Read {
            path: path.clone(),
            source,
        })?;
        Manifest::read(&path)
    }

    fn ports(shape: &[i64]) -> Vec<(String, Vec<i64>)> {
        vec![("hidden_pooled".into(), shape.to_vec())]
    }

    #[test]
    fn a_matching_manifest_passes_and_each_difference_is_named() {
        let (m, id) = manifest(|_| {}).expect("a valid manifest");
        assert_eq!(id, 0xff);
        let (p, o) = (Path::new("m.json"), Path::new("safe_mlp.onnx"));
        let outs = vec![("p_fail".to_string(), vec![1, 1])];
        assert!(m.check_onnx(p, o, b"graph", &ports(&[1, 4]), &outs).is_ok());
        let e = m
            .check_onnx(p, o, b"other", &ports(&[1, 4]), &outs)
            .expect_err("sha");
        assert!(e.to_string().contains("safe_mlp.onnx hashes to"), "{e}");
        let e = m
            .check_onnx(p, o, b"graph", &ports(&[1, 5]), &outs)
            .expect_err("shape");
        assert!(
            e.to_string().contains(
                "inputs are [hidden_pooled [1, 4]], the ONNX graph's are [hidden_pooled [1, 5]]"
            ),
            "{e}"
        );
        let e = m.check_model_id(p, id, 0xfe).expect_err("model id");
        assert!(
            e.to_string().contains(
                "trained on model_id 00000000000000ff, the frames carry 00000000000000fe"
            ),
            "{e}"
        );
    }

    #[test]
    fn bad_manifests_are_refused_with_the_reason() {
        let schema = manifest(|v| v["schema"] = "vigil.model/2".into()).expect_err("schema");
        assert!(
            schema.to_string().contains("schema \"vigil.model/2\""),
            "{schema}"
        );
        let id = manifest(|v| v["model_id"] = "ff".into()).expect_err("short id");
        assert!(id.to_string().contains("is not 16 hex digits"), "{id}");
        let unknown = manifest(|v| v["colour"] = "red".into()).expect_err("unknown field");
        assert!(
            unknown.to_string().contains("unknown field `colour`"),
            "{unknown}"
        );
        let missing = manifest(|v| {
            v.as_object_mut().map(|o| o.remove("outputs"));
        })
        .expect_err("missing field");
        assert!(
            missing.to_string().contains("missing field `outputs`"),
            "{missing}"
        );
        let (m, _) = manifest(|v| v["inputs"][0]["dtype"] = "float16".into()).expect("parses");
        let e = m
            .check_onnx(
                Path::new("m"),
                Path::new("o"),
                b"graph",
                &ports(&[1, 4]),
                &[("p_fail".into(), vec![1, 1])],
            )
            .expect_err("dtype");
        assert!(e.to_string().contains("heads take float32"), "{e}");
    }
}
