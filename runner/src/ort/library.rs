//! Finding and loading the onnxruntime shared library.
//!
//! ort's `load-dynamic` mode panics at the first API call when no library was loaded, so the runner
//! locates the file itself, checks that it exists, and only then hands it to `ort::init_from`, which
//! reports a bad file as an ordinary error.

use crate::error::{Error, LibOrigin, Result};
use std::ffi::OsString;
use std::path::{Path, PathBuf};

/// The project-local folder `scripts/setup-ort.sh` installs into; fixed at compile time so that a
/// binary built from a checkout finds the library of that checkout from any working directory.
pub const PROJECT_ORT_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../.ort");

/// The environment variable ort itself honours; the runner reads it with the same meaning.
pub const ENV_VAR: &str = "ORT_DYLIB_PATH";

/// The platform's file name of the library (`libonnxruntime.so` on Linux).
pub fn library_file_name() -> String {
    format!(
        "{}onnxruntime{}",
        std::env::consts::DLL_PREFIX,
        std::env::consts::DLL_SUFFIX
    )
}

/// Where a located library path came from; explicit sources never fall back to the defaults, so that
/// a typo in an explicit path is reported instead of silently running another library.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LibSource {
    /// A path the caller named (the CLI's `--ort-lib`).
    Explicit,
    /// The `ORT_DYLIB_PATH` environment variable.
    Env,
    /// The project-local `.ort/` folder.
    Project,
    /// The folder of the running executable.
    ExeDir,
}

impl LibSource {
    /// Short human-readable name for reports.
    pub fn describe(self) -> &'static str {
        match self {
            LibSource::Explicit => "explicit path",
            LibSource::Env => ENV_VAR,
            LibSource::Project => "project .ort/",
            LibSource::ExeDir => "executable folder",
        }
    }
}

/// A library file that exists, with its origin.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Located {
    /// Absolute path of the library file.
    pub path: PathBuf,
    /// Which rule found it.
    pub source: LibSource,
}

/// Locates the library in the documented order: the `explicit` path, `ORT_DYLIB_PATH`, the
/// project's `.ort/`, then next to the executable.
pub fn locate(explicit: Option<&Path>) -> Result<Located> {
    let exe_dir = std::env::current_exe()
        .ok()
        .and_then(|p| p.parent().map(Path::to_path_buf));
    locate_with(explicit, std::env::var_os(ENV_VAR), exe_dir.as_deref())
}

/// [`locate`] with the environment and executable folder passed in, so the search order can be
/// tested without touching the process environment.
pub fn locate_with(
    explicit: Option<&Path>,
    env: Option<OsString>,
    exe_dir: Option<&Path>,
) -> Result<Located> {
    if let Some(p) = explicit {
        return named(p, LibSource::Explicit);
    }
    if let Some(v) = env.filter(|v| !v.is_empty()) {
        return named(Path::new(&v), LibSource::Env);
    }
    let name = library_file_name();
    let mut candidates = vec![(Path::new(PROJECT_ORT_DIR).join(&name), LibSource::Project)];
    if let Some(dir) = exe_dir {
        candidates.push((dir.join(&name), LibSource::ExeDir));
    }
    for (path, source) in &candidates {
        if path.is_file() {
            return Ok(Located {
                path: absolute(path),
                source: *source,
            });
        }
    }
    Err(Error::OrtNotFound {
        env_var: ENV_VAR,
        searched: candidates.iter().map(|(p, _)| normalise(p)).collect(),
    })
}

fn named(path: &Path, source: LibSource) -> Result<Located> {
    if path.is_file() {
        Ok(Located {
            path: absolute(path),
            source,
        })
    } else {
        Err(Error::OrtMissing {
            path: path.to_path_buf(),
            origin: match source {
                LibSource::Env => LibOrigin::EnvVar(ENV_VAR),
                _ => LibOrigin::Explicit,
            },
        })
    }
}

/// ort resolves a relative library path against the executable's folder first; making it absolute
/// here keeps the meaning the user intended (relative to the working directory).
fn absolute(path: &Path) -> PathBuf {
    std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf())
}

/// Removes the `runner/..` detour from the compile-time project path for nicer messages (lexically:
/// the path may not exist, so `canonicalize` is no option).
pub(crate) fn normalise(path: &Path) -> PathBuf {
    let mut out = PathBuf::new();
    for c in path.components() {
        match c {
            std::path::Component::ParentDir if out.file_name().is_some() => {
                out.pop();
            }
            other => out.push(other),
        }
    }
    out
}

