//! The files of a stereo pair and the folder-listing helpers every dataset layout shares.

use crate::error::{Error, Result};
use std::path::{Path, PathBuf};

/// The files of one stereo pair.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PairPaths {
    /// Pair name (unique within a listing), used in reports and output file names.
    pub name: String,
    /// Left image.
    pub left: PathBuf,
    /// Right image.
    pub right: PathBuf,
    /// Left disparity ground truth, if present.
    pub disp: Option<PathBuf>,
}

/// Sorted plain-file names of a folder, hidden files skipped.
pub(crate) fn file_names(dir: &Path) -> Result<Vec<String>> {
    let rd = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut names = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') {
            continue;
        }
        if entry.path().is_file() {
            names.push(name);
        }
    }
    names.sort();
    Ok(names)
}

/// Stem and lower-case extension of a file name.
pub(crate) fn split_ext(name: &str) -> (&str, String) {
    match name.rfind('.') {
        Some(i) => (&name[..i], name[i + 1..].to_ascii_lowercase()),
        None => (name, String::new()),
    }
}

/// The first of `stem.ext` for `exts` that is a file in `dir`.
pub(crate) fn first_existing(dir: &Path, stem: &str, exts: &[&str]) -> Option<PathBuf> {
    exts.iter()
        .map(|e| dir.join(format!("{stem}.{e}")))
        .find(|p| p.is_file())
}

/// TIFF extensions, as found on disk.
pub(crate) const TIF: &[&str] = &["tif", "tiff", "TIF", "TIFF"];
