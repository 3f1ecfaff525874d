//! WHU-Stereo, one split folder: `left/`, `right/`, `disp/` with `_left_`/`_right_`/`_disparity_`.

use super::pairs::{file_names, first_existing, split_ext, PairPaths, TIF};
use crate::error::{Error, Result};
use std::path::Path;

/// Lists the pairs of one folder in this layout, unsorted.
pub(crate) fn list(dir: &Path) -> Result<Vec<PairPaths>> {
    let (ld, rd, dd) = (dir.join("left"), dir.join("right"), dir.join("disp"));
    if !ld.is_dir() {
        let split = ["train", "val", "test"]
            .iter()
            .any(|s| dir.join(s).join("left").is_dir());
        let hint = if split {
            " (it has train/val/test: pass one split folder)"
        } else {
            ""
        };
        return Err(Error::Layout {
            path: dir.to_path_buf(),
            reason: format!("no left/ folder{hint}"),
        });
    }
    let mut out = Vec::new();
    for name in file_names(&ld)? {
        let (stem, ext) = split_ext(&name);
        if ext != "tif" && ext != "tiff" {
            continue;
        }
        let Some(i) = stem.rfind("_left_") else {
            return Err(Error::Layout {
                path: ld.join(&name),
                reason: "does not follow <name>_left_<n>.tiff".into(),
            });
        };
        let (head, tail) = (&stem[..i], &stem[i + "_left_".len()..]);
        let right = first_existing(&rd, &format!("{head}_right_{tail}"), TIF).ok_or_else(|| {
            Error::Layout {
                path: ld.join(&name),
                reason: format!(
                    "left image without its right image {}",
                    rd.join(format!("{head}_right_{tail}.tiff")).display()
                ),
            }
        })?;
        out.push(PairPaths {
            name: format!("{head}_{tail}"),
            left: ld.join(&name),
            right,
            disp: first_existing(&dd, &format!("{head}_disparity_{tail}"), TIF),
        });
    }
    Ok(out)
}
