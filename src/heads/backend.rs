//! Which ONNX runtime executes the heads, chosen once per process: tract (pure Rust, built into
//! vigil and called directly, the default) or ONNX Runtime through `ort`, loaded at run time
//! from a shared library the user names (for example the PyPI wheel's
//! `onnxruntime/capi/libonnxruntime.so.1.31.1`).
//!
//! `ort` keeps its function table in a process-wide cell, and one process's heads should not
//! differ in their runtime, so [`init`] is first-come: a second call with the same backend is a
//! no-op and one with another is an error — a process cannot mix runtimes. Loading ONNX Runtime
//! checks the library's symbol, version and API table and reports what failed instead of
//! panicking.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::environment::Environment;

/// The oldest ONNX Runtime whose API table `ort` (feature `api-24`) accepts: 1.24.
pub const MIN_ORT_MINOR: u32 = 24;

/// A runtime for the heads.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Backend {
    /// tract, compiled into vigil.
    Tract,
    /// ONNX Runtime from this shared library.
    OnnxRuntime(PathBuf),
}

impl Backend {
    pub fn name(&self) -> &'static str {
        match self {
            Backend::Tract => "tract",
            Backend::OnnxRuntime(_) => "onnxruntime",
        }
    }
}

/// Why a backend could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    #[error("cannot load ONNX Runtime from {p}: {source}", p = .path.display())]
    Load {
        path: PathBuf,
        source: libloading::Error,
    },
    #[error("{p} is not ONNX Runtime: {detail}", p = .path.display())]
    NotOrt { path: PathBuf, detail: String },
    #[error("{p} is ONNX Runtime {version}; vigil needs 1.{MIN_ORT_MINOR} or newer", p = .path.display())]
    TooOld { path: PathBuf, version: String },
    #[error("this process already runs its heads on {0}: one runtime per process")]
    Mixed(String),
    #[error("creating the {backend} environment: {detail}")]
    Environment {
        backend: &'static str,
        detail: String,
    },
}

static CHOSEN: OnceLock<(Backend, Option<Environment>)> = OnceLock::new();

/// Sets up `backend` for this process (see the module note). tract needs nothing from `ort`;
/// ONNX Runtime's library is loaded and its environment made, which every session is built from
/// ([`environment`]).
pub fn init(backend: &Backend) -> Result<(), BackendError> {
    let same = |chosen: &Backend| {
        if chosen == backend {
            Ok(())
        } else {
            Err(BackendError::Mixed(describe(chosen)))
        }
    };
    if let Some((chosen, _)) = CHOSEN.get() {
        return same(chosen);
    }
    let env =
        match backend {
            Backend::Tract => None,
            Backend::OnnxRuntime(path) => {
                if !ort::set_api(load_ort(path)?) {
                    // Another thread set up ONNX Runtime first; it may be this library.
                    return same(&CHOSEN.wait().0);
                }
                let env = ort::init().with_name("vigil").build().map_err(|e| {
                    BackendError::Environment {
                        backend: backend.name(),
                        detail: e.to_string(),
                    }
                })?;
                Some(env)
            }
        };
    match CHOSEN.set((backend.clone(), env)) {
        Ok(()) => Ok(()),
        Err(_) => same(&CHOSEN.wait().0),
    }
}

/// ONNX Runtime's environment, once [`init`] set it up.
pub(super) fn environment() -> Option<&'static Environment> {
    CHOSEN.get().and_then(|(_, env)| env.as_ref())
}

/// The backend this process set up, if any.
pub fn chosen() -> Option<&'static Backend> {
    CHOSEN.get().map(|(b, _)| b)
}

fn describe(b: &Backend) -> String {
    match b {
        Backend::Tract => "tract".into(),
        Backend::OnnxRuntime(p) => format!("ONNX Runtime from {}", p.display()),
    }
}

/// Opens ONNX Runtime's library and copies its API table; the library stays loaded for the
/// life of the process (the table points into it).
fn load_ort(path: &Path) -> Result<ort::sys::OrtApi, BackendError> {
    let not_ort = |detail: &str| BackendError::NotOrt {
        path: path.to_path_buf(),
        detail: detail.into(),
    };
    // SAFETY: loading a shared library runs its initialisers; the user named this file as
    // ONNX Runtime, whose initialisers are sound. A file that is not a library is an error.
    let lib = unsafe { libloading::Library::new(path) }.map_err(|source| BackendError::Load {
        path: path.to_path_buf(),
        source,
    })?;
    type GetApiBase = unsafe extern "C" fn() -> *const ort::sys::OrtApiBase;
    // SAFETY: `OrtGetApiBase` has this signature in every ONNX Runtime release (its C API's
    // single entry point).
    let get_base = unsafe { lib.get::<GetApiBase>(b"OrtGetApiBase\0") }
        .map_err(|_| not_ort("no OrtGetApiBase symbol"))?;
    // SAFETY: the entry point takes nothing and returns a pointer to a static table, or null.
    let base = unsafe { get_base() };
    if base.is_null() {
        return Err(not_ort("OrtGetApiBase returned null"));
    }
    // SAFETY: `base` is non-null and points to the library's static `OrtApiBase`.
    let version_ptr = unsafe { ((*base).GetVersionString)() };
    let version = if version_ptr.is_null() {
        String::new()
    } else {
        // SAFETY: ONNX Runtime returns a static NUL-terminated string.
        unsafe { std::ffi::CStr::from_ptr(version_ptr) }
            .to_string_lossy()
            .into_owned()
    };
    let minor = version
        .split('.')
        .nth(1)
        .and_then(|m| m.parse::<u32>().ok());
    if minor.is_none_or(|m| m < MIN_ORT_MINOR) {
        return Err(BackendError::TooOld {
            path: path.to_path_buf(),
            version,
        });
    }
    // SAFETY: `base` is valid (above); `GetApi` returns null for an API version the library
    // does not provide, which is checked.
    let api = unsafe { ((*base).GetApi)(ort::sys::ORT_API_VERSION) };
    if api.is_null() {
        return Err(not_ort("GetApi refused ort's API version"));
    }
    // SAFETY: `api` is non-null and points to the library's static `OrtApi`; copying the table
    // of function pointers is sound while the library stays loaded, which `forget` ensures.
    let table = unsafe { (*api).clone() };
    std::mem::forget(lib);
    Ok(table)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_or_foreign_library_is_an_error_and_one_process_keeps_one_runtime() {
        let missing = load_ort(Path::new("/nonexistent/libonnxruntime.so")).expect_err("missing");
        assert!(
            missing
                .to_string()
                .contains("cannot load ONNX Runtime from /nonexistent"),
            "{missing}"
        );
        let libc = Path::new("libc.so.6");
        let foreign = load_ort(libc).expect_err("not ORT");
        assert!(
            foreign.to_string().contains("no OrtGetApiBase symbol"),
            "{foreign}"
        );
        assert!(init(&Backend::Tract).is_ok());
        assert!(
            init(&Backend::Tract).is_ok(),
            "the same backend twice is fine"
        );
        let mixed =
            init(&Backend::OnnxRuntime("/any/libonnxruntime.so".into())).expect_err("mixed");
        assert!(
            mixed
                .to_string()
                .contains("already runs its heads on tract"),
            "{mixed}"
        );
        assert_eq!(chosen(), Some(&Backend::Tract));
    }
}
