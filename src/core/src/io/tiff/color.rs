//! TIFF colour types and sample formats: which band counts and bit depths the project reads,
//! decided once for the whole-image decoder and the streaming reader, so that both accept and
//! reject the same files with the same words.

use crate::error::{Error, Result};
use std::path::Path;
use tiff::decoder::DecodingResult;
use tiff::ColorType;

/// Bands and bits per sample of a colour type; only 1, 3 or 4 bands are accepted (grey, RGB,
/// RGB + alpha or NIR), since intensity needs one or three colour bands.
pub(crate) fn bands_and_bits(path: &Path, ct: ColorType) -> Result<(usize, u8)> {
    let (bands, bits) = match ct {
        ColorType::Gray(b) => (1usize, b),
        ColorType::RGB(b) => (3, b),
        ColorType::RGBA(b) => (4, b),
        ColorType::Multiband {
            bit_depth,
            num_samples,
        } => (num_samples as usize, bit_depth),
        ColorType::GrayA(_) => {
            return Err(Error::unsupported(
                path,
                "2 bands (grey + alpha); expected 1, 3 or 4",
            ))
        }
        other => {
            return Err(Error::unsupported(
                path,
                format!("TIFF colour type {other:?}"),
            ))
        }
    };
    if !matches!(bands, 1 | 3 | 4) {
        return Err(Error::unsupported(
            path,
            format!("{bands} bands; expected 1, 3 or 4"),
        ));
    }
    Ok((bands, bits))
}

/// The bit depth of a [`crate::raster::Raster`] from the BitsPerSample and SampleFormat tags (format 1
/// unsigned, 2 signed, 3 float): unsigned 8/16-bit, or float32 with a single band. The
/// streaming reader needs this before decoding any chunk; the whole-image decoder learns the
/// same from the decoded buffer's type instead.
pub(crate) fn bit_depth(path: &Path, bits: u8, format: u16, bands: usize) -> Result<u8> {
    match (bits, format) {
        (8, 1) => Ok(8),
        (16, 1) => Ok(16),
        (32, 3) if bands == 1 => Ok(32),
        (32, 3) => Err(float_bands(path, bands)),
        _ => {
            let kind = match format {
                2 => "signed integer",
                3 => "float",
                _ => "unsigned integer",
            };
            Err(Error::unsupported(
                path,
                format!("{bits}-bit {kind} samples; expected unsigned 8/16-bit or float32"),
            ))
        }
    }
}

/// Refuses the sample layout the `tiff` decoder (0.11) gets wrong without an error: four
/// samples per pixel whose 4th is not alpha (ExtraSamples 0 "unspecified", as
/// `gdal_translate -b 1 -b 2 -b 3 -b 1 -co PHOTOMETRIC=RGB` writes). The decoder reports such a
/// file as 3-band RGB and drops the 4th sample while expanding each chunk; with horizontal
/// differencing (Predictor 2) it then undoes the predictor with a 4-sample stride on 3-sample
/// rows, and on some strip layouts the samples come out misaligned even without it: plausible
/// garbage either way (EPE 16 px instead of 1.1 on a real pair). A 4th sample marked as alpha
/// (ExtraSamples 1 or 2) decodes correctly and is honoured as a mask.
pub(crate) fn check_sample_layout<R: std::io::Read + std::io::Seek>(
    path: &Path,
    dec: &mut tiff::decoder::Decoder<R>,
    bands: usize,
) -> Result<()> {
    let err = |e| Error::tiff_decode(path, e, "a TIFF tag exceeds the decoding limit");
    let spp = dec
        .find_tag_unsigned::<u16>(tiff::tags::Tag::SamplesPerPixel)
        .map_err(err)?
        .unwrap_or(1);
    if usize::from(spp) <= bands {
        return Ok(());
    }
    let predictor = dec
        .find_tag_unsigned::<u16>(tiff::tags::Tag::Predictor)
        .map_err(err)?
        .unwrap_or(1);
    let with = if predictor == 2 {
        " with horizontal differencing (Predictor 2)"
    } else {
        ""
    };
    Err(Error::unsupported(
        path,
        format!(
            "{spp} samples per pixel, the last not marked as alpha (ExtraSamples 0){with}, which \
             the TIFF decoder misreads; rewrite it with 3 bands (gdal_translate -b 1 -b 2 -b 3) \
             or mark the 4th band as alpha"
        ),
    ))
}

/// Float samples come only as single-band disparity or intensity.
pub(crate) fn float_bands(path: &Path, bands: usize) -> Error {
    Error::unsupported(path, format!("float32 with {bands} bands; expected 1"))
}

/// The sample type of a decoded buffer, for error messages.
pub(crate) fn result_kind(r: &DecodingResult) -> &'static str {
    match r {
        DecodingResult::U8(_) => "u8",
        DecodingResult::U16(_) => "u16",
        DecodingResult::U32(_) => "u32",
        DecodingResult::U64(_) => "u64",
        DecodingResult::F16(_) => "f16",
        DecodingResult::F32(_) => "f32",
        DecodingResult::F64(_) => "f64",
        DecodingResult::I8(_) => "i8",
        DecodingResult::I16(_) => "i16",
        DecodingResult::I32(_) => "i32",
        DecodingResult::I64(_) => "i64",
    }
}
