//! `attention.toml`: which layer and head the sidecar's attention monitor reads, the region
//! radius it was chosen with, the model it was chosen for, and the evidence (the ranking).
//!
//! Written by `vigil attn-select` into a model directory; read (and checked against the
//! frames' `model_id`) by the sidecar. Unknown keys are refused, so a typo is an error.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::{Candidate, Counts, Ranking};

/// Schema of this file; bump on an incompatible change.
pub const SCHEMA: u32 = 1;

/// The contents of `attention.toml`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AttentionChoice {
    pub schema: u32,
    /// Attention layer (the `q_act`/`k_vis` services' layer).
    pub layer: u32,
    /// Query head (with GQA its KV head is head / (n_heads / n_kv_heads)).
    pub head: u32,
    /// Ω: patches within this many patch widths of the projected target.
    pub radius_patches: f32,
    /// The chosen layer's `q_act` model_id, 16 hex digits.
    pub model_id: String,
    /// The layer's query heads, so the sidecar knows the head's KV head (GQA) when `k_vis`
    /// arrives before `q_act`; files written before it existed lack it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub n_heads: Option<u32>,
    /// The `action` frames' `model_id` of the same model, 16 hex digits (so a directory with
    /// only this file still checks its chunks' model).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_model_id: Option<String>,
    pub selection: Selection,
}

/// How the choice was made.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Selection {
    /// What the candidates are ranked by.
    pub statistic: String,
    /// Episodes that scored the chosen head.
    pub episodes: u64,
    /// (best − runner-up) mass over their combined standard error.
    pub margin_se: f32,
    /// The logs read.
    pub logs: Vec<String>,
    pub counts: Counts,
    /// Every candidate, best first.
    pub ranking: Vec<Candidate>,
}

/// Why `attention.toml` could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum ChoiceError {
    #[error("cannot read {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Parse {
        path: PathBuf,
        source: toml::de::Error,
    },
    #[error("cannot encode the choice: {0}")]
    Encode(#[from] toml::ser::Error),
    #[error("{path}: schema {found}, this vigil reads {SCHEMA}")]
    Schema { path: PathBuf, found: u32 },
    #[error("{path}: model_id {text:?} is not 16 hex digits")]
    ModelId { path: PathBuf, text: String },
    #[error("{path}: radius_patches {radius} must be finite and ≥ 0")]
    Radius { path: PathBuf, radius: f32 },
}

impl AttentionChoice {
    /// The choice a ranking makes: its best candidate.
    pub fn from_ranking(r: &Ranking, radius_patches: f32, logs: &[PathBuf]) -> Option<Self> {
        let best = r.candidates.first()?;
        Some(AttentionChoice {
            schema: SCHEMA,
            layer: best.layer,
            head: best.head,
            radius_patches,
            model_id: format!("{:016x}", r.model_id),
            n_heads: (r.n_heads > 0).then_some(r.n_heads),
            action_model_id: r.action_model_id.map(|id| format!("{id:016x}")),
            selection: Selection {
                statistic: "mean over successful episodes of the mean attention mass on the \
                            target region over approach steps"
                    .into(),
                episodes: best.episodes,
                margin_se: if r.margin_se.is_finite() {
                    r.margin_se
                } else {
                    f32::MAX
                },
                logs: logs.iter().map(|p| p.display().to_string()).collect(),
                counts: r.counts.clone(),
                ranking: r.candidates.clone(),
            },
        })
    }

    /// The model_id as a number (checked when read).
    pub fn model_id(&self) -> u64 {
        u64::from_str_radix(&self.model_id, 16).unwrap_or(0)
    }

    /// The action frames' model_id, when the file names it (checked when read).
    pub fn action_id(&self) -> Option<u64> {
        self.action_model_id
            .as_deref()
            .and_then(|a| u64::from_str_radix(a, 16).ok())
    }

    /// Reads and checks `path`.
    pub fn load(path: &Path) -> Result<Self, ChoiceError> {
        let text = std::fs::read_to_string(path).map_err(|source| ChoiceError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let c: AttentionChoice = toml::from_str(&text).map_err(|source| ChoiceError::Parse {
            path: path.to_path_buf(),
            source,
        })?;
        if c.schema != SCHEMA {
            return Err(ChoiceError::Schema {
                path: path.to_path_buf(),
                found: c.schema,
            });
        }
        for text in std::iter::once(&c.model_id).chain(&c.action_model_id) {
            if text.len() != 16 || u64::from_str_radix(text, 16).is_err() {
                return Err(ChoiceError::ModelId {
                    path: path.to_path_buf(),
                    text: text.clone(),
                });
            }
        }
        if !(c.radius_patches.is_finite() && c.radius_patches >= 0.0) {
            return Err(ChoiceError::Radius {
                path: path.to_path_buf(),
                radius: c.radius_patches,
            });
        }
        Ok(c)
    }

    /// Writes `path` (through a temporary file, so a reader never sees half a file).
    pub fn save(&self, path: &Path) -> Result<(), ChoiceError> {
        let text = format!(
            "# Written by `vigil attn-select`; the sidecar reads layer, head, n_heads, radius_patches,\n\
             # model_id and action_model_id. The selection table is the evidence.\n{}",
            toml::to_string(self)?
        );
        let tmp = path.with_extension("toml.tmp");
        let write = |source| ChoiceError::Write {
            path: path.to_path_buf(),
            source,
        };
        std::fs::write(&tmp, text).map_err(write)?;
        std::fs::rename(&tmp, path).map_err(write)
    }
}
