//! Whole-image TIFF writers through the `tiff` crate's encoder: deflate-compressed, with the
//! GeoTIFF tags of the input, written atomically.

use super::geo::{GeoTags, GeoValue, NODATA_TAG};
use crate::error::{Error, Result};
use crate::fsutil::write_atomic;
use crate::plane::Plane;
use crate::raster::{check_len, Raster};
use std::io::Cursor;
use std::path::Path;
use tiff::encoder::{colortype, Compression, DeflateLevel, TiffEncoder, TiffKindStandard};
use tiff::TiffError;

/// The image encoder the writers' tag callbacks receive.
type ImageEncoder<'a, 'b, C> =
    tiff::encoder::ImageEncoder<'a, &'b mut Cursor<Vec<u8>>, C, TiffKindStandard>;

fn geo_tags_into<C: colortype::ColorType>(
    img: &mut ImageEncoder<'_, '_, C>,
    geo: &GeoTags,
) -> std::result::Result<(), TiffError> {
    let enc = img.encoder();
    for (tag, value) in geo.entries() {
        match value {
            GeoValue::Doubles(v) => enc.write_tag(tag, v)?,
            GeoValue::Shorts(v) => enc.write_tag(tag, v)?,
            GeoValue::Ascii(s) => enc.write_tag(tag, s)?,
        }
    }
    Ok(())
}

fn encode_tiff_in<C, F>(path: &Path, w: usize, h: usize, data: &[C::Inner], extra: F) -> Result<()>
where
    C: colortype::ColorType,
    [C::Inner]: tiff::encoder::TiffValue,
    F: FnOnce(&mut ImageEncoder<'_, '_, C>) -> std::result::Result<(), TiffError>,
{
    let (w32, h32) = match (u32::try_from(w), u32::try_from(h)) {
        (Ok(a), Ok(b)) if a > 0 && b > 0 => (a, b),
        _ => {
            return Err(Error::Raster {
                path: path.to_path_buf(),
                reason: format!("bad image size {w}x{h}"),
            })
        }
    };
    let mut cursor = Cursor::new(Vec::new());
    let res = (|| {
        let mut enc = TiffEncoder::new(&mut cursor)?
            .with_compression(Compression::Deflate(DeflateLevel::Fast));
        let mut img = enc.new_image::<C>(w32, h32)?;
        extra(&mut img)?;
        img.write_data(data)
    })();
    res.map_err(|source| Error::TiffEncode {
        path: path.to_path_buf(),
        source,
    })?;
    write_atomic(path, &cursor.into_inner())
}

/// Writes a float32 single-band, deflate-compressed TIFF with GDAL_NODATA = -999 and, when
/// given, the GeoTIFF tags of the input, atomically.
pub fn write_disparity_tiff(path: &Path, plane: &Plane, geo: Option<&GeoTags>) -> Result<()> {
    check_len(path, plane.data.len(), plane.width, plane.height, 1)?;
    encode_tiff_in::<colortype::Gray32Float, _>(
        path,
        plane.width,
        plane.height,
        &plane.data,
        |img| {
            img.encoder()
                .write_tag(NODATA_TAG, crate::contract::NODATA_TEXT)?;
            if let Some(g) = geo {
                geo_tags_into(img, g)?;
            }
            Ok(())
        },
    )
}

/// Writes an 8-bit, 1- or 3-band raster as a deflate TIFF with its GeoTIFF tags, atomically.
pub fn write_raster_tiff(path: &Path, r: &Raster) -> Result<()> {
    let bytes = r.to_u8(path)?;
    let g = &r.geo;
    if r.bands == 1 {
        encode_tiff_in::<colortype::Gray8, _>(path, r.width, r.height, &bytes, |img| match g {
            Some(g) => geo_tags_into(img, g),
            None => Ok(()),
        })
    } else {
        encode_tiff_in::<colortype::RGB8, _>(path, r.width, r.height, &bytes, |img| match g {
            Some(g) => geo_tags_into(img, g),
            None => Ok(()),
        })
    }
}
