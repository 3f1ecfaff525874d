//! Plain folders: `left/`, `right/`, optional `disp/`, the same file stem in each.

use super::pairs::{file_names, first_existing, split_ext, PairPaths};
use crate::error::{Error, Result};
use std::collections::BTreeMap;
use std::path::Path;
use std::path::PathBuf;

/// Lists the pairs of one folder in this layout, unsorted.
pub(crate) fn list(dir: &Path) -> Result<Vec<PairPaths>> {
    let (ld, rd, dd) = (dir.join("left"), dir.join("right"), dir.join("disp"));
    if !ld.is_dir() || !rd.is_dir() {
        return Err(Error::Layout {
            path: dir.to_path_buf(),
            reason: "expected left/ and right/ folders".into(),
        });
    }
    const IMG: &[&str] = &["png", "tif", "tiff", "PNG", "TIF", "TIFF"];
    const DISP: &[&str] = &["tif", "tiff", "pfm", "TIF", "TIFF", "PFM"];
    let mut seen: BTreeMap<String, PathBuf> = BTreeMap::new();
    let mut out = Vec::new();
    for name in file_names(&ld)? {
        let (stem, ext) = split_ext(&name);
        if !matches!(ext.as_str(), "png" | "tif" | "tiff") {
            continue;
        }
        if let Some(prev) = seen.insert(stem.to_string(), ld.join(&name)) {
            return Err(Error::Layout {
                path: ld.join(&name),
                reason: format!("left image with the same name as {}", prev.display()),
            });
        }
        let right = first_existing(&rd, stem, IMG).ok_or_else(|| Error::Layout {
            path: ld.join(&name),
            reason: format!(
                "left image without its right image {}/{stem}.*",
                rd.display()
            ),
        })?;
        out.push(PairPaths {
            name: stem.to_string(),
            left: ld.join(&name),
            right,
            disp: first_existing(&dd, stem, DISP),
        });
    }
    Ok(out)
}
