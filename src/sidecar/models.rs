//! What the sidecar judges with: the heads of a model directory (probe, one SAFE head),
//! its `attention.toml`, and a thresholds file — each tied to the `model_id` of the frames it
//! was made for (ipc-schemas/README.md: a mismatch gives `model_mismatch`, never a score).
//!
//! Data flow: [`Models::load`] reads the directory once at start-up through the heads module,
//! keeps the heads of the configured source, picks the SAFE head (the streaming LSTM unless the
//! MLP is asked for), and [`ThresholdsFile::load`] reads and checks the thresholds against the
//! probe (or SAFE head) they were calibrated for. The monitor then reads the layers, token
//! ranges and `model_id`s from here to decide which frames it needs.

use std::path::{Path, PathBuf};

use ipc_schemas::Source;
use serde::{Deserialize, Serialize};

use super::result::Thresholds;
use crate::attention_select::choice::{AttentionChoice, ChoiceError};
use crate::heads::{Backend, Head, ModelDir, ModelDirError};

/// Which SAFE head scores (a directory may hold both).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SafeHead {
    /// The streaming LSTM (SAFE's stronger head on every shipped profile).
    #[default]
    Lstm,
    /// The per-step MLP, its p_fail summed over the episode.
    Mlp,
    /// No SAFE score.
    None,
}

impl crate::Named for SafeHead {
    const ALL: &'static [SafeHead] = &[SafeHead::Lstm, SafeHead::Mlp, SafeHead::None];
    fn name(self) -> &'static str {
        match self {
            SafeHead::Lstm => "lstm",
            SafeHead::Mlp => "mlp",
            SafeHead::None => "none",
        }
    }
}

/// A head and the frames it reads.
pub struct HeadModel {
    pub head: Head,
    pub layer: u32,
    pub model_id: u64,
    /// Token range its features are pooled over; None = every token.
    pub tokens: Option<[u32; 2]>,
}

/// The attention monitor's layer and head.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AttentionModel {
    pub layer: u32,
    pub head: usize,
    /// The layer's query heads, when `attention.toml` states them.
    pub n_heads: Option<u32>,
    pub radius_patches: f32,
    pub model_id: u64,
}

/// How the SAFE head's per-step output becomes the episode's score.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Accumulate {
    /// The streaming head's output is the score.
    Stream,
    /// The MLP's p_fail, summed over the episode.
    Sum,
}

/// Everything one source is judged with.
pub struct Models {
    pub dir: PathBuf,
    pub source: Source,
    pub probe: Option<HeadModel>,
    pub safe: Option<(HeadModel, Accumulate)>,
    pub attention: Option<AttentionModel>,
    /// The `model_id` the `action` frames of this model carry (the manifests'
    /// `action_model_id`): a chunk with another is `model_mismatch`, never scored. None only
    /// for directories made in code (tests); a directory on disk must name it.
    pub action_model_id: Option<u64>,
}

/// The probe and the SAFE head read one hidden layer over different token ranges.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the probe and the SAFE head read layer {layer} over different tokens ({a:?}, {b:?}): a pooled log holds one row per frame for both")]
pub struct TokensDiffer {
    pub layer: u32,
    pub a: Option<[u32; 2]>,
    pub b: Option<[u32; 2]>,
}

