//! Listing the stereo pairs of a dataset folder, whatever its layout.

use super::format::Format;
use super::pairs::PairPaths;
use super::{folder, sceneflow, us3d, whu};
use crate::error::{Error, Result};
use std::path::Path;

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
        Format::Us3d => us3d::list(dir)?,
        Format::Whu => whu::list(dir)?,
        Format::Folder => folder::list(dir)?,
        Format::SceneFlow => sceneflow::list(dir)?,
    };
    if pairs.is_empty() {
        return Err(Error::Layout {
            path: dir.to_path_buf(),
            reason: format!("no stereo pairs found (format {format})"),
        });
    }
    pairs.sort_by(|a, b| a.name.cmp(&b.name));
    for w in pairs.windows(2) {
        if w[0].name == w[1].name {
            return Err(Error::Layout {
                path: dir.to_path_buf(),
                reason: format!(
                    "two pairs named '{}' ({} and {})",
                    w[0].name,
                    w[0].left.display(),
                    w[1].left.display()
                ),
            });
        }
    }
    Ok(pairs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::format::detect_format;

    fn touch(p: &Path) {
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, b"x").unwrap();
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
}
