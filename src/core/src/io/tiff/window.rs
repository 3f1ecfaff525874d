//! Streaming raster input: a view that yields column-and-row windows of a TIFF, decoding only
//! the chunks (tiles or strips) a window touches, so that peak memory depends on the window and
//! the chunk size, never on the scene's width or height.
//!
//! [`crate::io::read`] decodes whole images, which is right for training tiles but not for
//! satellite scenes tens of thousands of pixels on a side; this is the runner's own streaming
//! counterpart with the same conventions (intensity normalisation, GeoTIFF tags, accepted
//! colour types).

pub use super::chunks::STRIP_LOOKAHEAD;
use super::chunks::{tiff_err, Facts, TiffChunks};
use super::color::{bands_and_bits, bit_depth, check_sample_layout};
use super::geo::{read_geo, GeoTags};
use crate::error::{Error, Result};
use crate::mask::Mask;
use crate::plane::Plane;
use crate::raster::Raster;
use std::fs::File;
use std::io::{BufReader, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use tiff::decoder::{Decoder, Limits};
use tiff::tags::Tag;

/// Scene-wide facts from one streaming pass over a view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanStats {
    /// Mean intensity over the finite pixels.
    pub mean: f64,
    /// Standard deviation of the intensity over the finite pixels.
    pub std: f64,
    /// Pixels the view's mask flags (no-data value or alpha 0), left out of both statistics.
    pub masked: u64,
    /// Pixels that count.
    pub valid: u64,
}

/// A view that yields intensity windows on demand.
///
/// TIFF is decoded chunk by chunk (strips or tiles, any compression the `tiff` crate reads).
/// A window decodes the chunks it overlaps and keeps them, converted to intensity, only while
/// the following windows still overlap them (see [`Source::window`]): with a tiled TIFF that is
/// the tiles under one window, whatever the scene's size. A strip spans the full width, so for a
/// striped TIFF only the window's columns plus [`STRIP_LOOKAHEAD`] on either side are kept from
/// each decoded strip; the one strip being decoded is the only width-sized buffer (a few rows for
/// the usual strip sizes). PNG has no random access worth the name (rows are filtered against
/// each other and deflated as one stream), so a PNG is decoded whole at open: large scenes
/// belong in TIFF, and the CLI documents that.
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
    /// Which pixels hold no data: they come out of [`Source::window`] as NaN.
    pub mask: Mask,
    kind: Kind,
}

enum Kind {
    Memory(Plane),
    Tiff(Box<TiffChunks>),
}

impl Source {
    /// Opens a PNG or TIFF view and checks everything that can be checked without decoding pixels:
    /// the layout, the band count and bit depth, and that every chunk lies inside the file (a
    /// truncated TIFF fails here, before any output exists).
    pub fn open(path: &Path) -> Result<Source> {
        let mut file = File::open(path).map_err(|e| Error::io(path, e))?;
        let mut magic = [0u8; 4];
        let n = std::io::Read::read(&mut file, &mut magic).map_err(|e| Error::io(path, e))?;
        let magic = &magic[..n];
        if magic.starts_with(b"\x89PNG") {
            drop(file);
            return Source::open_png(path);
        }
        if !(magic.starts_with(b"II") || magic.starts_with(b"MM")) {
            return Err(Error::decode(
                path,
                "neither PNG nor TIFF (unknown file signature)",
            ));
        }
        file.seek(SeekFrom::Start(0))
            .map_err(|e| Error::io(path, e))?;
        Source::open_tiff(path, file)
    }

    /// PNG has no random access worth the name: decoded whole, kept as intensity. A 4th band
    /// of a PNG is always alpha.
    fn open_png(path: &Path) -> Result<Source> {
        let raster = crate::io::read::read_raster(path)?;
        let mask = Mask {
            nodata: None,
            alpha: (raster.bands == 4).then_some(3),
        };
        Source::from_raster(path, raster, mask)
    }

    /// A view held in memory (a decoded PNG, or an array handed over by a binding), converted
    /// to intensity with the same normalisation as a file, with the pixels `mask` flags as NaN.
    /// `path` only names the view in errors.
    pub fn from_raster(path: &Path, raster: Raster, mask: Mask) -> Result<Source> {
        let plane = raster.intensity_masked(path, mask)?;
        Ok(Source {
            path: path.to_path_buf(),
            width: raster.width,
            height: raster.height,
            bands: raster.bands,
            bit_depth: raster.bit_depth,
            geo: raster.geo,
            mask,
            kind: Kind::Memory(plane),
        })
    }

