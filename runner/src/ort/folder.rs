//! Model folders on disk: where the default model lives and whether a listed graph file is the
//! one `model.json` promises.

use crate::error::{Error, Result};
use cbem_core::manifest::FileEntry;
use std::path::{Path, PathBuf};

/// The project root as seen at compile time, so that the default models are found from any working
/// directory when the binary runs from its build folder.
pub const PROJECT_ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/..");

/// The model folder used when none is named: `models/default` if present, else `models/tiny`,
/// each looked up under the project root and then next to the executable.
pub fn default_model_dir() -> Result<PathBuf> {
    let exe_dir = std::env::current_exe()
        .ok()
        .and_then(|p| p.parent().map(Path::to_path_buf));
    let mut bases = vec![super::library::normalise(Path::new(PROJECT_ROOT))];
    bases.extend(exe_dir);
    let mut tried = Vec::new();
    for name in ["models/default", "models/tiny"] {
        for base in &bases {
            let dir = base.join(name);
            if dir.join(cbem_core::manifest::MANIFEST_FILE).is_file() {
                return Ok(std::fs::canonicalize(&dir).unwrap_or(dir));
            }
            tried.push(dir);
        }
    }
    Err(Error::NoDefaultModel { tried })
}

/// Checks a listed graph file's sha256 against model.json and returns its path.
pub fn check_sha(dir: &Path, entry: &FileEntry) -> Result<PathBuf> {
    let path = dir.join(&entry.file);
    let got = cbem_core::manifest::sha256_file(&path)?;
    if got != entry.sha256 {
        return Err(Error::model(
            dir,
            format!(
                "{}: sha256 {got} does not match model.json ({})",
                entry.file, entry.sha256
            ),
        ));
    }
    Ok(path)
}
