//! Raster I/O: images (PNG, TIFF) and disparity maps (float32 TIFF, PFM), plus previews.
//!
//! Everything is decoded from memory after one `fs::read`, so that a missing file is always an
//! `Error::Io` and a short or corrupt file is always an `Error::Decode`, never a panic.

use crate::error::{Error, Result};
use crate::fsutil::write_atomic;
use std::io::Cursor;
use std::path::Path;
use tiff::decoder::{Decoder, DecodingResult, Limits};
use tiff::encoder::{colortype, Compression, DeflateLevel, TiffEncoder};
use tiff::tags::Tag;
use tiff::TiffError;

/// The ground-truth invalid marker (US3D), also written as the GDAL no-data value.
pub use crate::contract::INVALID_DISP;

/// Largest decoded image the readers accept, in bytes: far above a 1024x1024 tile, large enough
/// for whole scenes, small enough that a corrupt header cannot make us allocate without bound.
const MAX_DECODE_BYTES: usize = 4 << 30;

/// A single-band f32 image, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Plane {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// `width * height` values, row after row.
    pub data: Vec<f32>,
}

impl Plane {
    /// Wraps `data`; panics if its length is not `width * height` (a programming error).
    pub fn new(width: usize, height: usize, data: Vec<f32>) -> Self {
        assert_eq!(
            data.len(),
            width * height,
            "Plane::new: data length does not match size"
        );
        Plane {
            width,
            height,
            data,
        }
    }

    /// A plane with every value set to `value`.
    pub fn filled(width: usize, height: usize, value: f32) -> Self {
        Plane {
            width,
            height,
            data: vec![value; width * height],
        }
    }

    /// The value at column `x`, row `y`; panics outside the plane.
    #[inline]
    pub fn get(&self, x: usize, y: usize) -> f32 {
        assert!(
            x < self.width && y < self.height,
            "Plane::get({x},{y}) outside the plane"
        );
        self.data[y * self.width + x]
    }

    /// The `w` x `h` window whose top-left corner is (`x0`, `y0`); panics if it does not fit.
    pub fn crop(&self, x0: usize, y0: usize, w: usize, h: usize) -> Plane {
        assert!(
            x0 + w <= self.width && y0 + h <= self.height,
            "Plane::crop outside the plane"
        );
        let mut data = Vec::with_capacity(w * h);
        for y in y0..y0 + h {
            let row = y * self.width;
            data.extend_from_slice(&self.data[row + x0..row + x0 + w]);
        }
        Plane {
            width: w,
            height: h,
            data,
        }
    }

    /// The horizontal mirror image (column x becomes width-1-x).
    pub fn flip_x(&self) -> Plane {
        let mut data = Vec::with_capacity(self.data.len());
        for row in self.data.chunks_exact(self.width.max(1)) {
            data.extend(row.iter().rev());
        }
        Plane {
            width: self.width,
            height: self.height,
            data,
        }
    }
}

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
        let n = self.width * self.height;
        if self.bands == 0 || self.data.len() != n * self.bands {
            return Err(Error::Invalid(format!(
                "{}: raster data length {} does not match {}x{}x{}",
                path_for_errors.display(),
                self.data.len(),
                self.width,
                self.height,
                self.bands
            )));
        }
        let used = self.bands.min(crate::contract::INTENSITY_BANDS);
        let scale = crate::contract::full_scale(self.bit_depth);
        let inv = 1.0 / (scale * used as f32);
        let mut out = Vec::with_capacity(n);
        let mut bad = 0usize;
        let mut first = None;
        for (i, px) in self.data.chunks_exact(self.bands).enumerate() {
            let v = px[..used].iter().sum::<f32>() * inv;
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
}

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