    fn open_tiff(path: &Path, file: File) -> Result<Source> {
        let file_len = file.metadata().map_err(|e| Error::io(path, e))?.len();
        let mut dec = Decoder::new(BufReader::new(file))
            .map_err(|e| tiff_err(path, e))?
            .with_limits(Limits::default());
        let (w, h) = dec.dimensions().map_err(|e| tiff_err(path, e))?;
        let (width, height) = (w as usize, h as usize);
        let ct = dec.colortype().map_err(|e| tiff_err(path, e))?;
        let (bands, bits) = bands_and_bits(path, ct)?;
        check_sample_layout(path, &mut dec, bands)?;
        let format = dec
            .find_tag_unsigned_vec::<u16>(Tag::SampleFormat)
            .map_err(|e| tiff_err(path, e))?
            .and_then(|v| v.first().copied())
            .unwrap_or(1);
        let bit_depth = bit_depth(path, bits, format, bands)?;
        let planar = dec
            .find_tag_unsigned::<u16>(Tag::PlanarConfiguration)
            .map_err(|e| tiff_err(path, e))?
            .unwrap_or(1)
            == 2
            && bands > 1;
        let mask = tiff_mask(path, &mut dec, bands)?;
        let chunks = TiffChunks::new(path, dec, (width, height), bands, planar, file_len)?;
        let mut chunks = Box::new(chunks);
        let geo = read_geo(path, &mut chunks.dec)?;
        Ok(Source {
            path: path.to_path_buf(),
            width,
            height,
            bands,
            bit_depth,
            geo,
            mask,
            kind: Kind::Tiff(chunks),
        })
    }

    /// The file this view was opened from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Intensity of columns [x0, x1) and rows [y0, y1) (clipped to the image) as a plane, with the
    /// same normalisation as `Raster::intensity`.
    ///
    /// Only the chunks that overlap the window are decoded. Decoded chunks that the window does
    /// not overlap are dropped first, so the cache never holds more than one window's chunks:
    /// consecutive windows of a sweep along a band of rows (either direction) share their
    /// overlap without decoding it twice, and memory does not grow with the scene.
    pub fn window(&mut self, x0: usize, x1: usize, y0: usize, y1: usize) -> Result<Plane> {
        let (x1, y1) = (x1.min(self.width), y1.min(self.height));
        if x0 >= x1 || y0 >= y1 {
            return Err(Error::EmptyWindow { x0, x1, y0, y1 });
        }
        let w = self.width;
        let facts = Facts {
            path: &self.path,
            w,
            h: self.height,
            bands: self.bands,
            bits: self.bit_depth,
            mask: self.mask,
        };
        match &mut self.kind {
            Kind::Memory(p) => {
                let mut data = Vec::with_capacity((x1 - x0) * (y1 - y0));
                for y in y0..y1 {
                    data.extend_from_slice(&p.data[y * w + x0..y * w + x1]);
                }
                Ok(Plane {
                    width: x1 - x0,
                    height: y1 - y0,
                    data,
                })
            }
            Kind::Tiff(t) => t.window(facts, x0, x1, y0, y1),
        }
    }

    /// Intensity rows [y0, y1) at full width: [`Source::window`] over every column.
    pub fn rows(&mut self, y0: usize, y1: usize) -> Result<Plane> {
        let w = self.width;
        self.window(0, w, y0, y1)
    }

    /// Intensity samples held in decoded chunk parts (for tests and memory checks).
    pub fn cached_samples(&self) -> usize {
        match &self.kind {
            Kind::Memory(_) => 0,
            Kind::Tiff(t) => t.cache.iter().map(|c| c.data.len()).sum(),
        }
    }

