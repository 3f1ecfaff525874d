//! Which pixels of a view hold no data: a GDAL no-data value (the GDAL_NODATA tag, or one given
//! by a caller) and an alpha band. Masked pixels become NaN in the intensity plane, the runner's
//! one marker for them: they stay out of the scene statistics, are filled before the network
//! sees them and come out invalid (docs/DESIGN.md §2.6).

use crate::error::{Error, Result};
use std::path::Path;

/// How a view marks pixels without data.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Mask {
    /// A pixel whose intensity bands all equal this raw value (NaN matches NaN) has no data.
    pub nodata: Option<f32>,
    /// The sample index of an alpha band: a pixel whose alpha is 0 has no data.
    pub alpha: Option<usize>,
}

impl Mask {
    /// Whether any pixel can be masked.
    pub fn any(&self) -> bool {
        self.nodata.is_some() || self.alpha.is_some()
    }

    /// Whether a raw sample value equals the no-data value.
    pub fn is_nodata(&self, raw: f32) -> bool {
        match self.nodata {
            Some(nd) if nd.is_nan() => raw.is_nan(),
            Some(nd) => raw == nd,
            None => false,
        }
    }

    /// Reads a GDAL_NODATA text as GDAL writes it (a decimal number, `nan`, `inf`; NUL and
    /// blanks around it): an unreadable value is an error, because guessing would either mask
    /// real pixels or let no-data pixels through.
    pub fn parse_nodata(path: &Path, text: &str) -> Result<f32> {
        let t = text.trim_matches(|c: char| c == '\0' || c.is_whitespace());
        t.parse::<f64>().map(|v| v as f32).map_err(|_| {
            Error::decode(
                path,
                format!("GDAL_NODATA {t:?} is not a number (GDAL writes e.g. 0, -9999 or nan)"),
            )
        })
    }

    /// Raw samples of one pixel (its first `used` intensity bands, then the alpha sample if
    /// any): whether the pixel has no data.
    pub fn masks(&self, intensity: &[f32], alpha: Option<f32>) -> bool {
        let nd = self.nodata.is_some() && intensity.iter().all(|&v| self.is_nodata(v));
        nd || alpha == Some(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nodata_text_and_matching() {
        let p = Path::new("x.tif");
        assert_eq!(Mask::parse_nodata(p, "-9999\0").unwrap(), -9999.0);
        assert!(Mask::parse_nodata(p, " nan ").unwrap().is_nan());
        assert!(Mask::parse_nodata(p, "none").is_err());
        let m = Mask {
            nodata: Some(0.0),
            alpha: None,
        };
        assert!(m.masks(&[0.0, 0.0, 0.0], None));
        assert!(!m.masks(&[0.0, 3.0, 0.0], None)); // one real band keeps the pixel
        let a = Mask {
            nodata: None,
            alpha: Some(3),
        };
        assert!(a.masks(&[5.0], Some(0.0)) && !a.masks(&[5.0], Some(255.0)));
        let n = Mask {
            nodata: Some(f32::NAN),
            alpha: None,
        };
        assert!(n.masks(&[f32::NAN], None) && !n.masks(&[1.0], None));
    }
}
