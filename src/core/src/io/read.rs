//! Reading any supported file by its signature, not its extension: PNG and TIFF images, TIFF
//! and PFM disparity maps.
//!
//! Everything is decoded from memory after one `fs::read`, so that a missing file is always an
//! `Error::Io` and a short or corrupt file is always an `Error::Decode`, never a panic.

use super::pfm::decode_pfm;
use super::png::decode_png;
use super::tiff::decode::{decode_disparity, decode_image};
use crate::error::{Error, Result};
use crate::plane::Plane;
use crate::raster::Raster;
use std::path::Path;

enum Kind {
    Png,
    Tiff,
    Pfm,
}

fn sniff(bytes: &[u8]) -> Option<Kind> {
    if bytes.starts_with(b"\x89PNG") {
        Some(Kind::Png)
    } else if bytes.starts_with(b"II*\0")
        || bytes.starts_with(b"MM\0*")
        || bytes.starts_with(b"II+\0")
        || bytes.starts_with(b"MM\0+")
    {
        Some(Kind::Tiff)
    } else if bytes.starts_with(b"Pf") || bytes.starts_with(b"PF") {
        Some(Kind::Pfm)
    } else {
        None
    }
}

fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

/// Reads a PNG or TIFF image: 8/16-bit unsigned with 1, 3 or 4 bands, or 32-bit float with one
/// band. Striped and tiled TIFF, uncompressed, LZW or deflate (whatever `tiff` decodes).
pub fn read_raster(path: &Path) -> Result<Raster> {
    let bytes = read_bytes(path)?;
    match sniff(&bytes) {
        Some(Kind::Png) => decode_png(path, &bytes),
        Some(Kind::Tiff) => decode_image(path, &bytes),
        Some(Kind::Pfm) => Err(Error::unsupported(
            path,
            "PFM is read as disparity, not as an image",
        )),
        None => Err(Error::decode(
            path,
            "neither PNG nor TIFF (unknown file signature)",
        )),
    }
}

/// Reads a disparity map: single-band float TIFF (US3D, WHU-Stereo) or PFM (SceneFlow).
///
/// Values are returned as stored: -999 and non-finite values mark invalid ground truth and are
/// kept so that metrics can exclude them. PFM rows are stored bottom-to-top and flipped here;
/// SceneFlow disparities are positive and follow the same x_r = x_l - d convention.
pub fn read_disparity(path: &Path) -> Result<Plane> {
    let bytes = read_bytes(path)?;
    match sniff(&bytes) {
        Some(Kind::Tiff) => decode_disparity(path, &bytes),
        Some(Kind::Pfm) => decode_pfm(path, &bytes),
        Some(Kind::Png) => Err(Error::unsupported(
            path,
            "PNG disparity; expected float32 TIFF or PFM",
        )),
        None => Err(Error::decode(
            path,
            "neither TIFF nor PFM (unknown file signature)",
        )),
    }
}
