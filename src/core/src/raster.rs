//! A decoded multi-band image with its raw sample values, and the one intensity normalisation.

use crate::error::{Error, Result};
use crate::io::tiff::geo::GeoTags;
use crate::mask::Mask;
use crate::plane::Plane;
use std::path::Path;

/// A decoded image with its raw sample values.
#[derive(Clone, Debug, PartialEq)]
pub struct Raster {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Samples per pixel: 1, 3 or 4.
    pub bands: usize,
    /// 8 or 16 (unsigned integers) or 32 (IEEE float).
    pub bit_depth: u8,
    /// Band-interleaved raw values (`(y * width + x) * bands + band`), not normalised.
    pub data: Vec<f32>,
    /// GeoTIFF tags of the source, if any.
    pub geo: Option<GeoTags>,
}

impl Raster {
    /// The one intensity normalisation shared by training and the runner.
    ///
    /// Intensity is the mean of the first `min(3, bands)` bands divided by the full scale of the
    /// bit depth (255 or 65535), so it lies in [0, 1]; float rasters are taken as already
    /// normalised and passed through unchanged. A 4th band (alpha or NIR) is ignored. One
    /// intensity band lets a single model serve RGB WorldView-3 and panchromatic GaoFen-7
    /// tiles; per-image standardisation happens inside the network, so only the scale has to be
    /// fixed here.
    ///
    /// NaN or infinite pixels are an error (`Error::NonFinite` with their count and the first
    /// location) rather than being replaced: a network fed NaN silently produces NaN
    /// everywhere, and any replacement value would be a guess.
    pub fn intensity(&self, path_for_errors: &Path) -> Result<Plane> {
        self.intensity_masked(path_for_errors, Mask::default())
    }

    /// [`Raster::intensity`] with the pixels `mask` flags set to NaN (its marker for no data,
    /// see docs/DESIGN.md §2.6); with a mask, a NaN pixel counts as no data too.
    pub fn intensity_masked(&self, path_for_errors: &Path, mask: Mask) -> Result<Plane> {
        let n = self.width * self.height;
        if self.bands == 0 || self.data.len() != n * self.bands {
            return Err(Error::Raster {
                path: path_for_errors.to_path_buf(),
                reason: format!(
                    "raster data length {} does not match {}x{}x{}",
                    self.data.len(),
                    self.width,
                    self.height,
                    self.bands
                ),
            });
        }
        let used = self.bands.min(crate::contract::INTENSITY_BANDS);
        let scale = crate::contract::full_scale(self.bit_depth);
        let inv = 1.0 / (scale * used as f32);
        let mut out = Vec::with_capacity(n);
        let mut bad = 0usize;
        let mut first = None;
        for (i, px) in self.data.chunks_exact(self.bands).enumerate() {
            let v = px[..used].iter().sum::<f32>() * inv;
            if mask.any()
                && (v.is_nan()
                    || mask.masks(&px[..used], mask.alpha.and_then(|a| px.get(a).copied())))
            {
                out.push(f32::NAN);
                continue;
            }
            if !v.is_finite() {
                bad += 1;
                first.get_or_insert(i);
            }
            out.push(v);
        }
        if let Some(i) = first {
            return Err(Error::NonFinite {
                path: path_for_errors.to_path_buf(),
                count: bad,
                x: i % self.width.max(1),
                y: i / self.width.max(1),
            });
        }
        Ok(Plane {
            width: self.width,
            height: self.height,
            data: out,
        })
    }

    /// The samples as bytes for the 8-bit, 1- or 3-band writers (clamped, non-finite as 0):
    /// the writers accept only what they can store losslessly.
    pub(crate) fn to_u8(&self, path: &Path) -> Result<Vec<u8>> {
        if self.bit_depth != 8 {
            return Err(Error::unsupported(
                path,
                format!("{}-bit raster; expected 8-bit", self.bit_depth),
            ));
        }
        if self.bands != 1 && self.bands != 3 {
            return Err(Error::unsupported(
                path,
                format!("{} bands; expected 1 or 3", self.bands),
            ));
        }
        check_len(path, self.data.len(), self.width, self.height, self.bands)?;
        Ok(self
            .data
            .iter()
            .map(|&v| {
                if v.is_finite() {
                    v.clamp(0.0, 255.0).round() as u8
                } else {
                    0
                }
            })
            .collect())
    }
}

/// Checks that `len` values make a non-empty `w` x `h` x `bands` image before anything is
/// encoded, so a caller's slicing mistake is an error naming the file, not a corrupt output.
pub(crate) fn check_len(path: &Path, len: usize, w: usize, h: usize, bands: usize) -> Result<()> {
    if len != w * h * bands || w == 0 || h == 0 {
        return Err(Error::Raster {
            path: path.to_path_buf(),
            reason: format!("{len} values do not make a {w}x{h}x{bands} image"),
        });
    }
    Ok(())
}
