//! PNG images: decoding to a [`Raster`] and the 8-bit writers (previews, masks, RGB images).

use crate::error::{Error, Result};
use crate::fsutil::write_atomic;
use crate::raster::{check_len, Raster};
use std::path::Path;

/// Decodes an 8/16-bit PNG with 1, 3 or 4 bands (no georeferencing: PNG has none).
pub(crate) fn decode_png(path: &Path, bytes: &[u8]) -> Result<Raster> {
    use image::DynamicImage as D;
    let img =
        image::load_from_memory_with_format(bytes, image::ImageFormat::Png).map_err(
            |e| match e {
                image::ImageError::Unsupported(u) => Error::unsupported(path, u.to_string()),
                other => Error::decode(path, other.to_string()),
            },
        )?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let (bands, bit_depth, data): (usize, u8, Vec<f32>) = match img {
        D::ImageLuma8(b) => (1, 8, b.into_raw().into_iter().map(f32::from).collect()),
        D::ImageRgb8(b) => (3, 8, b.into_raw().into_iter().map(f32::from).collect()),
        D::ImageRgba8(b) => (4, 8, b.into_raw().into_iter().map(f32::from).collect()),
        D::ImageLuma16(b) => (1, 16, b.into_raw().into_iter().map(f32::from).collect()),
        D::ImageRgb16(b) => (3, 16, b.into_raw().into_iter().map(f32::from).collect()),
        D::ImageRgba16(b) => (4, 16, b.into_raw().into_iter().map(f32::from).collect()),
        D::ImageLumaA8(_) | D::ImageLumaA16(_) => {
            return Err(Error::unsupported(
                path,
                "2 bands (grey + alpha); expected 1, 3 or 4",
            ))
        }
        other => {
            return Err(Error::unsupported(
                path,
                format!("PNG colour type {:?}", other.color()),
            ));
        }
    };
    Ok(Raster {
        width: w,
        height: h,
        bands,
        bit_depth,
        data,
        geo: None,
    })
}

/// Encodes 8-bit pixels of colour type `ct` as PNG and writes them atomically.
pub(crate) fn encode_png(
    path: &Path,
    w: usize,
    h: usize,
    bytes: &[u8],
    ct: image::ExtendedColorType,
) -> Result<()> {
    use image::ImageEncoder;
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(bytes, w as u32, h as u32, ct)
        .map_err(|source| Error::PngEncode {
            path: path.to_path_buf(),
            source,
        })?;
    write_atomic(path, &out)
}

/// Writes 8-bit RGB pixels (`width * height * 3` bytes) as a PNG, atomically.
pub fn write_png_rgb(path: &Path, width: usize, height: usize, rgb: &[u8]) -> Result<()> {
    check_len(path, rgb.len(), width, height, 3)?;
    encode_png(path, width, height, rgb, image::ExtendedColorType::Rgb8)
}

/// Writes an 8-bit, 1- or 3-band raster as PNG (previews), atomically.
pub fn write_raster_png(path: &Path, r: &Raster) -> Result<()> {
    let bytes = r.to_u8(path)?;
    let ct = if r.bands == 1 {
        image::ExtendedColorType::L8
    } else {
        image::ExtendedColorType::Rgb8
    };
    encode_png(path, r.width, r.height, &bytes, ct)
}
