//! Finding stereo pairs on disk (US3D track-2, WHU-Stereo, plain folders) and loading them.

use super::raster::{read_disparity, read_raster, GeoTags, Plane};
use crate::error::{Error, Result};
use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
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
            other => Err(Error::Invalid(format!(
                "unknown dataset format '{other}' (expected us3d, whu, folder or sceneflow)"
            ))),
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
fn file_names(dir: &Path) -> Result<Vec<String>> {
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

fn split_ext(name: &str) -> (&str, String) {
    match name.rfind('.') {
        Some(i) => (&name[..i], name[i + 1..].to_ascii_lowercase()),
        None => (name, String::new()),
    }
}

fn first_existing(dir: &Path, stem: &str, exts: &[&str]) -> Option<PathBuf> {
    exts.iter()
        .map(|e| dir.join(format!("{stem}.{e}")))
        .find(|p| p.is_file())
}

const TIF: &[&str] = &["tif", "tiff", "TIF", "TIFF"];

/// Lists the stereo pairs of `dir` in `format`, sorted by name.
///
/// A left image without its right image is an error naming the file (a silently skipped pair
/// would bias an evaluation); a listing with no pair at all is an error too.
pub fn list_pairs(dir: &Path, format: Format) -> Result<Vec<PairPaths>> {
    if !dir.is_dir() {
        return Err(Error::io(
            dir,
            std::io::Error::new(
                std::io::ErrorKind::NotFound,
                "dataset folder does not exist",
            ),
        ));
    }
    let mut pairs = match format {
        Format::Us3d => list_us3d(dir)?,
        Format::Whu => list_whu(dir)?,
        Format::Folder => list_folder(dir)?,
        Format::SceneFlow => list_sceneflow(dir)?,
    };
    if pairs.is_empty() {
        return Err(Error::Invalid(format!(
            "{}: no stereo pairs found (format {format})",
            dir.display()
        )));
    }
    pairs.sort_by(|a, b| a.name.cmp(&b.name));
    for w in pairs.windows(2) {
        if w[0].name == w[1].name {
            return Err(Error::Invalid(format!(
                "{}: two pairs named '{}' ({} and {})",
                dir.display(),
                w[0].name,
                w[0].left.display(),
                w[1].left.display()
            )));
        }
    }
    Ok(pairs)
}

fn list_us3d(dir: &Path) -> Result<Vec<PairPaths>> {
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
            Error::Invalid(format!(
                "{}: left image without its right image {prefix}_RIGHT_RGB.tif",
                dir.join(&name).display()
            ))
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

fn list_whu(dir: &Path) -> Result<Vec<PairPaths>> {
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
        return Err(Error::Invalid(format!(
            "{}: no left/ folder{hint}",
            dir.display()
        )));
    }
    let mut out = Vec::new();
    for name in file_names(&ld)? {
        let (stem, ext) = split_ext(&name);
        if ext != "tif" && ext != "tiff" {
            continue;
        }
        let Some(i) = stem.rfind("_left_") else {
            return Err(Error::Invalid(format!(
                "{}: does not follow <name>_left_<n>.tiff",
                ld.join(&name).display()
            )));
        };
        let (head, tail) = (&stem[..i], &stem[i + "_left_".len()..]);
        let right = first_existing(&rd, &format!("{head}_right_{tail}"), TIF).ok_or_else(|| {
            Error::Invalid(format!(
                "{}: left image without its right image {}",
                ld.join(&name).display(),
                rd.join(format!("{head}_right_{tail}.tiff")).display()
            ))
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

fn list_sceneflow(root: &Path) -> Result<Vec<PairPaths>> {
    let frames = ["frames_cleanpass", "frames_finalpass"]
        .iter()
        .map(|f| root.join(f))
        .find(|p| p.is_dir())
        .ok_or_else(|| {
            Error::Invalid(format!(
                "{}: expected frames_cleanpass/ or frames_finalpass/ (SceneFlow layout)",
                root.display()
            ))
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
                        return Err(Error::Invalid(format!(
                            "{}: left frame without its right frame {}",
                            sub.join(&name).display(),
                            right.display()
                        )));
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

fn list_folder(dir: &Path) -> Result<Vec<PairPaths>> {
    let (ld, rd, dd) = (dir.join("left"), dir.join("right"), dir.join("disp"));
    if !ld.is_dir() || !rd.is_dir() {
        return Err(Error::Invalid(format!(
            "{}: expected left/ and right/ folders",
            dir.display()
        )));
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
            return Err(Error::Invalid(format!(
                "{} and {}: two left images with the same name",
                prev.display(),
                ld.join(&name).display()
            )));
        }
        let right = first_existing(&rd, stem, IMG).ok_or_else(|| {
            Error::Invalid(format!(
                "{}: left image without its right image {}/{stem}.*",
                ld.join(&name).display(),
                rd.display()
            ))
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

/// One loaded pair: intensities in [0, 1] and the raw disparity ground truth.
#[derive(Clone, Debug)]
pub struct StereoSample {
    /// Pair name.
    pub name: String,
    /// Left intensity.
    pub left: Plane,
    /// Right intensity.
    pub right: Plane,
    /// Left disparity ground truth (-999 / non-finite = invalid), if present.
    pub disp: Option<Plane>,
    /// GeoTIFF tags of the left image, to be copied to outputs.
    pub geo: Option<GeoTags>,
}

fn same_size(what: &str, a: &Plane, b: &Plane) -> Result<()> {
    if a.width != b.width || a.height != b.height {
        return Err(Error::SizeMismatch {
            what: what.to_string(),
            a_w: a.width,
            a_h: a.height,
            b_w: b.width,
            b_h: b.height,
        });
    }
    Ok(())
}

/// Loads a pair: intensity of both views (see `Raster::intensity`) and the ground truth;
/// left, right and disparity must have the same size (`Error::SizeMismatch`).
pub fn load_sample(p: &PairPaths) -> Result<StereoSample> {
    let lr = read_raster(&p.left)?;
    let left = lr.intensity(&p.left)?;
    let right = read_raster(&p.right)?.intensity(&p.right)?;
    same_size(&format!("{}: left vs right", p.name), &left, &right)?;
    let disp = match &p.disp {
        Some(d) => {
            let d = read_disparity(d)?;
            same_size(&format!("{}: left vs disparity", p.name), &left, &d)?;
            Some(d)
        }
        None => None,
    };
    Ok(StereoSample {
        name: p.name.clone(),
        left,
        right,
        disp,
        geo: lr.geo,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::raster::{write_disparity_tiff, write_raster_tiff, Raster};

    fn touch(p: &Path) {
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, b"x").unwrap();
    }

    #[test]
    fn format_parse_display() {
        for f in [Format::Us3d, Format::Whu, Format::Folder, Format::SceneFlow] {
            assert_eq!(f.to_string().parse::<Format>().unwrap(), f);
        }
        assert!("kitti".parse::<Format>().is_err());
    }

    #[test]
    fn us3d_listing() {
        let t = tempfile::tempdir().unwrap();
        let d = t.path();
        for n in [
            "OMA_1_LEFT_RGB.tif",
            "OMA_1_RIGHT_RGB.tif",
            "OMA_1_LEFT_DSP.tif",
        ] {
            touch(&d.join(n));
        }
        for n in ["JAX_2_LEFT_RGB.tiff", "JAX_2_RIGHT_RGB.tiff", "notes.txt"] {
            touch(&d.join(n));
        }
        let p = list_pairs(d, Format::Us3d).unwrap();
        assert_eq!(p.len(), 2);
        assert_eq!(p[0].name, "JAX_2");
        assert!(p[0].disp.is_none());
        assert_eq!(p[1].name, "OMA_1");
        assert_eq!(p[1].right, d.join("OMA_1_RIGHT_RGB.tif"));
        assert_eq!(
            p[1].disp.as_deref(),
            Some(d.join("OMA_1_LEFT_DSP.tif").as_path())
        );
        assert_eq!(detect_format(d), Some(Format::Us3d));
        touch(&d.join("OMA_3_LEFT_RGB.tif"));
        let e = list_pairs(d, Format::Us3d).unwrap_err().to_string();
        assert!(e.contains("OMA_3_LEFT_RGB.tif"), "{e}");
    }

    #[test]
    fn whu_listing() {
        let t = tempfile::tempdir().unwrap();
        let d = t.path().join("train");
        touch(&d.join("left/KM_left_7.tiff"));
        touch(&d.join("right/KM_right_7.tiff"));
        touch(&d.join("disp/KM_disparity_7.tiff"));
        touch(&d.join("left/KM_left_8.tiff"));
        touch(&d.join("right/KM_right_8.tiff"));
        let p = list_pairs(&d, Format::Whu).unwrap();
        assert_eq!(p.len(), 2);
        assert_eq!(p[0].name, "KM_7");
        assert_eq!(p[0].disp, Some(d.join("disp/KM_disparity_7.tiff")));
        assert_eq!(p[1].disp, None);
        assert_eq!(detect_format(&d), Some(Format::Whu));
        // The root with splits is not a dataset by itself, and says why.
        let e = list_pairs(t.path(), Format::Whu).unwrap_err().to_string();
        assert!(e.contains("split"), "{e}");
        assert_eq!(detect_format(t.path()), None);
        touch(&d.join("left/KM_left_9.tiff"));
        let e = list_pairs(&d, Format::Whu).unwrap_err().to_string();
        assert!(e.contains("KM_left_9.tiff"), "{e}");
    }

    #[test]
    fn folder_listing_and_empty() {
        let t = tempfile::tempdir().unwrap();
        let d = t.path();
        std::fs::create_dir_all(d.join("left")).unwrap();
        std::fs::create_dir_all(d.join("right")).unwrap();
        assert!(list_pairs(d, Format::Folder)
            .unwrap_err()
            .to_string()
            .contains("no stereo"));
        touch(&d.join("left/b.png"));
        touch(&d.join("right/b.png"));
        touch(&d.join("disp/b.pfm"));
        touch(&d.join("left/a.tif"));
        touch(&d.join("right/a.png"));
        let p = list_pairs(d, Format::Folder).unwrap();
        assert_eq!(
            p.iter().map(|p| p.name.as_str()).collect::<Vec<_>>(),
            ["a", "b"]
        );
        assert_eq!(p[0].right, d.join("right/a.png"));
        assert_eq!(p[1].disp, Some(d.join("disp/b.pfm")));
        assert_eq!(detect_format(d), Some(Format::Folder));
        touch(&d.join("left/c.png"));
        assert!(list_pairs(d, Format::Folder)
            .unwrap_err()
            .to_string()
            .contains("c.png"));
    }

    #[test]
    fn sceneflow_listing_walks_sequences_and_pairs_pfm_disparity() {
        let t = tempfile::tempdir().unwrap();
        let d = t.path();
        assert!(list_pairs(d, Format::SceneFlow).is_err());
        for seq in ["TRAIN/A/0000", "TRAIN/B/0001"] {
            for f in ["0006", "0007"] {
                touch(&d.join(format!("frames_cleanpass/{seq}/left/{f}.png")));
                touch(&d.join(format!("frames_cleanpass/{seq}/right/{f}.png")));
                touch(&d.join(format!("disparity/{seq}/left/{f}.pfm")));
            }
        }
        // a frame without disparity still lists (unsupervised use), without a right frame fails
        touch(&d.join("frames_cleanpass/TRAIN/B/0001/left/0008.png"));
        touch(&d.join("frames_cleanpass/TRAIN/B/0001/right/0008.png"));
        assert_eq!(detect_format(d), Some(Format::SceneFlow));
        let p = list_pairs(d, Format::SceneFlow).unwrap();
        assert_eq!(p.len(), 5);
        assert_eq!(p[0].name, "TRAIN_A_0000_0006");
        assert_eq!(
            p[0].disp,
            Some(d.join("disparity/TRAIN/A/0000/left/0006.pfm"))
        );
        assert_eq!(p[4].name, "TRAIN_B_0001_0008");
        assert!(p[4].disp.is_none());
        touch(&d.join("frames_cleanpass/TRAIN/B/0001/left/0009.png"));
        assert!(list_pairs(d, Format::SceneFlow)
            .unwrap_err()
            .to_string()
            .contains("0009.png"));
    }

    #[test]
    fn load_sample_checks_sizes() {
        let t = tempfile::tempdir().unwrap();
        let d = t.path();
        let img = |w: usize, h: usize| Raster {
            width: w,
            height: h,
            bands: 3,
            bit_depth: 8,
            data: (0..w * h * 3).map(|i| (i % 256) as f32).collect(),
            geo: None,
        };
        write_raster_tiff(&d.join("A_LEFT_RGB.tif"), &img(8, 6)).unwrap();
        write_raster_tiff(&d.join("A_RIGHT_RGB.tif"), &img(8, 6)).unwrap();
        write_disparity_tiff(&d.join("A_LEFT_DSP.tif"), &Plane::filled(8, 6, 1.5), None).unwrap();
        write_raster_tiff(&d.join("B_LEFT_RGB.tif"), &img(8, 6)).unwrap();
        write_raster_tiff(&d.join("B_RIGHT_RGB.tif"), &img(7, 6)).unwrap();
        let p = list_pairs(d, Format::Us3d).unwrap();
        let s = load_sample(&p[0]).unwrap();
        assert_eq!((s.left.width, s.left.height), (8, 6));
        assert_eq!(s.disp.unwrap().data[0], 1.5);
        // Pixel 0 is (0, 1, 2) / 255 averaged.
        assert!((s.left.data[0] - 1.0 / 255.0).abs() < 1e-7);
        assert!(matches!(
            load_sample(&p[1]),
            Err(Error::SizeMismatch { .. })
        ));
        std::fs::remove_file(d.join("B_RIGHT_RGB.tif")).unwrap();
        write_raster_tiff(&d.join("B_RIGHT_RGB.tif"), &img(8, 6)).unwrap();
        write_disparity_tiff(&d.join("B_LEFT_DSP.tif"), &Plane::filled(8, 5, 0.0), None).unwrap();
        let p = list_pairs(d, Format::Us3d).unwrap();
        assert!(matches!(
            load_sample(&p[1]),
            Err(Error::SizeMismatch { .. })
        ));
    }
}
