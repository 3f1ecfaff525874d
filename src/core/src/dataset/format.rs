//! The dataset layouts by name, and guessing a folder's layout.

use super::pairs::{file_names, split_ext};
use crate::error::{Error, Result};
use std::fmt;
use std::path::Path;
use std::str::FromStr;

/// Dataset layout.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// US3D track-2: `<prefix>_LEFT_RGB.tif`, `_RIGHT_RGB.tif`, `_LEFT_DSP.tif` in one folder.
    Us3d,
    /// WHU-Stereo split folder: `left/`, `right/`, `disp/` with `_left_`/`_right_`/`_disparity_`.
    Whu,
    /// `left/`, `right/`, optional `disp/`, the same file stem in each.
    Folder,
    /// SceneFlow (FlyingThings3D / Driving / Monkaa, or any subset of them): under the root,
    /// `frames_cleanpass/` (else `frames_finalpass/`) holds `.../left/NNNN.png` and
    /// `.../right/NNNN.png`, and `disparity/` the same relative paths as `.pfm`.
    SceneFlow,
}

impl FromStr for Format {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "us3d" => Ok(Format::Us3d),
            "whu" => Ok(Format::Whu),
            "folder" => Ok(Format::Folder),
            "sceneflow" => Ok(Format::SceneFlow),
            other => Err(Error::UnknownName {
                kind: "dataset format",
                name: other.to_string(),
                expected: "us3d, whu, folder or sceneflow",
            }),
        }
    }
}

impl fmt::Display for Format {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Format::Us3d => "us3d",
            Format::Whu => "whu",
            Format::Folder => "folder",
            Format::SceneFlow => "sceneflow",
        })
    }
}

/// Guesses the layout of `dir`: US3D if it holds `*_LEFT_RGB.tif`, WHU if `left/` holds
/// `*_left_*` files, Folder if it has `left/` and `right/`; None otherwise (including a WHU root
/// with train/val/test, where the caller must pick the split).
pub fn detect_format(dir: &Path) -> Option<Format> {
    if dir.join("frames_cleanpass").is_dir() || dir.join("frames_finalpass").is_dir() {
        return Some(Format::SceneFlow);
    }
    let names = file_names(dir).ok()?;
    if names.iter().any(|n| {
        let (stem, ext) = split_ext(n);
        (ext == "tif" || ext == "tiff") && stem.ends_with("_LEFT_RGB")
    }) {
        return Some(Format::Us3d);
    }
    let (ld, rd) = (dir.join("left"), dir.join("right"));
    if ld.is_dir() && rd.is_dir() {
        let left = file_names(&ld).ok()?;
        if left.iter().any(|n| split_ext(n).0.contains("_left_")) {
            return Some(Format::Whu);
        }
        return Some(Format::Folder);
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn format_parse_display() {
        for f in [Format::Us3d, Format::Whu, Format::Folder, Format::SceneFlow] {
            assert_eq!(f.to_string().parse::<Format>().unwrap(), f);
        }
        assert!("kitti".parse::<Format>().is_err());
    }
}
