//! Streaming raster I/O: a row-band reader for TIFF inputs and a strip-by-strip TIFF writer, so
//! that peak memory depends on the band height and the scene width, never on the scene height.
//!
//! `cbem::data::raster` decodes whole images, which is right for training tiles but not for
//! satellite scenes tens of thousands of pixels on a side; these are the runner's own streaming
//! counterparts with the same conventions (intensity normalisation, GeoTIFF tags, -999 no-data).

use crate::error::{Error, Result};
use cbem::data::raster::{GeoTags, Plane};
use std::fs::File;
use std::io::{BufReader, BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use tiff::decoder::{ChunkType, Decoder, DecodingResult, Limits};
use tiff::tags::Tag;

fn decode_err(path: &Path, msg: impl Into<String>) -> Error {
    cbem::Error::Decode {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
    .into()
}

fn unsupported(path: &Path, msg: impl Into<String>) -> Error {
    cbem::Error::Unsupported {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
    .into()
}

fn tiff_err(path: &Path, e: tiff::TiffError) -> Error {
    match e {
        tiff::TiffError::UnsupportedError(u) => unsupported(path, u.to_string()),
        tiff::TiffError::LimitsExceeded => unsupported(path, "a TIFF chunk exceeds the decoding limit"),
        other => decode_err(path, other.to_string()),
    }
}

fn io_err(path: &Path, source: std::io::Error) -> Error {
    Error::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Scene-wide facts from one streaming pass over a view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanStats {
    /// Mean intensity over the finite pixels.
    pub mean: f64,
    /// Standard deviation of the intensity over the finite pixels.
    pub std: f64,
}

/// A view that yields intensity rows on demand.
///
/// TIFF is decoded chunk by chunk (strips or tiles, any compression the `tiff` crate reads) and only
/// the rows of the current band plus one chunk row are held. PNG has no random access worth the
/// name (rows are filtered against each other and deflated as one stream), so a PNG is decoded
/// whole at open: large scenes belong in TIFF, and the CLI documents that.
pub struct Source {
    path: PathBuf,
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Samples per pixel of the file (1, 3 or 4).
    pub bands: usize,
    /// 8, 16 or 32 (float).
    pub bit_depth: u8,
    /// GeoTIFF tags of the file, if any.
    pub geo: Option<GeoTags>,
    kind: Kind,
}

enum Kind {
    Memory(Plane),
    Tiff(Box<TiffRows>),
}

struct TiffRows {
    dec: Decoder<BufReader<File>>,
    chunk_w: usize,
    chunk_h: usize,
    across: usize,
    planar: bool,
    chunks_per_plane: usize,
    /// Intensity rows [buf_y0, buf_y1), always ending on a chunk-row boundary or the last row.
    buf: Vec<f32>,
    buf_y0: usize,
    buf_y1: usize,
}

impl Source {
    /// Opens a PNG or TIFF view and checks everything that can be checked without decoding pixels:
    /// the layout, the band count and bit depth, and that every chunk lies inside the file (a
    /// truncated TIFF fails here, before any output exists).
    pub fn open(path: &Path) -> Result<Source> {
        let mut file = File::open(path).map_err(|e| io_err(path, e))?;
        let mut magic = [0u8; 4];
        let n = std::io::Read::read(&mut file, &mut magic).map_err(|e| io_err(path, e))?;
        let magic = &magic[..n];
        if magic.starts_with(b"\x89PNG") {
            drop(file);
            let raster = cbem::data::raster::read_raster(path)?;
            let plane = raster.intensity(path)?;
            return Ok(Source {
                path: path.to_path_buf(),
                width: raster.width,
                height: raster.height,
                bands: raster.bands,
                bit_depth: raster.bit_depth,
                geo: raster.geo,
                kind: Kind::Memory(plane),
            });
        }
        if !(magic.starts_with(b"II") || magic.starts_with(b"MM")) {
            return Err(decode_err(
                path,
                "neither PNG nor TIFF (unknown file signature)",
            ));
        }
        file.seek(SeekFrom::Start(0)).map_err(|e| io_err(path, e))?;
        let file_len = file.metadata().map_err(|e| io_err(path, e))?.len();
        let mut dec = Decoder::new(BufReader::new(file))
            .map_err(|e| tiff_err(path, e))?
            .with_limits(Limits::default());
        let (w, h) = dec.dimensions().map_err(|e| tiff_err(path, e))?;
        let (width, height) = (w as usize, h as usize);
        use tiff::ColorType as C;
        let (bands, bits) = match dec.colortype().map_err(|e| tiff_err(path, e))? {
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
        let format = dec
            .find_tag_unsigned_vec::<u16>(Tag::SampleFormat)
            .map_err(|e| tiff_err(path, e))?
            .and_then(|v| v.first().copied())
            .unwrap_or(1);
        let bit_depth = match (bits, format) {
            (8, 1) => 8,
            (16, 1) => 16,
            (32, 3) if bands == 1 => 32,
            (32, 3) => {
                return Err(unsupported(
                    path,
                    format!("float32 with {bands} bands; expected 1"),
                ))
            }
            _ => {
                let kind = match format {
                    2 => "signed integer",
                    3 => "float",
                    _ => "unsigned integer",
                };
                return Err(unsupported(
                    path,
                    format!("{bits}-bit {kind} samples; expected unsigned 8/16-bit or float32"),
                ));
            }
        };
        let planar = dec
            .find_tag_unsigned::<u16>(Tag::PlanarConfiguration)
            .map_err(|e| tiff_err(path, e))?
            .unwrap_or(1)
            == 2
            && bands > 1;
        let (offsets_tag, counts_tag) = match dec.get_chunk_type() {
            ChunkType::Strip => (Tag::StripOffsets, Tag::StripByteCounts),
            ChunkType::Tile => (Tag::TileOffsets, Tag::TileByteCounts),
        };
        let offsets = dec
            .find_tag_unsigned_vec::<u64>(offsets_tag)
            .map_err(|e| tiff_err(path, e))?
            .unwrap_or_default();
        let counts = dec
            .find_tag_unsigned_vec::<u64>(counts_tag)
            .map_err(|e| tiff_err(path, e))?
            .unwrap_or_default();
        let (cw, ch) = dec.chunk_dimensions();
        let (chunk_w, chunk_h) = (cw as usize, ch as usize);
        if chunk_w == 0 || chunk_h == 0 {
            return Err(decode_err(path, "zero chunk size"));
        }
        let across = width.div_ceil(chunk_w);
        let chunks_per_plane = across * height.div_ceil(chunk_h);
        let want = chunks_per_plane * if planar { bands } else { 1 };
        if offsets.len() != want || counts.len() != want {
            return Err(decode_err(
                path,
                format!(
                    "{} chunk offsets and {} byte counts, the layout needs {want}",
                    offsets.len(),
                    counts.len()
                ),
            ));
        }
        for (i, (o, c)) in offsets.iter().zip(&counts).enumerate() {
            if o.saturating_add(*c) > file_len {
                return Err(decode_err(
                    path,
                    format!(
                        "truncated file: chunk {i} ends at byte {} but the file has {file_len}",
                        o.saturating_add(*c)
                    ),
                ));
            }
        }
        let geo = read_geo(path, &mut dec)?;
        Ok(Source {
            path: path.to_path_buf(),
            width,
            height,
            bands,
            bit_depth,
            geo,
            kind: Kind::Tiff(Box::new(TiffRows {
                dec,
                chunk_w,
                chunk_h,
                across,
                planar,
                chunks_per_plane,
                buf: Vec::new(),
                buf_y0: 0,
                buf_y1: 0,
            })),
        })
    }

    /// The file this view was opened from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Intensity rows [y0, y1) as a plane `width` wide (same normalisation as
    /// `Raster::intensity`). Requests are expected in increasing order, as the tiler makes them;
    /// going back restarts decoding from the top, which is correct but slow.
    pub fn rows(&mut self, y0: usize, y1: usize) -> Result<Plane> {
        let (w, h) = (self.width, self.height);
        let y1 = y1.min(h);
        if y0 >= y1 {
            return Err(Error::Usage(format!("empty row range {y0}..{y1}")));
        }
        match &mut self.kind {
            Kind::Memory(p) => Ok(Plane {
                width: w,
                height: y1 - y0,
                data: p.data[y0 * w..y1 * w].to_vec(),
            }),
            Kind::Tiff(t) => {
                let (bands, bits) = (self.bands, self.bit_depth);
                t.ensure(&self.path, w, h, bands, bits, y0, y1)?;
                let off = (y0 - t.buf_y0) * w;
                Ok(Plane {
                    width: w,
                    height: y1 - y0,
                    data: t.buf[off..off + (y1 - y0) * w].to_vec(),
                })
            }
        }
    }

    /// One streaming pass over the whole view: fails with `NonFinite` (count and first location)
    /// if any pixel is NaN or infinite, otherwise returns the scene's intensity statistics.
    ///
    /// Non-finite pixels are rejected rather than masked: the network mixes every pixel of its
    /// receptive field, so one NaN would poison a whole neighbourhood, and any fill value would be
    /// a guess the user did not make. The pass also decodes every chunk, so a corrupt body fails
    /// here, before any output file is created.
    pub fn scan(&mut self, band_rows: usize) -> Result<ScanStats> {
        let (mut sum, mut sq, mut n) = (0.0f64, 0.0f64, 0u64);
        let (mut bad, mut first) = (0usize, None);
        let step = band_rows.max(1);
        let mut y = 0;
        while y < self.height {
            let y1 = (y + step).min(self.height);
            let band = self.rows(y, y1)?;
            for (i, &v) in band.data.iter().enumerate() {
                if v.is_finite() {
                    let v = f64::from(v);
                    sum += v;
                    sq += v * v;
                    n += 1;
                } else {
                    bad += 1;
                    first.get_or_insert((i % self.width, y + i / self.width));
                }
            }
            y = y1;
        }
        if let Some((x, y)) = first {
            return Err(cbem::Error::NonFinite {
                path: self.path.clone(),
                count: bad,
                x,
                y,
            }
            .into());
        }
        let mean = if n > 0 { sum / n as f64 } else { 0.0 };
        let var = if n > 0 {
            (sq / n as f64 - mean * mean).max(0.0)
        } else {
            0.0
        };
        Ok(ScanStats {
            mean,
            std: var.sqrt(),
        })
    }
}

impl TiffRows {
    #[allow(clippy::too_many_arguments)] // the view's fixed facts, passed to avoid a self-borrow
    fn ensure(
        &mut self,
        path: &Path,
        w: usize,
        h: usize,
        bands: usize,
        bits: u8,
        y0: usize,
        y1: usize,
    ) -> Result<()> {
        if y0 < self.buf_y0 {
            self.buf.clear();
            self.buf_y0 = 0;
            self.buf_y1 = 0;
        }
        if y0 > self.buf_y0 {
            let drop_rows = (y0 - self.buf_y0).min(self.buf_y1 - self.buf_y0);
            self.buf.drain(..drop_rows * w);
            self.buf_y0 += drop_rows;
            if self.buf_y0 == self.buf_y1 {
                // Skip whole chunk rows that are not needed at all.
                let start = (y0 / self.chunk_h) * self.chunk_h;
                self.buf_y0 = start;
                self.buf_y1 = start;
            }
        }
        while self.buf_y1 < y1 {
            let row = self.buf_y1 / self.chunk_h;
            let rows = self.decode_chunk_row(path, w, h, bands, bits, row)?;
            self.buf.extend_from_slice(&rows);
            self.buf_y1 = ((row + 1) * self.chunk_h).min(h);
        }
        if y0 > self.buf_y0 {
            self.buf.drain(..(y0 - self.buf_y0) * w);
            self.buf_y0 = y0;
        }
        Ok(())
    }

    /// Decodes chunk row `row` (one strip, or one row of tiles) into intensity.
    fn decode_chunk_row(
        &mut self,
        path: &Path,
        w: usize,
        h: usize,
        bands: usize,
        bits: u8,
        row: usize,
    ) -> Result<Vec<f32>> {
        let y0 = row * self.chunk_h;
        let nrows = self.chunk_h.min(h - y0);
        let used = bands.min(3);
        let scale = match bits {
            8 => 255.0,
            16 => 65535.0,
            _ => 1.0,
        };
        let mut out = vec![0.0f32; nrows * w];
        for c in 0..self.across {
            let planes = if self.planar { used } else { 1 };
            for p in 0..planes {
                let idx = p * self.chunks_per_plane + row * self.across + c;
                let idx32 = u32::try_from(idx).map_err(|_| decode_err(path, "too many chunks"))?;
                let (dw, dh) = self
                    .dec
                    .image_chunk_data_dims(idx32)
                    .map_err(|e| tiff_err(path, e))?;
                let data = self
                    .dec
                    .read_chunk(idx32)
                    .map_err(|e| tiff_err(path, e))?;
                let spp = if self.planar { 1 } else { bands };
                let take = if self.planar { 1 } else { used };
                let x0 = c * self.chunk_w;
                let samples = |i: usize| -> Option<f32> {
                    match &data {
                        DecodingResult::U8(v) => v.get(i).map(|&s| f32::from(s)),
                        DecodingResult::U16(v) => v.get(i).map(|&s| f32::from(s)),
                        DecodingResult::F32(v) => v.get(i).copied(),
                        _ => None,
                    }
                };
                // The decoder strips tile padding: rows are `dw` pixels apart.
                for yy in 0..dh.min(nrows) {
                    for xx in 0..dw.min(w - x0) {
                        let base = (yy * dw + xx) * spp;
                        let mut s = 0.0f32;
                        for b in 0..take {
                            s += samples(base + b).ok_or_else(|| {
                                decode_err(path, format!("chunk {idx} decoded short or with an unexpected sample type"))
                            })?;
                        }
                        out[yy * w + x0 + xx] += s;
                    }
                }
            }
        }
        let inv = 1.0 / (scale * used as f32);
        for v in &mut out {
            *v *= inv;
        }
        Ok(out)
    }
}

/// The decoder's data dimensions of a chunk without its panicking accessor.
trait ChunkDims {
    fn image_chunk_data_dims(&mut self, idx: u32) -> tiff::TiffResult<(usize, usize)>;
}

impl ChunkDims for Decoder<BufReader<File>> {
    fn image_chunk_data_dims(&mut self, idx: u32) -> tiff::TiffResult<(usize, usize)> {
        let (cw, ch) = self.chunk_dimensions();
        let (w, h) = self.dimensions()?;
        let (cw, ch, w, h) = (cw as usize, ch as usize, w as usize, h as usize);
        let across = w.div_ceil(cw);
        let per_plane = across * h.div_ceil(ch);
        let i = idx as usize % per_plane.max(1);
        let (cx, cy) = (i % across, i / across);
        Ok((cw.min(w - cx * cw), ch.min(h - cy * ch)))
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

/// Sample type of a [`StripWriter`] output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SampleType {
    /// IEEE float32 (disparity, score).
    F32,
    /// Unsigned 8-bit (masks).
    U8,
}

impl SampleType {
    fn bytes(self) -> usize {
        match self {
            SampleType::F32 => 4,
            SampleType::U8 => 1,
        }
    }
}

/// Raw strip bytes above which the strip is kept around 256 KiB: small enough that a strip of a
/// 40 000-pixel-wide scene is a few rows, big enough that deflate has context.
const STRIP_BYTES: usize = 256 * 1024;

/// A single-band TIFF written strip by strip to a temporary sibling and renamed into place by
/// [`StripWriter::finish`]; dropped unfinished (an error anywhere), it deletes the temporary file,
/// so a failed run never leaves a partial output under the final name.
///
/// Rows are pushed in order in any grouping; full strips are deflated and written at once, so
/// memory is one strip. The IFD goes at the end (its offset is patched into the header), which is
/// what makes writing in one forward pass possible. Files whose raw size could pass 4 GiB are
/// written as BigTIFF, which GDAL and QGIS read like classic TIFF.
pub struct StripWriter {
    path: PathBuf,
    tmp: PathBuf,
    out: Option<BufWriter<File>>,
    width: usize,
    height: usize,
    sample: SampleType,
    big: bool,
    rows_per_strip: usize,
    pending: Vec<u8>,
    rows_done: usize,
    pos: u64,
    offsets: Vec<u64>,
    counts: Vec<u64>,
    nodata: Option<String>,
    geo: Option<GeoTags>,
}

impl StripWriter {
    /// Creates the temporary file next to `path`. `nodata` becomes the GDAL_NODATA tag; `geo` the
    /// GeoTIFF tags (the left view's, so the output overlays it in QGIS and GDAL).
    pub fn create(
        path: &Path,
        width: usize,
        height: usize,
        sample: SampleType,
        nodata: Option<&str>,
        geo: Option<&GeoTags>,
    ) -> Result<StripWriter> {
        if width == 0 || height == 0 || u32::try_from(width.max(height)).is_err() {
            return Err(Error::Usage(format!(
                "{}: bad output size {width}x{height}",
                path.display()
            )));
        }
        let tmp = cbem::fsutil::temp_path(path);
        let file = File::create(&tmp).map_err(|e| io_err(path, e))?;
        let raw = (width * height * sample.bytes()) as u64;
        let big = raw > (3u64 << 30);
        let row_bytes = width * sample.bytes();
        let rows_per_strip = (STRIP_BYTES / row_bytes).clamp(1, height);
        let mut w = StripWriter {
            path: path.to_path_buf(),
            tmp,
            out: Some(BufWriter::new(file)),
            width,
            height,
            sample,
            big,
            rows_per_strip,
            pending: Vec::with_capacity(rows_per_strip * row_bytes),
            rows_done: 0,
            pos: 0,
            offsets: Vec::new(),
            counts: Vec::new(),
            nodata: nodata.map(str::to_string),
            geo: geo.cloned(),
        };
        let header: Vec<u8> = if big {
            let mut h = b"II\x2b\x00\x08\x00\x00\x00".to_vec();
            h.extend_from_slice(&0u64.to_le_bytes());
            h
        } else {
            b"II\x2a\x00\x00\x00\x00\x00".to_vec()
        };
        w.write(&header)?;
        Ok(w)
    }

    /// The final path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write(&mut self, bytes: &[u8]) -> Result<()> {
        let out = self.out.as_mut().expect("writer used after finish");
        out.write_all(bytes).map_err(|e| io_err(&self.path, e))?;
        self.pos += bytes.len() as u64;
        Ok(())
    }

    /// Appends whole rows of f32 samples (`rows.len()` a multiple of the width).
    pub fn push_f32(&mut self, rows: &[f32]) -> Result<()> {
        debug_assert_eq!(self.sample, SampleType::F32);
        let mut bytes = Vec::with_capacity(rows.len() * 4);
        for v in rows {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        self.push_bytes(&bytes, rows.len())
    }

    /// Appends whole rows of u8 samples.
    pub fn push_u8(&mut self, rows: &[u8]) -> Result<()> {
        debug_assert_eq!(self.sample, SampleType::U8);
        self.push_bytes(rows, rows.len())
    }

    fn push_bytes(&mut self, bytes: &[u8], samples: usize) -> Result<()> {
        if samples % self.width != 0 || self.rows_done + samples / self.width > self.height {
            return Err(Error::Usage(format!(
                "{}: {samples} samples do not continue a {}x{} image at row {}",
                self.path.display(),
                self.width,
                self.height,
                self.rows_done
            )));
        }
        let strip_bytes = self.rows_per_strip * self.width * self.sample.bytes();
        let mut rest = bytes;
        while !rest.is_empty() {
            let room = strip_bytes - self.pending.len();
            let take = room.min(rest.len());
            self.pending.extend_from_slice(&rest[..take]);
            rest = &rest[take..];
            if self.pending.len() == strip_bytes {
                self.flush_strip()?;
            }
        }
        self.rows_done += samples / self.width;
        Ok(())
    }

    fn flush_strip(&mut self) -> Result<()> {
        use tiff::encoder::compression::{CompressionAlgorithm, Deflate, DeflateLevel};
        if self.pending.is_empty() {
            return Ok(());
        }
        let mut packed = Vec::with_capacity(self.pending.len() / 2);
        Deflate::with_level(DeflateLevel::Fast)
            .write_to(&mut packed, &self.pending)
            .map_err(|e| io_err(&self.path, e))?;
        self.pending.clear();
        self.offsets.push(self.pos);
        self.counts.push(packed.len() as u64);
        self.write(&packed)?;
        // Keep the next offsets word aligned, as TIFF readers prefer.
        if self.pos % 2 == 1 {
            self.write(&[0])?;
        }
        Ok(())
    }

    /// Writes the last strip and the IFD, syncs, and renames the file into place.
    pub fn finish(mut self) -> Result<()> {
        if self.rows_done != self.height {
            return Err(Error::Usage(format!(
                "{}: only {} of {} rows were written",
                self.path.display(),
                self.rows_done,
                self.height
            )));
        }
        self.flush_strip()?;
        let ifd_pos = self.pos;
        let ifd = self.build_ifd(ifd_pos);
        self.write(&ifd)?;
        let mut out = self.out.take().expect("writer used after finish");
        let path = self.path.clone();
        let patch = |out: &mut BufWriter<File>, big: bool| -> std::io::Result<()> {
            if big {
                out.seek(SeekFrom::Start(8))?;
                out.write_all(&ifd_pos.to_le_bytes())?;
            } else {
                out.seek(SeekFrom::Start(4))?;
                out.write_all(&(ifd_pos as u32).to_le_bytes())?;
            }
            out.flush()?;
            out.get_ref().sync_all()
        };
        patch(&mut out, self.big).map_err(|e| io_err(&path, e))?;
        drop(out);
        std::fs::rename(&self.tmp, &self.path).map_err(|e| io_err(&path, e))?;
        self.tmp = PathBuf::new();
        Ok(())
    }

    /// The IFD plus its out-of-line values, laid out to start at `at`.
    fn build_ifd(&self, at: u64) -> Vec<u8> {
        // (tag, type, count, little-endian value bytes); types: 2 ASCII, 3 SHORT, 4 LONG,
        // 12 DOUBLE, 16 LONG8.
        let mut entries: Vec<(u16, u16, u64, Vec<u8>)> = Vec::new();
        let short = |v: u16| v.to_le_bytes().to_vec();
        let long = |v: u32| v.to_le_bytes().to_vec();
        entries.push((256, 4, 1, long(self.width as u32)));
        entries.push((257, 4, 1, long(self.height as u32)));
        let bits = (self.sample.bytes() * 8) as u16;
        entries.push((258, 3, 1, short(bits)));
        entries.push((259, 3, 1, short(8))); // Adobe deflate
        entries.push((262, 3, 1, short(1))); // BlackIsZero
        let offs: Vec<u8>;
        let cnts: Vec<u8>;
        let (off_type, n) = (if self.big { 16 } else { 4 }, self.offsets.len() as u64);
        if self.big {
            offs = self.offsets.iter().flat_map(|v| v.to_le_bytes()).collect();
            cnts = self.counts.iter().flat_map(|v| v.to_le_bytes()).collect();
        } else {
            offs = self
                .offsets
                .iter()
                .flat_map(|v| (*v as u32).to_le_bytes())
                .collect();
            cnts = self
                .counts
                .iter()
                .flat_map(|v| (*v as u32).to_le_bytes())
                .collect();
        }
        entries.push((273, off_type, n, offs));
        entries.push((277, 3, 1, short(1)));
        entries.push((278, 4, 1, long(self.rows_per_strip as u32)));
        entries.push((279, off_type, n, cnts));
        entries.push((284, 3, 1, short(1)));
        let format = match self.sample {
            SampleType::F32 => 3,
            SampleType::U8 => 1,
        };
        entries.push((339, 3, 1, short(format)));
        let doubles = |v: &[f64]| v.iter().flat_map(|d| d.to_le_bytes()).collect::<Vec<u8>>();
        if let Some(g) = &self.geo {
            if let Some(v) = &g.pixel_scale {
                entries.push((33550, 12, v.len() as u64, doubles(v)));
            }
            if let Some(v) = &g.tiepoint {
                entries.push((33922, 12, v.len() as u64, doubles(v)));
            }
            if let Some(v) = &g.transformation {
                entries.push((34264, 12, v.len() as u64, doubles(v)));
            }
            if let Some(v) = &g.key_directory {
                let b: Vec<u8> = v.iter().flat_map(|s| s.to_le_bytes()).collect();
                entries.push((34735, 3, v.len() as u64, b));
            }
            if let Some(v) = &g.double_params {
                entries.push((34736, 12, v.len() as u64, doubles(v)));
            }
            if let Some(s) = &g.ascii_params {
                let mut b = s.trim_end_matches('\0').as_bytes().to_vec();
                b.push(0);
                entries.push((34737, 2, b.len() as u64, b));
            }
        }
        if let Some(s) = &self.nodata {
            let mut b = s.as_bytes().to_vec();
            b.push(0);
            entries.push((42113, 2, b.len() as u64, b));
        }
        entries.sort_by_key(|e| e.0);

        let (entry_len, count_len, next_len, inline) = if self.big {
            (20u64, 8u64, 8u64, 8usize)
        } else {
            (12, 2, 4, 4)
        };
        let table_len = count_len + entry_len * entries.len() as u64 + next_len;
        let mut extra: Vec<u8> = Vec::new();
        let mut table: Vec<u8> = Vec::new();
        if self.big {
            table.extend_from_slice(&(entries.len() as u64).to_le_bytes());
        } else {
            table.extend_from_slice(&(entries.len() as u16).to_le_bytes());
        }
        for (tag, ty, count, bytes) in &entries {
            table.extend_from_slice(&tag.to_le_bytes());
            table.extend_from_slice(&ty.to_le_bytes());
            if self.big {
                table.extend_from_slice(&count.to_le_bytes());
            } else {
                table.extend_from_slice(&(*count as u32).to_le_bytes());
            }
            if bytes.len() <= inline {
                let mut v = bytes.clone();
                v.resize(inline, 0);
                table.extend_from_slice(&v);
            } else {
                let off = at + table_len + extra.len() as u64;
                if self.big {
                    table.extend_from_slice(&off.to_le_bytes());
                } else {
                    table.extend_from_slice(&(off as u32).to_le_bytes());
                }
                extra.extend_from_slice(bytes);
                if extra.len() % 2 == 1 {
                    extra.push(0);
                }
            }
        }
        table.extend(std::iter::repeat_n(0u8, next_len as usize));
        table.extend_from_slice(&extra);
        table
    }
}

impl Drop for StripWriter {
    fn drop(&mut self) {
        if !self.tmp.as_os_str().is_empty() {
            self.out.take();
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strip_writer_round_trips_through_the_tiff_crate_with_tags() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("o.tif");
        let (w, h) = (300usize, 517usize);
        let data: Vec<f32> = (0..w * h).map(|i| (i % 977) as f32 * 0.25 - 50.0).collect();
        let geo = GeoTags {
            pixel_scale: Some(vec![0.5, 0.5, 0.0]),
            tiepoint: Some(vec![0.0, 0.0, 0.0, 1.0, 2.0, 0.0]),
            key_directory: Some(vec![1, 1, 0, 1, 3072, 0, 1, 32617]),
            ascii_params: Some("WGS 84|".into()),
            ..GeoTags::default()
        };
        let mut wr = StripWriter::create(&path, w, h, SampleType::F32, Some("-999"), Some(&geo))
            .unwrap();
        // Uneven groups of rows, as tile rows of different heights would push them.
        let mut y = 0;
        for step in [1usize, 200, 7, 309] {
            wr.push_f32(&data[y * w..(y + step) * w]).unwrap();
            y += step;
        }
        assert!(wr.rows_per_strip < h, "the test must span several strips");
        wr.finish().unwrap();
        let back = cbem::data::raster::read_disparity(&path).unwrap();
        assert_eq!((back.width, back.height), (w, h));
        assert_eq!(back.data, data);
        let raster_geo = Source::open(&path).unwrap().geo;
        assert_eq!(raster_geo.as_ref(), Some(&geo));
        let mut dec = Decoder::new(File::open(&path).unwrap()).unwrap();
        let nodata = dec.get_tag(Tag::GdalNodata).unwrap().into_string().unwrap();
        assert_eq!(nodata.trim_end_matches('\0'), "-999");
    }

    #[test]
    fn unfinished_writer_leaves_nothing_behind() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("o.tif");
        let mut wr = StripWriter::create(&path, 10, 10, SampleType::U8, None, None).unwrap();
        wr.push_u8(&[1; 30]).unwrap();
        drop(wr);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        let mut wr = StripWriter::create(&path, 10, 10, SampleType::U8, None, None).unwrap();
        wr.push_u8(&[1; 30]).unwrap();
        assert!(wr.finish().is_err(), "finishing a short image must fail");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    /// A hand-made uncompressed tiled RGB TIFF (the `tiff` encoder writes strips only).
    fn tiled_rgb16(path: &Path, w: usize, h: usize, tile: usize, px: impl Fn(usize, usize, usize) -> u16) {
        let (ta, td) = (w.div_ceil(tile), h.div_ceil(tile));
        let mut body: Vec<u8> = Vec::new();
        let mut offsets = Vec::new();
        for ty in 0..td {
            for tx in 0..ta {
                offsets.push(8 + body.len() as u32);
                for y in 0..tile {
                    for x in 0..tile {
                        for b in 0..3 {
                            let (gx, gy) = (tx * tile + x, ty * tile + y);
                            let v = if gx < w && gy < h { px(gx, gy, b) } else { 0 };
                            body.extend_from_slice(&v.to_le_bytes());
                        }
                    }
                }
            }
        }
        let tile_bytes = (tile * tile * 6) as u32;
        let n = offsets.len() as u32;
        let ifd_at = 8 + body.len() as u32;
        let entries = 11u32;
        let extra_at = ifd_at + 2 + entries * 12 + 4;
        let bits_at = extra_at;
        let offs_at = bits_at + 6;
        let cnts_at = offs_at + 4 * n;
        let mut f = b"II\x2a\x00".to_vec();
        f.extend_from_slice(&ifd_at.to_le_bytes());
        f.extend_from_slice(&body);
        f.extend_from_slice(&(entries as u16).to_le_bytes());
        let mut e = |tag: u16, ty: u16, count: u32, val: u32| {
            f.extend_from_slice(&tag.to_le_bytes());
            f.extend_from_slice(&ty.to_le_bytes());
            f.extend_from_slice(&count.to_le_bytes());
            f.extend_from_slice(&val.to_le_bytes());
        };
        e(256, 4, 1, w as u32);
        e(257, 4, 1, h as u32);
        e(258, 3, 3, bits_at);
        e(259, 3, 1, 1);
        e(262, 3, 1, 2);
        e(277, 3, 1, 3);
        e(284, 3, 1, 1);
        e(322, 4, 1, tile as u32);
        e(323, 4, 1, tile as u32);
        e(324, 4, n, offs_at);
        e(325, 4, n, cnts_at);
        f.extend_from_slice(&0u32.to_le_bytes());
        for _ in 0..3 {
            f.extend_from_slice(&16u16.to_le_bytes());
        }
        for o in &offsets {
            f.extend_from_slice(&o.to_le_bytes());
        }
        for _ in 0..n {
            f.extend_from_slice(&tile_bytes.to_le_bytes());
        }
        std::fs::write(path, f).unwrap();
    }

    #[test]
    fn tiled_tiff_rows_match_the_whole_image_decoder() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.tif");
        let (w, h) = (70usize, 53usize);
        tiled_rgb16(&path, w, h, 16, |x, y, b| ((x * 911 + y * 37 + b * 5000) % 65536) as u16);
        let whole = cbem::data::raster::read_raster(&path)
            .unwrap()
            .intensity(&path)
            .unwrap();
        let mut src = Source::open(&path).unwrap();
        assert_eq!((src.width, src.height, src.bands, src.bit_depth), (w, h, 3, 16));
        // Overlapping, increasing bands as the tiler requests them, then a step back.
        for (y0, y1) in [(0usize, 20usize), (10, 40), (35, 53), (3, 9)] {
            let band = src.rows(y0, y1).unwrap();
            assert_eq!(band.data, whole.data[y0 * w..y1 * w], "rows {y0}..{y1}");
        }
    }

    #[test]
    fn truncated_tiled_tiff_fails_at_open() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.tif");
        tiled_rgb16(&path, 40, 40, 16, |x, _, _| x as u16);
        let bytes = std::fs::read(&path).unwrap();
        // Keep the IFD (at the end) but drop a middle part so that the offsets point past EOF.
        let cut = dir.path().join("cut.tif");
        let mut short = bytes[..8].to_vec();
        let ifd_at = u32::from_le_bytes(bytes[4..8].try_into().unwrap()) as usize;
        short.extend_from_slice(&bytes[8..ifd_at / 2]);
        let new_ifd = short.len() as u32;
        short[4..8].copy_from_slice(&new_ifd.to_le_bytes());
        let delta = (ifd_at - short.len()) as u32;
        // Move the IFD and its arrays, fixing the pointers into the moved arrays.
        let mut tail = bytes[ifd_at..].to_vec();
        for k in 0..11usize {
            let o = 2 + k * 12;
            let tag = u16::from_le_bytes([tail[o], tail[o + 1]]);
            if matches!(tag, 258 | 324 | 325) {
                let v = u32::from_le_bytes(tail[o + 8..o + 12].try_into().unwrap()) - delta;
                tail[o + 8..o + 12].copy_from_slice(&v.to_le_bytes());
            }
        }
        short.extend_from_slice(&tail);
        std::fs::write(&cut, short).unwrap();
        let err = Source::open(&cut).err().expect("must fail").to_string();
        assert!(err.contains("truncated"), "{err}");
    }

    #[test]
    fn scan_counts_non_finite_pixels_and_reports_the_first() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("n.tif");
        let (w, h) = (9usize, 7usize);
        let mut data = vec![0.5f32; w * h];
        data[3 * w + 4] = f32::NAN;
        data[5 * w + 1] = f32::INFINITY;
        let mut wr = StripWriter::create(&path, w, h, SampleType::F32, None, None).unwrap();
        wr.push_f32(&data).unwrap();
        wr.finish().unwrap();
        let err = Source::open(&path).unwrap().scan(2).unwrap_err().to_string();
        assert!(err.contains("2 non-finite"), "{err}");
        assert!(err.contains("x=4, y=3"), "{err}");
        let mut ok = Source::open(&path).unwrap();
        let _ = ok.rows(0, 1).unwrap();
    }
}
