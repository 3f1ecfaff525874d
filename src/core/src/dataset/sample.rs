//! Loading a listed pair: both views' intensity and the disparity ground truth.

use super::pairs::PairPaths;
use crate::error::{Error, Result};
use crate::io::read::{read_disparity, read_raster};
use crate::io::tiff::geo::GeoTags;
use crate::plane::Plane;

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
    use crate::dataset::format::Format;
    use crate::dataset::list::list_pairs;
    use crate::io::tiff::write::{write_disparity_tiff, write_raster_tiff};
    use crate::raster::Raster;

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
