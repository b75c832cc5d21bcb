//! What a sidecar judges with, as flags: the model directories of each source, their
//! thresholds, the SAFE head, the runtime, deadlines, tolerances and frame limits. `vigil
//! sidecar` and `vigil replay` take the same flags and build the same monitors from them, so a
//! replay judges as the live process did.

use std::path::{Path, PathBuf};

use clap::Args as ClapArgs;
use ipc_schemas::Source;
use serde_json::json;
use vigil::heads::Backend;
use vigil::sidecar::models::{Models, SafeHead, ThresholdsFile};
use vigil::sidecar::monitor::Settings;

use crate::cmd::heads::{backend_of, BackendName};
use crate::cmd::millis;
use crate::Failure;

/// The monitors' models, thresholds and settings.
#[derive(ClapArgs, Debug)]
pub struct JudgeArgs {
    /// Model directory: probe.json, safe_lstm.json or safe_mlp.json, attention.toml (each
    /// with its ONNX file), and thresholds.toml unless --thresholds names another.
    #[arg(long)]
    pub models: PathBuf,
    /// Thresholds file (TOML, schema 1, with the model_id it was calibrated for).
    #[arg(long)]
    pub thresholds: Option<PathBuf>,
    /// Model directory for the stronger model's frames (source `strong`), judged beside the
    /// base VLA's in a lane of their own. Without it, strong frames are counted and reported
    /// (`source_unmodelled`), never scored. Only with `--source base`.
    #[arg(long)]
    pub strong_models: Option<PathBuf>,
    /// Thresholds file for --strong-models (default: its thresholds.toml).
    #[arg(long, requires = "strong_models")]
    pub strong_thresholds: Option<PathBuf>,
    /// Which SAFE head scores.
    #[arg(long, value_parser = crate::cmd::named::<SafeHead>(), default_value = "lstm")]
    pub safe: SafeHead,
    /// Runtime for the heads.
    #[arg(long, value_enum, default_value = "tract")]
    pub backend: BackendName,
    /// ONNX Runtime shared library (for --backend onnxruntime; default: $ORT_DYLIB_PATH).
    #[arg(long)]
    pub ort_lib: Option<PathBuf>,
    /// An attempt's deadline after its first frame, ms (default: the control period of the
    /// source's latest action chunk; 100 ms before the first).
    #[arg(long, value_parser = millis())]
    pub deadline_ms: Option<u64>,
    /// `robot_state` matches a step within this many ms of its capture time.
    #[arg(long, default_value_t = 50, value_parser = millis())]
    pub robot_tolerance_ms: u64,
    /// Attempts open at once (the oldest is published early when a new one needs its slot).
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u16).range(1..=256))]
    pub slots: u16,
    #[command(flatten)]
    pub limits: LimitArgs,
}

/// Frame limits (ipc-schemas/README.md): a frame above one is rejected; the per-attempt buffers are
/// sized from them at start-up (memory grows with --slots × --max-vis × --max-head-dim).
#[derive(ClapArgs, Debug)]
pub struct LimitArgs {
    /// Most visual tokens in `k_vis` [default: 1024].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=65536))]
    pub max_vis: Option<u32>,
    /// Largest attention head_dim [default: 256].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=1024))]
    pub max_head_dim: Option<u32>,
    /// Most emitting queries in `q_act` [default: 64].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=4096))]
    pub max_act: Option<u32>,
    /// Longest action chunk [default: 64].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=4096))]
    pub max_chunk: Option<u32>,
    /// Largest hidden-state width D [default: 8192].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=65536))]
    pub max_dim: Option<u32>,
}

impl LimitArgs {
    fn apply(&self, l: &mut ipc_schemas::validate::Limits) {
        for (flag, limit) in [
            (self.max_vis, &mut l.max_vis),
            (self.max_head_dim, &mut l.max_head_dim),
            (self.max_act, &mut l.max_act),
            (self.max_chunk, &mut l.max_chunk),
            (self.max_dim, &mut l.max_dim),
        ] {
            if let Some(v) = flag {
                *limit = v;
            }
        }
    }
}

/// One source's models and thresholds, loaded and checked against each other.
pub struct Loaded {
    pub source: Source,
    pub dir: PathBuf,
    pub models: Models,
    pub thresholds: ThresholdsFile,
    pub thresholds_path: PathBuf,
}

impl Loaded {
    fn load(
        dir: &Path,
        thresholds: Option<&Path>,
        (source, safe, backend): (Source, SafeHead, &Backend),
    ) -> Result<Loaded, Failure> {
        let models = Models::load(dir, backend, source, safe).map_err(Failure::usage)?;
        let path = thresholds.map_or_else(|| dir.join("thresholds.toml"), PathBuf::from);
        let th = ThresholdsFile::load(&path, &models).map_err(Failure::usage)?;
        Ok(Loaded {
            source,
            dir: dir.to_path_buf(),
            models,
            thresholds: th,
            thresholds_path: path,
        })
    }

    /// The lane as the start-up event describes it.
    pub fn describe(&self) -> serde_json::Value {
        let m = &self.models;
        json!({
            "models": self.dir,
            "thresholds": self.thresholds_path,
            "thresholds_version": self.thresholds.thresholds.version,
            "probe": m.probe.as_ref().map(|p| p.layer),
            "safe": m.safe.as_ref().map(|(s, _)| s.layer),
            "attention": m.attention.map(|x| json!({"layer": x.layer, "head": x.head})),
        })
    }
}

impl JudgeArgs {
    /// The runtime the heads run on.
    pub fn backend(&self) -> Result<Backend, Failure> {
        backend_of(self.backend, self.ort_lib.as_deref())
    }

    /// Every lane's models: `primary`'s from --models, the stronger model's from
    /// --strong-models (only beside a base lane).
    pub fn load(&self, primary: Source, backend: &Backend) -> Result<Vec<Loaded>, Failure> {
        if self.strong_models.is_some() && primary != Source::Base {
            return Err(Failure::usage(anyhow::anyhow!(
                "--strong-models is for a base sidecar: with --source strong, --models already are the strong model's"
            )));
        }
        let mut loaded = vec![Loaded::load(
            &self.models,
            self.thresholds.as_deref(),
            (primary, self.safe, backend),
        )?];
        if let Some(dir) = &self.strong_models {
            loaded.push(Loaded::load(
                dir,
                self.strong_thresholds.as_deref(),
                (Source::Strong, self.safe, backend),
            )?);
        }
        Ok(loaded)
    }

    /// The monitors' sizes and deadlines.
    pub fn settings(&self) -> Settings {
        let mut settings = Settings {
            slots: usize::from(self.slots),
            deadline_ns: self.deadline_ms.map(|ms| ms * 1_000_000),
            robot_tolerance_ns: self.robot_tolerance_ms * 1_000_000,
            ..Settings::default()
        };
        self.limits.apply(&mut settings.limits);
        settings
    }
}
