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
pub const INVALID_DISP: f32 = -999.0;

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
        let used = self.bands.min(3);
        let scale = match self.bit_depth {
            8 => 255.0,
            16 => 65535.0,
            _ => 1.0,
        };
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

fn read_geo<R: std::io::Read + std::io::Seek>(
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
            img.encoder().write_tag(Tag::GdalNodata, "-999")?;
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