/// The process's onnxruntime environment and the library it was loaded from. ort allows one
/// environment per process and one library, so a process that runs several models (the Python
/// binding, a Dask worker) shares this one.
static SHARED: std::sync::Mutex<Option<(PathBuf, ort::environment::Environment)>> =
    std::sync::Mutex::new(None);

/// Loads the located library and creates the process's one onnxruntime environment; later calls
/// with the same library return that environment, and a call naming another library is an error
/// (the first stays loaded until the process ends).
///
/// onnxruntime's own console logging is turned down to fatal messages: every real error also comes
/// back as a status that the runner reports in its one error line, and the extra log lines would
/// break the one-line contract.
pub fn init(lib: &Located) -> Result<ort::environment::Environment> {
    // a poisoned lock only means another thread panicked while holding it; the state is a
    // plain Option that is never left half-written
    let mut shared = SHARED.lock().unwrap_or_else(|p| p.into_inner());
    if let Some((path, env)) = shared.as_ref() {
        if *path == lib.path {
            return Ok(env.clone());
        }
        return Err(Error::OrtLoad {
            path: lib.path.clone(),
            reason: format!(
                "this process already runs onnxruntime from {}, and one library per process \
                 is all onnxruntime allows",
                path.display()
            ),
        });
    }
    let builder = ort::init_from(&lib.path).map_err(|e| load_error(&lib.path, e))?;
    let env = builder.with_name("cbem-run").build().map_err(|e| {
        Error::ort(
            format!(
                "creating the onnxruntime environment ({})",
                lib.path.display()
            ),
            e,
        )
    })?;
    env.set_log_level(ort::logging::LogLevel::Fatal);
    *shared = Some((lib.path.clone(), env.clone()));
    Ok(env)
}

fn load_error(path: &Path, e: ort::LoadDynamicError) -> Error {
    use ort::LoadDynamicError as L;
    let reason = match e {
        L::Dlopen { error, .. } => {
            // libloading's own Display is just "dlopen failed"; the reason is in its source.
            let why = std::error::Error::source(&error)
                .map_or_else(|| error.to_string(), |s| s.to_string());
            format!("cannot be loaded as a shared library ({why})")
        }
        L::MissingApi { .. } => {
            "not an onnxruntime library (it does not export OrtGetApiBase)".to_string()
        }
        L::InvalidVersionString => {
            "not a usable onnxruntime library (malformed version string)".to_string()
        }
        L::BadVersion { version_str, .. } => format!(
            "onnxruntime {version_str} is too old; cbem-run needs 1.{}.x or newer",
            ort::MINOR_VERSION
        ),
    };
    Error::OrtLoad {
        path: path.to_path_buf(),
        reason,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flag_wins_and_missing_flag_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let lib = dir.path().join("libx.so");
        std::fs::write(&lib, b"x").unwrap();
        let got = locate_with(Some(&lib), Some("/elsewhere".into()), None).unwrap();
        assert_eq!(got.source, LibSource::Explicit);
        let err = locate_with(Some(Path::new("/nonexistent/lib.so")), None, None).unwrap_err();
        assert!(err.to_string().contains("explicit path"), "{err}");
        assert!(err.to_string().contains("setup-ort.sh"), "{err}");
    }

    #[test]
    fn env_is_used_when_no_flag_and_never_falls_back() {
        let dir = tempfile::tempdir().unwrap();
        let lib = dir.path().join("libx.so");
        std::fs::write(&lib, b"x").unwrap();
        let got = locate_with(None, Some(lib.clone().into()), None).unwrap();
        assert_eq!(got.source, LibSource::Env);
        let err = locate_with(None, Some("/nonexistent/lib.so".into()), None).unwrap_err();
        assert!(err.to_string().contains(ENV_VAR), "{err}");
    }

    #[test]
    fn exe_dir_is_the_last_resort() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(library_file_name()), b"x").unwrap();
        let got = locate_with(None, Some(OsString::new()), Some(dir.path())).unwrap();
        // The project-local copy, when set up, takes precedence over the executable's folder.
        let project = Path::new(PROJECT_ORT_DIR).join(library_file_name());
        let want = if project.is_file() {
            LibSource::Project
        } else {
            LibSource::ExeDir
        };
        assert_eq!(got.source, want);
    }
}
