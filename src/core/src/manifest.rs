//! `model.json`: what a shipped or exported model folder holds and how to feed it.
//!
//! Written by `cbem export`, read by `cbem-run`; candle-free so that the runner can use it.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::Path;

/// Name of the manifest file inside a model folder.
pub const MANIFEST_FILE: &str = crate::contract::files::MANIFEST;
/// The manifest format version this code writes and reads.
pub const FORMAT_VERSION: u32 = 1;

/// One file of a model folder with its checksum.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct FileEntry {
    /// File name relative to the model folder.
    pub file: String,
    /// Lower-case hex sha256 of the file's bytes.
    pub sha256: String,
}

/// The signed disparity range a model searches, in full-resolution pixels: [min, max).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct DispRange {
    /// Smallest disparity searched.
    pub min: f32,
    /// Largest disparity searched (exclusive).
    pub max: f32,
}

/// The model folder's manifest.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Manifest {
    /// Always "cbem-model".
    pub format: String,
    /// [`FORMAT_VERSION`] at the time of writing.
    pub format_version: u32,
    /// Model name (preset or user-given).
    pub name: String,
    /// The core cascade graph. Inputs `left`, `right`: f32 [1,1,H,W] intensity in [0,1];
    /// outputs `disparity`, `sigma`: f32 [1,1,H,W] in pixels.
    pub core: FileEntry,
    /// The CBEM error-prediction graph, when the model has one.
    #[serde(default)]
    pub cbem: Option<FileEntry>,
    /// The core's last refinement stage alone, seeded by a disparity (inputs as the core's plus
    /// `seed_disparity`, `seed_sigma`), when the model has refinement stages.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub core_last: Option<FileEntry>,
    /// The candle weights the graphs were exported from.
    #[serde(default)]
    pub weights: Option<FileEntry>,
    /// Human-readable description of the expected input normalisation.
    pub input: String,
    /// Disparity range the model was trained for.
    pub disparity_range: DispRange,
    /// Smallest H and W the graph accepts.
    pub min_size: usize,
    /// The resolved training configuration (opaque to the runner).
    #[serde(default)]
    pub config: serde_json::Value,
    /// How the weights were made: data, steps, wall time, command.
    #[serde(default)]
    pub provenance: serde_json::Value,
}

/// The largest disparity magnitude a model folder may declare: far beyond any satellite or
/// close-range pair (the paper's range is +-128 px), small enough that f32 pixel arithmetic stays
/// exact to a fraction of a pixel.
pub const MAX_DISPARITY: f32 = 65536.0;

impl Manifest {
    /// Reads and checks `dir/model.json`: format, version, and that every listed file exists.
    pub fn load(dir: &Path) -> Result<Self> {
        let path = dir.join(MANIFEST_FILE);
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        let m: Manifest = serde_json::from_str(&text).map_err(|source| Error::Json {
            path: path.clone(),
            source,
        })?;
        if m.format != "cbem-model" || m.format_version != FORMAT_VERSION {
            return Err(Error::Unsupported {
                path,
                msg: format!(
                    "model format {:?} version {} (this build reads cbem-model version {FORMAT_VERSION})",
                    m.format, m.format_version
                ),
            });
        }
        m.check_range(&path)?;
        for f in m.files() {
            // a listed file is a plain name inside the folder: "../x", "/etc/passwd" or "a/b"
            // would read outside what the user pointed at
            let plain = Path::new(&f.file)
                .components()
                .all(|c| matches!(c, std::path::Component::Normal(_)))
                && !f.file.is_empty();
            if !plain {
                return Err(Error::Unsupported {
                    path: path.clone(),
                    msg: format!(
                        "listed file {:?} is not a plain file name inside the model folder",
                        f.file
                    ),
                });
            }
            let p = dir.join(&f.file);
            if !p.is_file() {
                return Err(Error::ManifestMissing {
                    dir: dir.to_path_buf(),
                    file: f.file.clone(),
                });
            }
        }
        Ok(m)
    }

    /// The disparity range must be finite, non-empty and of a size a stereo matcher can mean
    /// ([`MAX_DISPARITY`]); a reversed or absurd range would be used as given otherwise.
    fn check_range(&self, path: &Path) -> Result<()> {
        let r = self.disparity_range;
        let ok = r.min.is_finite()
            && r.max.is_finite()
            && r.min < r.max
            && r.min.abs() <= MAX_DISPARITY
            && r.max.abs() <= MAX_DISPARITY;
        if ok && self.min_size >= 1 {
            return Ok(());
        }
        Err(Error::Unsupported {
            path: path.to_path_buf(),
            msg: format!(
                "disparity_range [{}, {}) with min_size {}: the range must be finite, min below \
                 max, within +-{MAX_DISPARITY} px, and min_size at least 1",
                r.min, r.max, self.min_size
            ),
        })
    }

    /// All files the manifest lists.
    pub fn files(&self) -> Vec<&FileEntry> {
        std::iter::once(&self.core)
            .chain(self.cbem.iter())
            .chain(self.core_last.iter())
            .chain(self.weights.iter())
            .collect()
    }

    /// Recomputes every listed file's sha256 and fails on the first mismatch.
    pub fn verify(&self, dir: &Path) -> Result<()> {
        for f in self.files() {
            let got = sha256_file(&dir.join(&f.file))?;
            if got != f.sha256 {
                return Err(Error::Checksum {
                    path: dir.join(&f.file),
                    got,
                    want: f.sha256.clone(),
                });
            }
        }
        Ok(())
    }

    /// Writes the manifest to `dir/model.json` atomically.
    pub fn save(&self, dir: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).map_err(|source| Error::Json {
            path: dir.join(MANIFEST_FILE),
            source,
        })?;
        crate::fsutil::write_atomic(&dir.join(MANIFEST_FILE), text.as_bytes())
    }
}

/// Lower-case hex sha256 of a file.
pub fn sha256_file(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    Ok(sha256_hex(&bytes))
}

/// Lower-case hex sha256 of bytes.
pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}
