//! GeoTIFF georeferencing and the GDAL no-data tag: the one place that knows their TIFF tags,
//! for reading and for both writers (whole-image and streaming), so outputs overlay their
//! input in GDAL and QGIS whichever writer made them.

use crate::error::{Error, Result};
use std::path::Path;
use tiff::decoder::Decoder;
use tiff::tags::Tag;
use tiff::TiffError;

/// The tag GDAL reads the no-data value from (ASCII).
pub(crate) const NODATA_TAG: Tag = Tag::GdalNodata;

/// The raw GeoTIFF tags of a TIFF, kept so that outputs can carry the input's georeferencing.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GeoTags {
    /// ModelPixelScale (33550).
    pub pixel_scale: Option<Vec<f64>>,
    /// ModelTiepoint (33922).
    pub tiepoint: Option<Vec<f64>>,
    /// ModelTransformation (34264).
    pub transformation: Option<Vec<f64>>,
    /// GeoKeyDirectory (34735).
    pub key_directory: Option<Vec<u16>>,
    /// GeoDoubleParams (34736).
    pub double_params: Option<Vec<f64>>,
    /// GeoAsciiParams (34737).
    pub ascii_params: Option<String>,
}

impl GeoTags {
    /// True when no tag is present.
    pub fn is_empty(&self) -> bool {
        *self == GeoTags::default()
    }
}

/// The value of one GeoTIFF tag, typed as the TIFF field it is written as.
pub(crate) enum GeoValue<'a> {
    /// DOUBLE values.
    Doubles(&'a [f64]),
    /// SHORT values.
    Shorts(&'a [u16]),
    /// ASCII text, without its terminating NUL (writers add exactly one).
    Ascii(&'a str),
}

impl GeoTags {
    /// The present tags with their values, in one fixed order, for the writers.
    pub(crate) fn entries(&self) -> Vec<(Tag, GeoValue<'_>)> {
        let mut out = Vec::new();
        let doubles = [
            (Tag::ModelPixelScaleTag, &self.pixel_scale),
            (Tag::ModelTiepointTag, &self.tiepoint),
            (Tag::ModelTransformationTag, &self.transformation),
        ];
        for (tag, v) in doubles {
            if let Some(v) = v {
                out.push((tag, GeoValue::Doubles(&v[..])));
            }
        }
        if let Some(v) = &self.key_directory {
            out.push((Tag::GeoKeyDirectoryTag, GeoValue::Shorts(&v[..])));
        }
        if let Some(v) = &self.double_params {
            out.push((Tag::GeoDoubleParamsTag, GeoValue::Doubles(&v[..])));
        }
        if let Some(s) = &self.ascii_params {
            out.push((
                Tag::GeoAsciiParamsTag,
                GeoValue::Ascii(s.trim_end_matches('\0')),
            ));
        }
        out
    }
}

fn tiff_err(path: &Path, e: TiffError) -> Error {
    Error::tiff_decode(path, e, "image larger than the decoding limit")
}

/// Reads the GeoTIFF tags of the decoder's current image, if it has any (`path` names the file
/// in errors). Shared with the runner's streaming reader.
pub fn read_geo<R: std::io::Read + std::io::Seek>(
    path: &Path,
    dec: &mut Decoder<R>,
) -> Result<Option<GeoTags>> {
    let f64s = |dec: &mut Decoder<R>, tag: Tag| -> Result<Option<Vec<f64>>> {
        match dec.find_tag(tag).map_err(|e| tiff_err(path, e))? {
            None => Ok(None),
            Some(v) => v.into_f64_vec().map(Some).map_err(|e| tiff_err(path, e)),
        }
    };
    let pixel_scale = f64s(dec, Tag::ModelPixelScaleTag)?;
    let tiepoint = f64s(dec, Tag::ModelTiepointTag)?;
    let transformation = f64s(dec, Tag::ModelTransformationTag)?;
    let double_params = f64s(dec, Tag::GeoDoubleParamsTag)?;
    let key_directory = match dec
        .find_tag(Tag::GeoKeyDirectoryTag)
        .map_err(|e| tiff_err(path, e))?
    {
        None => None,
        Some(v) => Some(v.into_u16_vec().map_err(|e| tiff_err(path, e))?),
    };
    let ascii_params = match dec
        .find_tag(Tag::GeoAsciiParamsTag)
        .map_err(|e| tiff_err(path, e))?
    {
        None => None,
        Some(v) => Some(v.into_string().map_err(|e| tiff_err(path, e))?),
    };
    let geo = GeoTags {
        pixel_scale,
        tiepoint,
        transformation,
        key_directory,
        double_params,
        ascii_params,
    };
    Ok(if geo.is_empty() { None } else { Some(geo) })
}

/// GeoTIFF tags for the writers' tests.
#[cfg(test)]
pub(crate) fn sample_geo() -> GeoTags {
    GeoTags {
        pixel_scale: Some(vec![0.5, 0.5, 0.0]),
        tiepoint: Some(vec![0.0, 0.0, 0.0, 1.0, 2.0, 0.0]),
        key_directory: Some(vec![1, 1, 0, 1, 3072, 0, 1, 32617]),
        ascii_params: Some("WGS 84|".into()),
        ..GeoTags::default()
    }
}