/// Why a model directory cannot be used by the sidecar.
#[derive(Debug, thiserror::Error)]
pub enum ModelsError {
    #[error(transparent)]
    Dir(#[from] ModelDirError),
    #[error(transparent)]
    Attention(#[from] ChoiceError),
    #[error("{dir}: {kind} is for source {found:?}, the sidecar judges {want:?}", dir = .dir.display())]
    Source {
        dir: PathBuf,
        kind: String,
        found: String,
        want: &'static str,
    },
    #[error("{dir}: no {kind} head (found: {found})", dir = .dir.display())]
    NoHead {
        dir: PathBuf,
        kind: &'static str,
        found: String,
    },
    #[error("{dir}: nothing to monitor (no probe, no SAFE head, no attention.toml)", dir = .dir.display())]
    Nothing { dir: PathBuf },
    #[error("{dir}: no manifest (nor attention.toml) names `action_model_id`, the model_id the VLA's action frames carry (xxh3-64 of `<checkpoint>|0|<pooling>`): without it a chunk of another model would be judged as this one's", dir = .dir.display())]
    NoActionModelId { dir: PathBuf },
    #[error("{dir}: the manifests name different action_model_ids ({ids}): heads of different models", dir = .dir.display())]
    ActionModelIds { dir: PathBuf, ids: String },
}

impl Models {
    /// Loads `dir`'s heads for `source` on `backend`, with `safe` choosing the SAFE head.
    pub fn load(
        dir: &Path,
        backend: &Backend,
        source: Source,
        safe: SafeHead,
    ) -> Result<Models, ModelsError> {
        let toml = dir.join("attention.toml");
        // A directory may hold only `attention.toml`: the attention monitor alone (a VLA
        // attached before any head was trained for it).
        let heads = match ModelDir::load(dir, backend) {
            Ok(all) => all.heads,
            Err(ModelDirError::Empty(_)) if toml.exists() => Vec::new(),
            Err(e) => return Err(e.into()),
        };
        let found: Vec<String> = heads.iter().map(|h| h.kind().to_string()).collect();
        let found = found.join(", ");
        let mut probe = None;
        let mut safe_head = None;
        let mut action_ids: Vec<u64> = Vec::new();
        for head in heads {
            action_ids.extend(head.manifest().action_id());
            if head.manifest().source != source.as_str() {
                return Err(ModelsError::Source {
                    dir: dir.to_path_buf(),
                    kind: head.kind().to_string(),
                    found: head.manifest().source.clone(),
                    want: source.as_str(),
                });
            }
            let model = |head: Head| HeadModel {
                layer: head.manifest().layer,
                model_id: head.model_id(),
                tokens: head.manifest().tokens,
                head,
            };
            match (head.kind(), safe) {
                ("probe", _) => probe = Some(model(head)),
                ("safe_lstm", SafeHead::Lstm) => {
                    safe_head = Some((model(head), Accumulate::Stream))
                }
                ("safe_mlp", SafeHead::Mlp) => safe_head = Some((model(head), Accumulate::Sum)),
                _ => {}
            }
        }
        if safe != SafeHead::None && safe_head.is_none() {
            return Err(ModelsError::NoHead {
                dir: dir.to_path_buf(),
                kind: match safe {
                    SafeHead::Mlp => "safe_mlp",
                    _ => "safe_lstm",
                },
                found,
            });
        }
        let attention = if toml.exists() {
            let c = AttentionChoice::load(&toml)?;
            action_ids.extend(c.action_id());
            Some(AttentionModel {
                layer: c.layer,
                head: c.head as usize,
                n_heads: c.n_heads,
                radius_patches: c.radius_patches,
                model_id: c.model_id(),
            })
        } else {
            None
        };
        if probe.is_none() && safe_head.is_none() && attention.is_none() {
            return Err(ModelsError::Nothing {
                dir: dir.to_path_buf(),
            });
        }
        action_ids.sort_unstable();
        action_ids.dedup();
        let action_model_id = match action_ids[..] {
            [id] => id,
            [] => {
                return Err(ModelsError::NoActionModelId {
                    dir: dir.to_path_buf(),
                })
            }
            _ => {
                return Err(ModelsError::ActionModelIds {
                    dir: dir.to_path_buf(),
                    ids: ipc_schemas::hash::ids_text(&action_ids),
                })
            }
        };
        Ok(Models {
            dir: dir.to_path_buf(),
            source,
            probe,
            safe: safe_head,
            attention,
            action_model_id: Some(action_model_id),
        })
    }

    /// The frames these models read, each `(signal, layer)` once: the hidden layers of the
    /// probe and the SAFE head, the attention layer's `k_vis` and `q_act`, and the source's
    /// `action` and `context` (the robot-wide `robot_state` and `decision` come on top).
    pub fn inputs(&self) -> Vec<(ipc_schemas::Signal, Option<u32>)> {
        use ipc_schemas::Signal;
        let mut want: Vec<(Signal, Option<u32>)> = Vec::new();
        if let Some(p) = &self.probe {
            want.push((Signal::Hidden, Some(p.layer)));
        }
        if let Some((s, _)) = &self.safe {
            want.push((Signal::Hidden, Some(s.layer)));
        }
        if let Some(att) = &self.attention {
            want.push((Signal::KVis, Some(att.layer)));
            want.push((Signal::QAct, Some(att.layer)));
        }
        want.extend([(Signal::Action, None), (Signal::Context, None)]);
        want.dedup();
        want
    }

    /// The token range the heads reading hidden layer `layer` pool over (None: every token);
    /// Err when the probe and the SAFE head read it over different ranges (one pooled row
    /// cannot serve both).
    pub fn hidden_tokens(&self, layer: u32) -> Result<Option<[u32; 2]>, TokensDiffer> {
        let heads = [self.probe.as_ref(), self.safe.as_ref().map(|(m, _)| m)];
        let mut reading = heads.into_iter().flatten().filter(|m| m.layer == layer);
        let first = reading.next().and_then(|m| m.tokens);
        match reading.find(|m| m.tokens != first) {
            Some(m) => Err(TokensDiffer {
                layer,
                a: first,
                b: m.tokens,
            }),
            None => Ok(first),
        }
    }

    /// The `model_id` the thresholds must name: the probe's, else the SAFE head's, else the
    /// attention layer's.
    pub fn calibrated_for(&self) -> u64 {
        self.probe
            .as_ref()
            .or(self.safe.as_ref().map(|(m, _)| m))
            .map(|m| m.model_id)
            .or(self.attention.map(|a| a.model_id))
            .unwrap_or(0)
    }
}

/// The longest SAFE band a thresholds file may hold (steps): an hour at 50 Hz.
pub const MAX_BAND: usize = 180_000;

/// Schema of a thresholds file; bump on an incompatible change.
pub const THRESHOLDS_SCHEMA: u32 = 1;

/// A thresholds file (TOML): the thresholds, the `model_id` they were calibrated for, and how
/// they were made.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ThresholdsFile {
    pub schema: u32,
    pub profile: Option<String>,
    /// The probe's hidden-frame `model_id` (16 hex digits).
    pub model_id: String,
    pub thresholds: Thresholds,
    /// How they were made (data, statistic, quantiles), for people.
    #[serde(default)]
    pub recipe: Option<toml::Table>,
}

/// Why a thresholds file was refused.
#[derive(Debug, thiserror::Error)]
pub enum ThresholdsError {
    #[error("{path}: {source}", path = .path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {source}", path = .path.display())]
    Parse {
        path: PathBuf,
        source: toml::de::Error,
    },
    #[error("{path}: schema {found}, this vigil reads {THRESHOLDS_SCHEMA}", path = .path.display())]
    Schema { path: PathBuf, found: u32 },
    #[error("{path}: calibrated for model_id {file}, the models are {models:016x}", path = .path.display())]
    ModelMismatch {
        path: PathBuf,
        file: String,
        models: u64,
    },
    #[error("{path}: lift_window = {window} must be 1 to {max}", path = .path.display(), max = crate::sidecar::lift_median::MAX_LIFT_STEPS)]
    Window { path: PathBuf, window: u32 },
    #[error("{path}: safe_band ({len} steps) must be at most {MAX_BAND} finite numbers", path = .path.display())]
    Band { path: PathBuf, len: usize },
    #[error("{path}: {field} = {value} must be a finite number ≥ 0", path = .path.display())]
    Value {
        path: PathBuf,
        field: &'static str,
        value: f32,
    },
}

impl ThresholdsFile {
    /// Reads `path` and checks it against the models it will judge with.
    pub fn load(path: &Path, models: &Models) -> Result<ThresholdsFile, ThresholdsError> {
        let p = || path.to_path_buf();
        let text = std::fs::read_to_string(path)
            .map_err(|source| ThresholdsError::Read { path: p(), source })?;
        let f: ThresholdsFile =
            toml::from_str(&text).map_err(|source| ThresholdsError::Parse { path: p(), source })?;
        if f.schema != THRESHOLDS_SCHEMA {
            return Err(ThresholdsError::Schema {
                path: p(),
                found: f.schema,
            });
        }
        let want = models.calibrated_for();
        if u64::from_str_radix(&f.model_id, 16).ok() != Some(want) || f.model_id.len() != 16 {
            return Err(ThresholdsError::ModelMismatch {
                path: p(),
                file: f.model_id,
                models: want,
            });
        }
        let t = &f.thresholds;
        if !(1..=crate::sidecar::lift_median::MAX_LIFT_STEPS as u32).contains(&t.lift_window) {
            return Err(ThresholdsError::Window {
                path: p(),
                window: t.lift_window,
            });
        }
        if t.safe_band.len() > MAX_BAND || t.safe_band.iter().any(|v| !v.is_finite()) {
            return Err(ThresholdsError::Band {
                path: p(),
                len: t.safe_band.len(),
            });
        }
        for (field, value) in [
            ("probe_approach_m", t.probe_approach_m),
            ("probe_close_m", t.probe_close_m),
            ("min_lift", t.min_lift),
            ("safe_alarm", t.safe_alarm),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(ThresholdsError::Value {
                    path: p(),
                    field,
                    value,
                });
            }
        }
        Ok(f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A directory holding only `attention.toml`: the attention monitor alone.
    #[test]
    fn a_directory_with_only_attention_toml_loads_the_attention_monitor() {
        let tiny = Path::new(env!("CARGO_MANIFEST_DIR")).join("monitor-models/tiny");
        let dir = std::env::temp_dir().join(format!("vigil-models-att-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        std::fs::copy(tiny.join("attention.toml"), dir.join("attention.toml")).expect("copy");
        let m = Models::load(&dir, &Backend::Tract, Source::Base, SafeHead::None).expect("load");
        assert!(m.probe.is_none() && m.safe.is_none());
        let att = m.attention.expect("attention");
        assert_eq!((att.layer, att.head), (2, 1));
        assert_eq!(m.calibrated_for(), att.model_id);
        assert_eq!(m.inputs().len(), 4, "k_vis, q_act, action, context");
        // A SAFE head asked for and not there is still refused, and so is an empty directory.
        let lstm = Models::load(&dir, &Backend::Tract, Source::Base, SafeHead::Lstm);
        assert!(matches!(lstm, Err(ModelsError::NoHead { .. })));
        std::fs::remove_file(dir.join("attention.toml")).expect("rm");
        let empty = Models::load(&dir, &Backend::Tract, Source::Base, SafeHead::None);
        assert!(matches!(
            empty,
            Err(ModelsError::Dir(ModelDirError::Empty(_)))
        ));
        std::fs::remove_dir_all(&dir).ok();
    }
}
