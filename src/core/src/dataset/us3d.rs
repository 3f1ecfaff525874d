//! US3D track-2: `<prefix>_LEFT_RGB.tif`, `_RIGHT_RGB.tif` and `_LEFT_DSP.tif` in one folder.

use super::pairs::{file_names, first_existing, split_ext, PairPaths, TIF};
use crate::error::{Error, Result};
use std::path::Path;

/// Lists the pairs of one folder in this layout, unsorted.
pub(crate) fn list(dir: &Path) -> Result<Vec<PairPaths>> {
    let mut out = Vec::new();
    for name in file_names(dir)? {
        let (stem, ext) = split_ext(&name);
        if ext != "tif" && ext != "tiff" {
            continue;
        }
        let Some(prefix) = stem.strip_suffix("_LEFT_RGB") else {
            continue;
        };
        let right = first_existing(dir, &format!("{prefix}_RIGHT_RGB"), TIF).ok_or_else(|| {
            Error::Layout {
                path: dir.join(&name),
                reason: format!("left image without its right image {prefix}_RIGHT_RGB.tif"),
            }
        })?;
        out.push(PairPaths {
            name: prefix.to_string(),
            left: dir.join(&name),
            right,
            disp: first_existing(dir, &format!("{prefix}_LEFT_DSP"), TIF),
        });
    }
    Ok(out)
}
