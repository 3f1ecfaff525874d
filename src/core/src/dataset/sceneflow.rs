//! SceneFlow: `frames_cleanpass/` (else `frames_finalpass/`) with `.../left/` and `.../right/`
//! PNG frames, and `disparity/` with the same relative paths as PFM.

use super::pairs::{file_names, first_existing, split_ext, PairPaths};
use crate::error::{Error, Result};
use std::path::Path;

/// Lists the pairs of one folder in this layout, unsorted.
pub(crate) fn list(root: &Path) -> Result<Vec<PairPaths>> {
    let frames = ["frames_cleanpass", "frames_finalpass"]
        .iter()
        .map(|f| root.join(f))
        .find(|p| p.is_dir())
        .ok_or_else(|| Error::Layout {
            path: root.to_path_buf(),
            reason: "expected frames_cleanpass/ or frames_finalpass/ (SceneFlow layout)".into(),
        })?;
    let disp_root = root.join("disparity");
    let mut out = Vec::new();
    // every `left` folder below the frames root, depth-first in name order
    let mut stack = vec![frames.clone()];
    while let Some(d) = stack.pop() {
        let mut subdirs = Vec::new();
        for entry in std::fs::read_dir(&d).map_err(|e| Error::io(&d, e))? {
            let p = entry.map_err(|e| Error::io(&d, e))?.path();
            if p.is_dir()
                && !p
                    .file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with('.'))
            {
                subdirs.push(p);
            }
        }
        subdirs.sort();
        for sub in subdirs.into_iter().rev() {
            if sub.file_name().is_some_and(|n| n == "left") {
                let rel = sub
                    .parent()
                    .and_then(|p| p.strip_prefix(&frames).ok())
                    .map(Path::to_path_buf)
                    .unwrap_or_default();
                let right_dir = frames.join(&rel).join("right");
                let disp_dir = disp_root.join(&rel).join("left");
                for name in file_names(&sub)? {
                    let (stem, ext) = split_ext(&name);
                    if ext != "png" {
                        continue;
                    }
                    let right = right_dir.join(&name);
                    if !right.is_file() {
                        return Err(Error::Layout {
                            path: sub.join(&name),
                            reason: format!(
                                "left frame without its right frame {}",
                                right.display()
                            ),
                        });
                    }
                    let mut id: Vec<String> = rel
                        .components()
                        .map(|c| c.as_os_str().to_string_lossy().into_owned())
                        .collect();
                    id.push(stem.to_string());
                    out.push(PairPaths {
                        name: id.join("_"),
                        left: sub.join(&name),
                        right,
                        disp: first_existing(&disp_dir, stem, &["pfm", "PFM"]),
                    });
                }
            } else {
                stack.push(sub);
            }
        }
    }
    Ok(out)
}