fn decode_err(path: &Path, msg: impl Into<String>) -> Error {
    Error::Decode {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

fn unsupported(path: &Path, msg: impl Into<String>) -> Error {
    Error::Unsupported {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

fn tiff_err(path: &Path, e: TiffError) -> Error {
    match e {
        TiffError::UnsupportedError(u) => unsupported(path, u.to_string()),
        TiffError::LimitsExceeded => unsupported(path, "image larger than the decoding limit"),
        other => decode_err(path, other.to_string()),
    }
}

/// Reads a PNG or TIFF image: 8/16-bit unsigned with 1, 3 or 4 bands, or 32-bit float with one
/// band. Striped and tiled TIFF, uncompressed, LZW or deflate (whatever `tiff` decodes).
pub fn read_raster(path: &Path) -> Result<Raster> {
    let bytes = read_bytes(path)?;
    match sniff(&bytes) {
        Some(Kind::Png) => decode_png(path, &bytes),
        Some(Kind::Tiff) => decode_tiff(path, &bytes, true),
        Some(Kind::Pfm) => Err(unsupported(
            path,
            "PFM is read as disparity, not as an image",
        )),
        None => Err(decode_err(
            path,
            "neither PNG nor TIFF (unknown file signature)",
        )),
    }
}

fn decode_png(path: &Path, bytes: &[u8]) -> Result<Raster> {
    use image::DynamicImage as D;
    let img =
        image::load_from_memory_with_format(bytes, image::ImageFormat::Png).map_err(
            |e| match e {
                image::ImageError::Unsupported(u) => unsupported(path, u.to_string()),
                other => decode_err(path, other.to_string()),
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
            return Err(unsupported(
                path,
                "2 bands (grey + alpha); expected 1, 3 or 4",
            ))
        }
        other => {
            return Err(unsupported(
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

fn tiff_decoder<'a>(path: &Path, bytes: &'a [u8]) -> Result<Decoder<Cursor<&'a [u8]>>> {
    let mut limits = Limits::default();
    limits.decoding_buffer_size = MAX_DECODE_BYTES;
    limits.intermediate_buffer_size = MAX_DECODE_BYTES;
    Ok(Decoder::new(Cursor::new(bytes))
        .map_err(|e| tiff_err(path, e))?
        .with_limits(limits))
}

fn decode_tiff(path: &Path, bytes: &[u8], want_geo: bool) -> Result<Raster> {
    let mut dec = tiff_decoder(path, bytes)?;
    let (w, h) = dec.dimensions().map_err(|e| tiff_err(path, e))?;
    let (w, h) = (w as usize, h as usize);
    let ct = dec.colortype().map_err(|e| tiff_err(path, e))?;
    use tiff::ColorType as C;
    let (bands, bits) = match ct {
        C::Gray(b) => (1usize, b),
        C::RGB(b) => (3, b),
        C::RGBA(b) => (4, b),
        C::Multiband {
            bit_depth,
            num_samples,
        } => (num_samples as usize, bit_depth),
        C::GrayA(_) => {
            return Err(unsupported(
                path,
                "2 bands (grey + alpha); expected 1, 3 or 4",
            ))
        }
        other => return Err(unsupported(path, format!("TIFF colour type {other:?}"))),
    };
    if !matches!(bands, 1 | 3 | 4) {
        return Err(unsupported(
            path,
            format!("{bands} bands; expected 1, 3 or 4"),
        ));
    }
    if !matches!(bits, 8 | 16 | 32) {
        return Err(unsupported(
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
        .ok_or_else(|| decode_err(path, "image dimensions overflow"))?;
    let mut buf = DecodingResult::U8(Vec::new());
    dec.read_image_to_buffer(&mut buf)
        .map_err(|e| tiff_err(path, e))?;
    let (bit_depth, data): (u8, Vec<f32>) = match buf {
        DecodingResult::U8(v) => (8, v.into_iter().map(f32::from).collect()),
        DecodingResult::U16(v) => (16, v.into_iter().map(f32::from).collect()),
        DecodingResult::F32(v) if bands == 1 => (32, v),
        DecodingResult::F32(_) => {
            return Err(unsupported(
                path,
                format!("float32 with {bands} bands; expected 1"),
            ))
        }
        other => {
            return Err(unsupported(
                path,
                format!(
                    "sample type {}; expected u8, u16 or single-band f32",
                    result_kind(&other)
                ),
            ))
        }
    };
    if data.len() != n {
        return Err(decode_err(
            path,
            format!(
                "decoded {} samples, expected {w}x{h}x{bands} = {n}",
                data.len()
            ),
        ));
    }
    let data = if planar == 2 && bands > 1 {
        // Separate planes: interleave so that every consumer sees one layout.
        let plane = w * h;
        let mut out = vec![0.0; n];
        for b in 0..bands {
            for i in 0..plane {
                out[i * bands + b] = data[b * plane + i];
            }
        }
        out
    } else {
        data
    };
    let geo = if want_geo {
        read_geo(path, &mut dec)?
    } else {
        None
    };
    Ok(Raster {
        width: w,
        height: h,
        bands,
        bit_depth,
        data,
        geo,
    })
}

fn result_kind(r: &DecodingResult) -> &'static str {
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

/// Reads a disparity map: single-band float TIFF (US3D, WHU-Stereo) or PFM (SceneFlow).
///
/// Values are returned as stored: -999 and non-finite values mark invalid ground truth and are
/// kept so that metrics can exclude them. PFM rows are stored bottom-to-top and flipped here;
/// SceneFlow disparities are positive and follow the same x_r = x_l - d convention.
pub fn read_disparity(path: &Path) -> Result<Plane> {
    let bytes = read_bytes(path)?;
    match sniff(&bytes) {
        Some(Kind::Tiff) => {
            let mut dec = tiff_decoder(path, &bytes)?;
            let (w, h) = dec.dimensions().map_err(|e| tiff_err(path, e))?;
            let (w, h) = (w as usize, h as usize);
            match dec.colortype().map_err(|e| tiff_err(path, e))? {
                tiff::ColorType::Gray(_) => {}
                other => {
                    return Err(unsupported(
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
                    return Err(unsupported(
                        path,
                        format!(
                            "disparity samples are {}; expected float32",
                            result_kind(&other)
                        ),
                    ))
                }
            };
            if data.len() != w * h {
                return Err(decode_err(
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
        Some(Kind::Pfm) => decode_pfm(path, &bytes),
        Some(Kind::Png) => Err(unsupported(
            path,
            "PNG disparity; expected float32 TIFF or PFM",
        )),
        None => Err(decode_err(
            path,
            "neither TIFF nor PFM (unknown file signature)",
        )),
    }
}

fn decode_pfm(path: &Path, bytes: &[u8]) -> Result<Plane> {
    // Header: "Pf"|"PF", width, height, scale as whitespace-separated tokens, then exactly one
    // whitespace byte before the binary data.
    let mut pos = 0usize;
    let mut tokens = Vec::with_capacity(4);
    while tokens.len() < 4 {
        while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        let start = pos;
        while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        if start == pos || pos - start > 64 {
            return Err(decode_err(path, "truncated or malformed PFM header"));
        }
        tokens.push(String::from_utf8_lossy(&bytes[start..pos]).into_owned());
    }
    pos += 1; // the single whitespace byte after the scale
    let channels = if tokens[0] == "PF" { 3 } else { 1 };
    let parse = |s: &str| {
        s.parse::<usize>()
            .map_err(|_| decode_err(path, "bad PFM size"))
    };
    let (w, h) = (parse(&tokens[1])?, parse(&tokens[2])?);
    let scale: f32 = tokens[3]
        .parse()
        .map_err(|_| decode_err(path, "bad PFM scale"))?;
    if scale == 0.0 || !scale.is_finite() {
        return Err(decode_err(path, "PFM scale must be a non-zero number"));
    }
    let little = scale < 0.0;
    let need = w
        .checked_mul(h)
        .and_then(|n| n.checked_mul(channels * 4))
        .ok_or_else(|| decode_err(path, "PFM size overflows"))?;
    if bytes.len() < pos || bytes.len() - pos < need {
        return Err(decode_err(
            path,
            format!(
                "truncated PFM: {} data bytes, need {need}",
                bytes.len().saturating_sub(pos)
            ),
        ));
    }
    let body = &bytes[pos..pos + need];
    let mut data = vec![0.0f32; w * h];
    for row in 0..h {
        let dst_row = h - 1 - row;
        for x in 0..w {
            let o = ((row * w + x) * channels) * 4;
            let b = [body[o], body[o + 1], body[o + 2], body[o + 3]];
            data[dst_row * w + x] = if little {
                f32::from_le_bytes(b)
            } else {
                f32::from_be_bytes(b)
            };
        }
    }
    Ok(Plane {
        width: w,
        height: h,
        data,
    })
}

fn geo_tags_into<W: std::io::Write + std::io::Seek, C: colortype::ColorType>(
    img: &mut tiff::encoder::ImageEncoder<'_, W, C, tiff::encoder::TiffKindStandard>,
    geo: &GeoTags,
) -> std::result::Result<(), TiffError> {
    let enc = img.encoder();
    if let Some(v) = &geo.pixel_scale {
        enc.write_tag(Tag::ModelPixelScaleTag, &v[..])?;
    }
    if let Some(v) = &geo.tiepoint {
        enc.write_tag(Tag::ModelTiepointTag, &v[..])?;
    }
    if let Some(v) = &geo.transformation {
        enc.write_tag(Tag::ModelTransformationTag, &v[..])?;
    }
    if let Some(v) = &geo.key_directory {
        enc.write_tag(Tag::GeoKeyDirectoryTag, &v[..])?;
    }
    if let Some(v) = &geo.double_params {
        enc.write_tag(Tag::GeoDoubleParamsTag, &v[..])?;
    }
    if let Some(s) = &geo.ascii_params {
        enc.write_tag(Tag::GeoAsciiParamsTag, s.trim_end_matches('\0'))?;
    }
    Ok(())
}

fn encode_tiff_in<C, F>(path: &Path, w: usize, h: usize, data: &[C::Inner], extra: F) -> Result<()>
where
    C: colortype::ColorType,
    [C::Inner]: tiff::encoder::TiffValue,
    F: FnOnce(
        &mut tiff::encoder::ImageEncoder<
            '_,
            &mut Cursor<Vec<u8>>,
            C,
            tiff::encoder::TiffKindStandard,
        >,
    ) -> std::result::Result<(), TiffError>,
{
    let (w32, h32) = match (u32::try_from(w), u32::try_from(h)) {
        (Ok(a), Ok(b)) if a > 0 && b > 0 => (a, b),
        _ => {
            return Err(Error::Invalid(format!(
                "{}: bad image size {w}x{h}",
                path.display()
            )))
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
    res.map_err(|e| Error::Invalid(format!("{}: TIFF encoding failed: {e}", path.display())))?;
    write_atomic(path, &cursor.into_inner())
}

/// Writes a single-channel little-endian PFM (rows bottom-to-top, as the format and SceneFlow
/// store them), atomically: the counterpart of [`read_disparity`] for PFM.
pub fn write_pfm(path: &Path, plane: &Plane) -> Result<()> {
    check_len(path, plane.data.len(), plane.width, plane.height, 1)?;
    let mut bytes = format!("Pf\n{} {}\n-1\n", plane.width, plane.height).into_bytes();
    for row in plane.data.chunks(plane.width).rev() {
        for v in row {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
    }
    write_atomic(path, &bytes)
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
                .write_tag(Tag::GdalNodata, crate::contract::NODATA_TEXT)?;
            if let Some(g) = geo {
                geo_tags_into(img, g)?;
            }
            Ok(())
        },
    )
}

fn check_len(path: &Path, len: usize, w: usize, h: usize, bands: usize) -> Result<()> {
    if len != w * h * bands || w == 0 || h == 0 {
        return Err(Error::Invalid(format!(
            "{}: {len} values do not make a {w}x{h}x{bands} image",
            path.display()
        )));
    }
    Ok(())
}

fn encode_png(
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
        .map_err(|e| Error::Invalid(format!("{}: PNG encoding failed: {e}", path.display())))?;
    write_atomic(path, &out)
}

/// Writes 8-bit RGB pixels (`width * height * 3` bytes) as a PNG, atomically.
pub fn write_png_rgb(path: &Path, width: usize, height: usize, rgb: &[u8]) -> Result<()> {
    check_len(path, rgb.len(), width, height, 3)?;
    encode_png(path, width, height, rgb, image::ExtendedColorType::Rgb8)
}

/// Writes a plane of values in [0, 1] as an 8-bit grey PNG (clamped; non-finite as black).
pub fn write_gray_png(path: &Path, plane: &Plane) -> Result<()> {
    check_len(path, plane.data.len(), plane.width, plane.height, 1)?;
    let bytes: Vec<u8> = plane.data.iter().map(|&v| unit_to_u8(v)).collect();
    encode_png(
        path,
        plane.width,
        plane.height,
        &bytes,
        image::ExtendedColorType::L8,
    )
}

fn unit_to_u8(v: f32) -> u8 {
    if v.is_finite() {
        (v.clamp(0.0, 1.0) * 255.0).round() as u8
    } else {
        0
    }
}

/// Turbo colour map (Google's polynomial approximation): perceptually ordered, readable for
/// signed disparity once `vmin..vmax` spans the range.
pub fn turbo(t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0) as f64;
    let r = 0.13572138
        + t * (4.61539260
            + t * (-42.66032258 + t * (132.13108234 + t * (-152.94239396 + t * 59.28637943))));
    let g = 0.09140261
        + t * (2.19418839
            + t * (4.84296658 + t * (-14.18503333 + t * (4.27729857 + t * 2.82956604))));
    let b = 0.10667330
        + t * (12.64194608
            + t * (-60.58204836 + t * (110.36276771 + t * (-89.90310912 + t * 27.34824973))));
    let c = |v: f64| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    [c(r), c(g), c(b)]
}

/// Colourises a plane with the turbo map over [vmin, vmax]; -999 and non-finite pixels are black.
pub fn colorize(plane: &Plane, vmin: f32, vmax: f32) -> Vec<u8> {
    let span = if vmax > vmin { vmax - vmin } else { 1.0 };
    let mut out = Vec::with_capacity(plane.data.len() * 3);
    for &v in &plane.data {
        if !v.is_finite() || v == INVALID_DISP {
            out.extend_from_slice(&[0, 0, 0]);
        } else {
            out.extend_from_slice(&turbo((v - vmin) / span));
        }
    }
    out
}

fn raster_u8(path: &Path, r: &Raster) -> Result<Vec<u8>> {
    if r.bit_depth != 8 {
        return Err(unsupported(
            path,
            format!("{}-bit raster; expected 8-bit", r.bit_depth),
        ));
    }
    if r.bands != 1 && r.bands != 3 {
        return Err(unsupported(
            path,
            format!("{} bands; expected 1 or 3", r.bands),
        ));
    }
    check_len(path, r.data.len(), r.width, r.height, r.bands)?;
    Ok(r.data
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

/// Writes an 8-bit, 1- or 3-band raster as PNG (previews), atomically.
pub fn write_raster_png(path: &Path, r: &Raster) -> Result<()> {
    let bytes = raster_u8(path, r)?;
    let ct = if r.bands == 1 {
        image::ExtendedColorType::L8
    } else {
        image::ExtendedColorType::Rgb8
    };
    encode_png(path, r.width, r.height, &bytes, ct)
}

/// Writes an 8-bit, 1- or 3-band raster as a deflate TIFF with its GeoTIFF tags, atomically.
pub fn write_raster_tiff(path: &Path, r: &Raster) -> Result<()> {
    let bytes = raster_u8(path, r)?;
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

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp() -> tempfile::TempDir {
        tempfile::tempdir().unwrap()
    }

    /// A hand-made little-endian TIFF, uncompressed, striped (one strip) or tiled, so that
    /// layouts the `tiff` encoder cannot write (tiles, 2 or 5 bands) can be tested.
    #[allow(clippy::too_many_arguments)] // mirrors the TIFF tags one to one
    fn handmade_tiff(
        w: u32,
        h: u32,
        spp: u16,
        bits: u16,
        fmt: u16,
        photometric: u16,
        tile: Option<u32>,
        sample: impl Fn(u32, u32, u16) -> Vec<u8>,
    ) -> Vec<u8> {
        let bps = (bits / 8) as usize;
        let mut chunks: Vec<Vec<u8>> = Vec::new();
        match tile {
            None => {
                let mut d = Vec::new();
                for y in 0..h {
                    for x in 0..w {
                        for s in 0..spp {
                            d.extend(sample(x, y, s));
                        }
                    }
                }
                chunks.push(d);
            }
            Some(t) => {
                for ty in 0..h.div_ceil(t) {
                    for tx in 0..w.div_ceil(t) {
                        let mut d = Vec::new();
                        for y in ty * t..(ty + 1) * t {
                            for x in tx * t..(tx + 1) * t {
                                for s in 0..spp {
                                    if x < w && y < h {
                                        d.extend(sample(x, y, s));
                                    } else {
                                        d.extend(vec![0u8; bps]); // tile padding
                                    }
                                }
                            }
                        }
                        chunks.push(d);
                    }
                }
            }
        }
        // Entries: (tag, type, values); type 3 = SHORT, 4 = LONG.
        let n_chunks = chunks.len() as u32;
        let mut entries: Vec<(u16, u16, Vec<u32>)> = vec![
            (256, 4, vec![w]),
            (257, 4, vec![h]),
            (258, 3, vec![bits as u32; spp as usize]),
            (259, 3, vec![1]),
            (262, 3, vec![photometric as u32]),
            (277, 3, vec![spp as u32]),
            (339, 3, vec![fmt as u32; spp as usize]),
        ];
        let extra = match photometric {
            2 => spp.saturating_sub(3),
            _ => spp.saturating_sub(1),
        };
        if extra > 0 {
            entries.push((338, 3, vec![0; extra as usize]));
        }
        let (off_tag, cnt_tag) = if let Some(t) = tile {
            entries.push((322, 4, vec![t]));
            entries.push((323, 4, vec![t]));
            (324, 325)
        } else {
            entries.push((278, 4, vec![h]));
            (273, 279)
        };
        entries.push((off_tag, 4, vec![0; n_chunks as usize])); // patched below
        entries.push((cnt_tag, 4, chunks.iter().map(|c| c.len() as u32).collect()));
        entries.sort_by_key(|e| e.0);
        let ifd_len = 2 + 12 * entries.len() + 4;
        let mut extra_area: Vec<u8> = Vec::new();
        let extra_start = 8 + ifd_len;
        let data_len_extra: usize = entries
            .iter()
            .map(|(_, t, v)| {
                let sz = if *t == 3 { 2 } else { 4 } * v.len();
                if sz > 4 {
                    sz
                } else {
                    0
                }
            })
            .sum();
        let data_start = extra_start + data_len_extra;
        let mut offsets = Vec::new();
        let mut pos = data_start as u32;
        for c in &chunks {
            offsets.push(pos);
            pos += c.len() as u32;
        }
        let mut out = b"II*\0".to_vec();
        out.extend(8u32.to_le_bytes());
        out.extend((entries.len() as u16).to_le_bytes());
        for (tag, ty, vals) in &entries {
            let vals = if *tag == off_tag {
                offsets.clone()
            } else {
                vals.clone()
            };
            out.extend(tag.to_le_bytes());
            out.extend(ty.to_le_bytes());
            out.extend((vals.len() as u32).to_le_bytes());
            let mut bytes = Vec::new();
            for v in &vals {
                if *ty == 3 {
                    bytes.extend((*v as u16).to_le_bytes());
                } else {
                    bytes.extend(v.to_le_bytes());
                }
            }
            if bytes.len() <= 4 {
                bytes.resize(4, 0);
                out.extend(bytes);
            } else {
                out.extend(((extra_start + extra_area.len()) as u32).to_le_bytes());
                extra_area.extend(bytes);
            }
        }
        out.extend(0u32.to_le_bytes());
        out.extend(extra_area);
        assert_eq!(out.len(), data_start);
        for c in chunks {
            out.extend(c);
        }
        out
    }

    fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    }

    use std::path::PathBuf;

    #[test]
    fn plane_helpers() {
        let p = Plane::new(3, 2, vec![0., 1., 2., 3., 4., 5.]);
        assert_eq!(p.get(2, 1), 5.0);
        assert_eq!(p.crop(1, 0, 2, 2).data, vec![1., 2., 4., 5.]);
        assert_eq!(p.flip_x().data, vec![2., 1., 0., 5., 4., 3.]);
        assert_eq!(p.flip_x().flip_x(), p);
        assert_eq!(Plane::filled(2, 2, 7.0).data, vec![7.0; 4]);
    }

    #[test]
    fn disparity_tiff_roundtrip_bit_exact_with_geo() {
        let t = tmp();
        let vals = [
            0.0,
            -0.0,
            1.25,
            -37.5,
            -999.0,
            f32::NAN,
            f32::INFINITY,
            1e-30,
        ];
        let data: Vec<f32> = (0..40 * 30)
            .map(|i| vals[i % vals.len()] + if i % 7 == 0 { i as f32 * 0.01 } else { 0.0 })
            .collect();
        let plane = Plane::new(40, 30, data);
        let geo = GeoTags {
            pixel_scale: Some(vec![0.3, 0.3, 0.0]),
            tiepoint: Some(vec![0.0, 0.0, 0.0, 435000.5, 3350000.25, 0.0]),
            transformation: None,
            key_directory: Some(vec![1, 1, 0, 2, 1024, 0, 1, 1, 3072, 0, 1, 32617]),
            double_params: Some(vec![6378137.0]),
            ascii_params: Some("WGS 84 / UTM zone 17N|".into()),
        };
        let p = t.path().join("d.tif");
        write_disparity_tiff(&p, &plane, Some(&geo)).unwrap();
        let back = read_disparity(&p).unwrap();
        assert_eq!((back.width, back.height), (40, 30));
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&back.data), bits(&plane.data));
        // The GeoTIFF tags come back as written, and the no-data tag says -999.
        let r = read_raster(&p).unwrap();
        assert_eq!(r.bit_depth, 32);
        assert_eq!(r.geo.as_ref(), Some(&geo));
        let bytes = std::fs::read(&p).unwrap();
        let mut dec = Decoder::new(Cursor::new(&bytes[..])).unwrap();
        assert_eq!(dec.get_tag_ascii_string(Tag::GdalNodata).unwrap(), "-999");
        let comp: u16 = dec.get_tag_unsigned(Tag::Compression).unwrap();
        assert_eq!(comp, 8, "deflate");
        // Without geo tags, none are written.
        write_disparity_tiff(&p, &plane, None).unwrap();
        assert_eq!(read_raster(&p).unwrap().geo, None);
    }

    #[test]
    fn raster_tiff_png_roundtrip_and_intensity() {
        let t = tmp();
        let rgb = Raster {
            width: 5,
            height: 4,
            bands: 3,
            bit_depth: 8,
            data: (0..60).map(|i| ((i * 13) % 256) as f32).collect(),
            geo: Some(GeoTags {
                pixel_scale: Some(vec![0.5, 0.5, 0.0]),
                ..Default::default()
            }),
        };
        let p = t.path().join("a.tif");
        write_raster_tiff(&p, &rgb).unwrap();
        assert_eq!(read_raster(&p).unwrap(), rgb);
        let q = t.path().join("a.png");
        write_raster_png(&q, &rgb).unwrap();
        assert_eq!(
            read_raster(&q).unwrap(),
            Raster {
                geo: None,
                ..rgb.clone()
            }
        );
        let i = rgb.intensity(&p).unwrap();
        let px0 = (0.0 + 13.0 + 26.0) / 3.0 / 255.0;
        assert!((i.data[0] - px0).abs() < 1e-7);
        assert!(i.data.iter().all(|v| (0.0..=1.0).contains(v)));
        let grey = Raster {
            bands: 1,
            data: rgb.data[..20].to_vec(),
            geo: None,
            ..rgb.clone()
        };
        write_raster_tiff(&p, &grey).unwrap();
        assert_eq!(read_raster(&p).unwrap(), grey);
        write_raster_png(&q, &grey).unwrap();
        assert_eq!(read_raster(&q).unwrap(), grey);
        // Only 8-bit 1/3-band rasters are written.
        let rgba = Raster {
            bands: 4,
            data: vec![0.0; 80],
            ..rgb.clone()
        };
        assert!(matches!(
            write_raster_png(&q, &rgba),
            Err(Error::Unsupported { .. })
        ));
        // Gray preview PNG, clamped.
        let g = Plane::new(3, 1, vec![-1.0, 0.5, f32::NAN]);
        write_gray_png(&q, &g).unwrap();
        assert_eq!(read_raster(&q).unwrap().data, vec![0.0, 128.0, 0.0]);
    }

    #[test]
    fn sixteen_bit_lzw_rgba_and_float() {
        let t = tmp();
        // 16-bit grey, LZW.
        let mut c = Cursor::new(Vec::new());
        let data16: Vec<u16> = (0..12).map(|i| i * 5000).collect();
        TiffEncoder::new(&mut c)
            .unwrap()
            .with_compression(Compression::Lzw)
            .write_image::<colortype::Gray16>(4, 3, &data16)
            .unwrap();
        let p = write(t.path(), "g16.tif", &c.into_inner());
        let r = read_raster(&p).unwrap();
        assert_eq!((r.bands, r.bit_depth), (1, 16));
        let i = r.intensity(&p).unwrap();
        assert!((i.data[11] - 55000.0 / 65535.0).abs() < 1e-6);
        // RGBA: intensity ignores the 4th band.
        let mut c = Cursor::new(Vec::new());
        let rgba: Vec<u8> = [30u8, 60, 90, 255].repeat(4);
        TiffEncoder::new(&mut c)
            .unwrap()
            .write_image::<colortype::RGBA8>(2, 2, &rgba)
            .unwrap();
        let p = write(t.path(), "rgba.tif", &c.into_inner());
        let r = read_raster(&p).unwrap();
        assert_eq!(r.bands, 4);
        assert!((r.intensity(&p).unwrap().data[0] - 60.0 / 255.0).abs() < 1e-7);
        // 16-bit RGB PNG.
        let img = image::ImageBuffer::<image::Rgb<u16>, _>::from_raw(
            2,
            1,
            vec![0u16, 65535, 65535, 100, 200, 300],
        )
        .unwrap();
        let p = t.path().join("c16.png");
        image::DynamicImage::ImageRgb16(img).save(&p).unwrap();
        let r = read_raster(&p).unwrap();
        assert_eq!((r.bands, r.bit_depth), (3, 16));
        assert!((r.intensity(&p).unwrap().data[0] - 2.0 / 3.0).abs() < 1e-6);
        // Float single band is passed through; NaN is reported with count and location.
        let mut f = Plane::new(3, 2, vec![0.1, 0.2, 0.3, 0.4, 0.5, 0.6]);
        let p = t.path().join("f.tif");
        write_disparity_tiff(&p, &f, None).unwrap();
        let r = read_raster(&p).unwrap();
        assert_eq!(r.intensity(&p).unwrap(), f);
        f.data[4] = f32::NAN;
        f.data[5] = f32::NEG_INFINITY;
        write_disparity_tiff(&p, &f, None).unwrap();
        match read_raster(&p).unwrap().intensity(&p) {
            Err(Error::NonFinite {
                count: 2,
                x: 1,
                y: 1,
                ..
            }) => {}
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn tiled_and_unsupported_layouts() {
        let t = tmp();
        // 20x19 grey in 16x16 tiles: partial tiles at the right and bottom edges.
        let v = |x: u32, y: u32| ((x * 7 + y * 3) % 256) as u8;
        let tiled = handmade_tiff(20, 19, 1, 8, 1, 1, Some(16), |x, y, _| vec![v(x, y)]);
        let p = write(t.path(), "tiled.tif", &tiled);
        let r = read_raster(&p).unwrap();
        assert_eq!((r.width, r.height, r.bands, r.bit_depth), (20, 19, 1, 8));
        for y in 0..19 {
            for x in 0..20 {
                assert_eq!(r.data[(y * 20 + x) as usize], v(x, y) as f32);
            }
        }
        // Tiled RGB 16-bit.
        let tiled = handmade_tiff(17, 5, 3, 16, 1, 2, Some(16), |x, y, s| {
            ((x * 1000 + y * 10 + s as u32) as u16)
                .to_le_bytes()
                .to_vec()
        });
        let p = write(t.path(), "tiled16.tif", &tiled);
        let r = read_raster(&p).unwrap();
        assert_eq!((r.bands, r.bit_depth), (3, 16));
        assert_eq!(r.data[(4 * 17 + 16) * 3 + 2], (16000 + 40 + 2) as f32);
        let cases: Vec<(&str, Vec<u8>)> = vec![
            (
                "two.tif",
                handmade_tiff(4, 4, 2, 8, 1, 1, None, |_, _, _| vec![1]),
            ),
            (
                "five.tif",
                handmade_tiff(4, 4, 5, 8, 1, 1, None, |_, _, _| vec![1]),
            ),
            (
                "u32.tif",
                handmade_tiff(4, 4, 1, 32, 1, 1, None, |_, _, _| vec![1, 0, 0, 0]),
            ),
            (
                "f32rgb.tif",
                handmade_tiff(4, 4, 3, 32, 3, 2, None, |_, _, _| {
                    1.0f32.to_le_bytes().to_vec()
                }),
            ),
            (
                "i16.tif",
                handmade_tiff(4, 4, 1, 16, 2, 1, None, |_, _, _| vec![1, 0]),
            ),
        ];
        for (name, bytes) in cases {
            let p = write(t.path(), name, &bytes);
            match read_raster(&p) {
                Err(Error::Unsupported { .. }) => {}
                other => panic!("{name}: {other:?}"),
            }
        }
        // 2-band PNG (grey + alpha).
        let p = t.path().join("la.png");
        image::DynamicImage::ImageLumaA8(image::ImageBuffer::from_raw(1, 1, vec![1u8, 2]).unwrap())
            .save(&p)
            .unwrap();
        assert!(matches!(read_raster(&p), Err(Error::Unsupported { .. })));
        // A 3-band image is no disparity map.
        let p = write(
            t.path(),
            "rgb.tif",
            &handmade_tiff(2, 2, 3, 8, 1, 2, None, |_, _, _| vec![0]),
        );
        assert!(matches!(read_disparity(&p), Err(Error::Unsupported { .. })));
    }

    #[test]
    fn missing_truncated_and_corrupt_files_are_errors_not_panics() {
        let t = tmp();
        assert!(matches!(
            read_raster(&t.path().join("nope.tif")),
            Err(Error::Io { .. })
        ));
        assert!(matches!(
            read_disparity(&t.path().join("nope.tif")),
            Err(Error::Io { .. })
        ));
        let junk = write(t.path(), "junk.tif", b"hello world");
        assert!(matches!(read_raster(&junk), Err(Error::Decode { .. })));
        let mut sources: Vec<(String, Vec<u8>, bool)> = Vec::new();
        // Deflate RGB, deflate float, LZW grey, tiled, PNG, PFM.
        let rgb = Raster {
            width: 64,
            height: 48,
            bands: 3,
            bit_depth: 8,
            data: (0..64 * 48 * 3).map(|i| ((i * 31) % 251) as f32).collect(),
            geo: None,
        };
        let p = t.path().join("rgb.tif");
        write_raster_tiff(&p, &rgb).unwrap();
        sources.push(("rgb.tif".into(), std::fs::read(&p).unwrap(), false));
        let d = Plane::new(
            64,
            48,
            (0..64 * 48).map(|i| (i as f32).sin() * 20.0).collect(),
        );
        write_disparity_tiff(&p, &d, None).unwrap();
        sources.push(("disp.tif".into(), std::fs::read(&p).unwrap(), true));
        let mut c = Cursor::new(Vec::new());
        let g: Vec<u8> = (0..64 * 48).map(|i| (i % 256) as u8).collect();
        TiffEncoder::new(&mut c)
            .unwrap()
            .with_compression(Compression::Lzw)
            .write_image::<colortype::Gray8>(64, 48, &g)
            .unwrap();
        sources.push(("lzw.tif".into(), c.into_inner(), false));
        sources.push((
            "tiled.tif".into(),
            handmade_tiff(48, 48, 1, 8, 1, 1, Some(16), |x, y, _| vec![(x ^ y) as u8]),
            false,
        ));
        let q = t.path().join("rgb.png");
        write_raster_png(&q, &rgb).unwrap();
        sources.push(("rgb.png".into(), std::fs::read(&q).unwrap(), false));
        let mut pfm = b"Pf\n8 6\n-1.0\n".to_vec();
        for i in 0..48 {
            pfm.extend((i as f32).to_le_bytes());
        }
        sources.push(("d.pfm".into(), pfm, true));
        for (name, bytes, is_disp) in sources {
            let n = bytes.len();
            let full = write(t.path(), &format!("full_{name}"), &bytes);
            let mut cuts: Vec<usize> = (0..40).map(|k| k * n / 40).collect();
            cuts.extend([1, 4, 7, 8, 9, 16, n - 1, n - 2, n - 100]);
            let mut complete = 0;
            for cut in cuts {
                let path = write(t.path(), &format!("cut_{cut}_{name}"), &bytes[..cut]);
                let read = |path: &Path| {
                    if is_disp {
                        read_disparity(path).map(|d| d.data)
                    } else {
                        read_raster(path).map(|r| r.data)
                    }
                };
                let res = std::panic::catch_unwind(|| read(&path));
                match res {
                    Ok(Err(Error::Decode { .. })) => {}
                    // Only tile padding or the PNG end chunk was cut: the pixels are complete.
                    Ok(Ok(v)) if v == read(&full).unwrap() => complete += 1,
                    Ok(Ok(_)) => panic!("{name} cut at {cut}/{n}: wrong pixels, no error"),
                    Ok(Err(e)) => panic!("{name} cut at {cut}/{n}: {e:?}"),
                    Err(_) => panic!("{name} cut at {cut}/{n}: decoder panicked"),
                }
            }
            assert!(
                complete <= 2,
                "{name}: {complete} truncations went unnoticed"
            );
        }
    }

    #[test]
    fn pfm_orientation_and_endianness() {
        let t = tmp();
        // 3x2, rows stored bottom-to-top: stored row 0 is image row 1.
        let stored = [4.0f32, 5.0, 6.0, 1.0, 2.0, 3.0];
        let mut le = b"Pf\n3 2\n-1.0\n".to_vec();
        let mut be = b"Pf 3 2 1.0\n".to_vec();
        for v in stored {
            le.extend(v.to_le_bytes());
            be.extend(v.to_be_bytes());
        }
        for (name, bytes) in [("le.pfm", le), ("be.pfm", be)] {
            let p = write(t.path(), name, &bytes);
            let d = read_disparity(&p).unwrap();
            assert_eq!(
                d,
                Plane::new(3, 2, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]),
                "{name}"
            );
        }
        // Colour PFM: the first channel is the disparity.
        let mut pf = b"PF\n1 1\n-1\n".to_vec();
        for v in [7.0f32, 8.0, 9.0] {
            pf.extend(v.to_le_bytes());
        }
        assert_eq!(
            read_disparity(&write(t.path(), "c.pfm", &pf)).unwrap().data,
            vec![7.0]
        );
        assert!(matches!(
            read_raster(&write(t.path(), "x.pfm", &pf)),
            Err(Error::Unsupported { .. })
        ));
        // our writer round-trips, -999 and all
        let plane = Plane::new(3, 2, vec![1.5, -2.0, 3.0, -999.0, 5.0, 6.25]);
        let p = t.path().join("w.pfm");
        write_pfm(&p, &plane).unwrap();
        assert_eq!(read_disparity(&p).unwrap(), plane);
    }

    #[test]
    fn colour_map_and_png() {
        let p = Plane::new(4, 1, vec![-10.0, 10.0, -999.0, f32::NAN]);
        let c = colorize(&p, -10.0, 10.0);
        assert_eq!(c.len(), 12);
        assert_eq!(&c[6..12], &[0, 0, 0, 0, 0, 0]);
        assert_eq!(&c[0..3], &turbo(0.0));
        assert_eq!(&c[3..6], &turbo(1.0));
        // Turbo runs dark blue -> red; the middle is bright.
        let (lo, mid, hi) = (turbo(0.1), turbo(0.5), turbo(1.0));
        assert!(lo[2] > lo[0] && hi[0] > hi[2], "{lo:?} {hi:?}");
        let lum = |c: [u8; 3]| c.iter().map(|&v| v as u32).sum::<u32>();
        assert!(lum(mid) > lum(lo) && lum(mid) > lum(hi));
        let t = tmp();
        let q = t.path().join("c.png");
        write_png_rgb(&q, 4, 1, &c).unwrap();
        assert_eq!(
            read_raster(&q).unwrap().data,
            c.iter().map(|&v| v as f32).collect::<Vec<_>>()
        );
        assert!(write_png_rgb(&q, 5, 1, &c).is_err());
        // Output into a missing folder is an I/O error naming it.
        assert!(matches!(
            write_png_rgb(&t.path().join("no/c.png"), 4, 1, &c),
            Err(Error::Io { .. })
        ));
    }
}