    /// One streaming pass over the whole view, chunk by chunk (memory: one chunk): fails with
    /// `NonFinite` (count and first location in row-major order) if any pixel is NaN or
    /// infinite, otherwise returns the scene's intensity statistics.
    ///
    /// Non-finite pixels are rejected rather than masked: the network mixes every pixel of its
    /// receptive field, so one NaN would poison a whole neighbourhood, and any fill value would be
    /// a guess the user did not make. The pass also decodes every chunk, so a corrupt body fails
    /// here, before any output file is created.
    pub fn scan(&mut self) -> Result<ScanStats> {
        let (mut sum, mut sq, mut n) = (0.0f64, 0.0f64, 0u64);
        let (mut bad, mut first): (usize, Option<(usize, usize)>) = (0, None);
        // with a mask, NaN is its marker (a float view's own NaN pixels count as no data then)
        let masking = self.mask.any();
        let mut masked = 0u64;
        let mut visit = |data: &[f32], width: usize, x0: usize, y0: usize| {
            for (i, &v) in data.iter().enumerate() {
                if v.is_finite() {
                    let v = f64::from(v);
                    sum += v;
                    sq += v * v;
                    n += 1;
                } else if masking && v.is_nan() {
                    masked += 1;
                } else {
                    bad += 1;
                    let at = (y0 + i / width, x0 + i % width);
                    if first.is_none_or(|f| at < f) {
                        first = Some(at);
                    }
                }
            }
        };
        let facts = Facts {
            path: &self.path,
            w: self.width,
            h: self.height,
            bands: self.bands,
            bits: self.bit_depth,
            mask: self.mask,
        };
        match &mut self.kind {
            Kind::Memory(p) => visit(&p.data, p.width, 0, 0),
            Kind::Tiff(t) => {
                let down = facts.h.div_ceil(t.chunk_h);
                for cy in 0..down {
                    for cx in 0..t.across {
                        let c = t.decode_chunk(facts, cx, cy, (0, facts.w))?;
                        visit(&c.data, c.x1 - c.x0, c.x0, c.y0);
                    }
                }
            }
        }
        if let Some((y, x)) = first {
            return Err(Error::NonFinite {
                path: self.path.clone(),
                count: bad,
                x,
                y,
            });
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
            masked,
            valid: n,
        })
    }
}

