//! Whole-image TIFF decoding from memory: images for training tiles and disparity maps.
//!
//! Decoding from a byte slice (one `fs::read` by the caller) makes a short or corrupt file an
//! `Error::Decode`, never a panic or a partial image.

use super::chunks::{check_chunk_table, chunk_table};
use super::color::{bands_and_bits, check_sample_layout, float_bands, result_kind};
use super::geo::{read_geo, GeoTags};
use crate::error::{Error, Result};
use crate::plane::Plane;
use crate::raster::Raster;
use std::io::Cursor;
use std::path::Path;
use tiff::decoder::{Decoder, DecodingResult, Limits};
use tiff::tags::Tag;
use tiff::TiffError;

/// Largest decoded image the readers accept, in bytes: far above a 1024x1024 tile, large enough
/// for whole scenes, small enough that a corrupt header cannot make us allocate without bound.
const MAX_DECODE_BYTES: usize = 4 << 30;

/// Decoded bytes per file byte no TIFF compression exceeds (deflate's limit is about 1032).
const MAX_PACKING: u64 = 2048;

fn tiff_err(path: &Path, e: TiffError) -> Error {
    Error::tiff_decode(path, e, "image larger than the decoding limit")
}

fn tiff_decoder<'a>(path: &Path, bytes: &'a [u8]) -> Result<Decoder<Cursor<&'a [u8]>>> {
    let mut limits = Limits::default();
    limits.decoding_buffer_size = MAX_DECODE_BYTES;
    limits.intermediate_buffer_size = MAX_DECODE_BYTES;
    Ok(Decoder::new(Cursor::new(bytes))
        .map_err(|e| tiff_err(path, e))?
        .with_limits(limits))
}

/// Decodes a TIFF image: 8/16-bit unsigned with 1, 3 or 4 bands, or 32-bit float with one band,
/// striped or tiled, chunky or planar (returned interleaved), with its GeoTIFF tags.
pub(crate) fn decode_image(path: &Path, bytes: &[u8]) -> Result<Raster> {
    let mut dec = tiff_decoder(path, bytes)?;
    let (w, h) = dec.dimensions().map_err(|e| tiff_err(path, e))?;
    let (w, h) = (w as usize, h as usize);
    let ct = dec.colortype().map_err(|e| tiff_err(path, e))?;
    let (bands, bits) = bands_and_bits(path, ct)?;
    check_sample_layout(path, &mut dec, bands)?;
    let (offsets, counts) = chunk_table(path, &mut dec)?;
    check_chunk_table(path, &offsets, &counts, bytes.len() as u64)?;
    if !matches!(bits, 8 | 16 | 32) {
        return Err(Error::unsupported(
            path,
            format!("{bits}-bit samples; expected 8, 16 or 32"),
        ));
    }
    let planar = dec
        .find_tag_unsigned::<u16>(Tag::PlanarConfiguration)
        .map_err(|e| tiff_err(path, e))?
        .unwrap_or(1);
    let n = w
        .checked_mul(h)
        .and_then(|n| n.checked_mul(bands))
        .ok_or_else(|| Error::decode(path, "image dimensions overflow"))?;
    // No compression the decoder reads packs more than ~1032:1 (deflate; LZW and PackBits
    // less): a header claiming more pixels than that is damaged, and decoding it would first
    // allocate the claimed size.
    let most = (bytes.len() as u64)
        .saturating_mul(MAX_PACKING)
        .saturating_add(1 << 20);
    if (n as u64).saturating_mul(u64::from(bits / 8).max(1)) > most {
        return Err(Error::decode(
            path,
            format!(
                "{w} x {h} x {bands} samples cannot come from a file of {} bytes",
                bytes.len()
            ),
        ));
    }
    let mut buf = DecodingResult::U8(Vec::new());
    dec.read_image_to_buffer(&mut buf)
        .map_err(|e| tiff_err(path, e))?;
    let (bit_depth, data) = samples(path, buf, bands)?;
    if data.len() != n {
        return Err(Error::decode(
            path,
            format!(
                "decoded {} samples, expected {w}x{h}x{bands} = {n}",
                data.len()
            ),
        ));
    }
    let data = if planar == 2 && bands > 1 {
        interleave(&data, w * h, bands)
    } else {
        data
    };
    let geo: Option<GeoTags> = read_geo(path, &mut dec)?;
    Ok(Raster {
        width: w,
        height: h,
        bands,
        bit_depth,
        data,
        geo,
    })
}

/// The bit depth and the samples as f32 of a decoded buffer, for the types a raster may hold.
fn samples(path: &Path, buf: DecodingResult, bands: usize) -> Result<(u8, Vec<f32>)> {
    match buf {
        DecodingResult::U8(v) => Ok((8, v.into_iter().map(f32::from).collect())),
        DecodingResult::U16(v) => Ok((16, v.into_iter().map(f32::from).collect())),
        DecodingResult::F32(v) if bands == 1 => Ok((32, v)),
        DecodingResult::F32(_) => Err(float_bands(path, bands)),
        other => Err(Error::unsupported(
            path,
            format!(
                "sample type {}; expected u8, u16 or single-band f32",
                result_kind(&other)
            ),
        )),
    }
}

/// Separate planes interleaved, so that every consumer sees one layout.
fn interleave(data: &[f32], plane: usize, bands: usize) -> Vec<f32> {
    let mut out = vec![0.0; plane * bands];
    for b in 0..bands {
        for i in 0..plane {
            out[i * bands + b] = data[b * plane + i];
        }
    }
    out
}

/// Decodes a single-band float TIFF disparity map (float64 is narrowed), values as stored.
pub(crate) fn decode_disparity(path: &Path, bytes: &[u8]) -> Result<Plane> {
    let mut dec = tiff_decoder(path, bytes)?;
    let (w, h) = dec.dimensions().map_err(|e| tiff_err(path, e))?;
    let (w, h) = (w as usize, h as usize);
    match dec.colortype().map_err(|e| tiff_err(path, e))? {
        tiff::ColorType::Gray(_) => {}
        other => {
            return Err(Error::unsupported(
                path,
                format!("disparity must be single band, found {other:?}"),
            ))
        }
    }
    let mut buf = DecodingResult::F32(Vec::new());
    dec.read_image_to_buffer(&mut buf)
        .map_err(|e| tiff_err(path, e))?;
    let data: Vec<f32> = match buf {
        DecodingResult::F32(v) => v,
        DecodingResult::F64(v) => v.into_iter().map(|x| x as f32).collect(),
        other => {
            return Err(Error::unsupported(
                path,
                format!(
                    "disparity samples are {}; expected float32",
                    result_kind(&other)
                ),
            ))
        }
    };
    if data.len() != w * h {
        return Err(Error::decode(
            path,
            format!("decoded {} values for {w}x{h}", data.len()),
        ));
    }
    Ok(Plane {
        width: w,
        height: h,
        data,
    })
}