/// A TIFF view's mask: the GDAL_NODATA tag, and an alpha band where ExtraSamples says the 4th
/// sample is alpha (1 associated, 2 unassociated; 0 "unspecified" is data, e.g. NIR).
fn tiff_mask<R: std::io::Read + Seek>(
    path: &Path,
    dec: &mut Decoder<R>,
    bands: usize,
) -> Result<Mask> {
    let nodata = match dec
        .find_tag(Tag::GdalNodata)
        .map_err(|e| tiff_err(path, e))?
    {
        None => None,
        Some(v) => {
            let text = v.into_string().map_err(|e| tiff_err(path, e))?;
            Some(Mask::parse_nodata(path, &text)?)
        }
    };
    let extra = dec
        .find_tag_unsigned_vec::<u16>(Tag::ExtraSamples)
        .map_err(|e| tiff_err(path, e))?
        .unwrap_or_default();
    let alpha = (bands == 4 && matches!(extra.first(), Some(1 | 2))).then_some(3);
    Ok(Mask { nodata, alpha })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::tiff::layout::SampleType;
    use crate::io::tiff::strip::StripWriter;

    /// A hand-made uncompressed tiled RGB TIFF (the `tiff` encoder writes strips only).
    fn tiled_rgb16(
        path: &Path,
        w: usize,
        h: usize,
        tile: usize,
        px: impl Fn(usize, usize, usize) -> u16,
    ) {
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
        tiled_rgb16(&path, w, h, 16, |x, y, b| {
            ((x * 911 + y * 37 + b * 5000) % 65536) as u16
        });
        let whole = crate::io::read::read_raster(&path)
            .unwrap()
            .intensity(&path)
            .unwrap();
        let mut src = Source::open(&path).unwrap();
        assert_eq!(
            (src.width, src.height, src.bands, src.bit_depth),
            (w, h, 3, 16)
        );
        // Overlapping, increasing bands as the tiler requests them, then a step back.
        for (y0, y1) in [(0usize, 20usize), (10, 40), (35, 53), (3, 9)] {
            let band = src.rows(y0, y1).unwrap();
            assert_eq!(band.data, whole.data[y0 * w..y1 * w], "rows {y0}..{y1}");
        }
    }

    /// (x0, x1, y0, y1) windows of a tiler's sweep: bands of `t` rows with margin `m`, windows of
    /// `t` columns widened by `m` on both sides, left to right, then the mirrored sweep.
    fn sweep(w: usize, h: usize, t: usize, m: usize) -> Vec<(usize, usize, usize, usize)> {
        let mut out = Vec::new();
        for y in (0..h).step_by(t) {
            let (y0, y1) = (y.saturating_sub(m), (y + t + m).min(h));
            let xs: Vec<usize> = (0..w).step_by(t).collect();
            for &x in xs.iter().chain(xs.iter().rev()) {
                out.push((x.saturating_sub(m), (x + t + m).min(w), y0, y1));
            }
        }
        out
    }

    #[test]
    fn tiled_tiff_windows_match_and_hold_only_the_tiles_under_the_window() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.tif");
        let (w, h) = (150usize, 90usize);
        tiled_rgb16(&path, w, h, 16, |x, y, b| {
            ((x * 911 + y * 37 + b * 5000) % 65536) as u16
        });
        let whole = crate::io::read::read_raster(&path)
            .unwrap()
            .intensity(&path)
            .unwrap();
        let mut src = Source::open(&path).unwrap();
        for (x0, x1, y0, y1) in sweep(w, h, 32, 9) {
            let win = src.window(x0, x1, y0, y1).unwrap();
            let want = whole.crop(x0, y0, x1 - x0, y1 - y0);
            assert_eq!((win.width, win.height), (want.width, want.height));
            assert_eq!(win.data, want.data, "window {x0}..{x1} x {y0}..{y1}");
            // Only the 16 px tiles under the window are kept: at most one tile of slack per side.
            let bound = (x1 - x0 + 30) * (y1 - y0 + 30);
            assert!(src.cached_samples() <= bound, "{}", src.cached_samples());
        }
        // A full-width request still works and a window clipped at the image edge is clipped.
        assert_eq!(src.rows(80, 90).unwrap().data, whole.data[80 * w..]);
        assert_eq!(src.window(140, 999, 0, 2).unwrap().width, 10);
        assert!(src.window(150, 160, 0, 2).is_err());
    }

    #[test]
    fn striped_tiff_windows_keep_only_nearby_columns_of_each_strip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.tif");
        let (w, h) = (3 * STRIP_LOOKAHEAD + 100, 40usize);
        let data: Vec<u16> = (0..w * h * 3)
            .map(|i| ((i / 3 * 7919 + i % 3 * 3001) % 65536) as u16)
            .collect();
        let file = File::create(&path).unwrap();
        let mut enc = tiff::encoder::TiffEncoder::new(file)
            .unwrap()
            .with_compression(tiff::encoder::Compression::Deflate(
                tiff::encoder::DeflateLevel::Fast,
            ));
        let mut img = enc
            .new_image::<tiff::encoder::colortype::RGB16>(w as u32, h as u32)
            .unwrap();
        img.rows_per_strip(3).unwrap();
        img.write_data(&data).unwrap();
        let whole = crate::io::read::read_raster(&path)
            .unwrap()
            .intensity(&path)
            .unwrap();
        let mut src = Source::open(&path).unwrap();
        for (x0, x1, y0, y1) in sweep(w, h, 256, 40) {
            let win = src.window(x0, x1, y0, y1).unwrap();
            assert_eq!(
                win.data,
                whole.crop(x0, y0, x1 - x0, y1 - y0).data,
                "window {x0}..{x1} x {y0}..{y1}"
            );
            // Columns: the window plus the lookahead on each side; rows: one strip of slack.
            let bound = (x1 - x0 + 2 * STRIP_LOOKAHEAD) * (y1 - y0 + 4);
            assert!(src.cached_samples() <= bound, "{}", src.cached_samples());
            assert!(
                src.cached_samples() < w * (y1 - y0),
                "must not hold full strips"
            );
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
        let err = Source::open(&path).unwrap().scan().unwrap_err().to_string();
        assert!(err.contains("2 non-finite"), "{err}");
        assert!(err.contains("x=4, y=3"), "{err}");
        let mut ok = Source::open(&path).unwrap();
        let _ = ok.rows(0, 1).unwrap();
    }
}
