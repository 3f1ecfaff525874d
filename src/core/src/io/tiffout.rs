//! Streaming single-band TIFF writers: [`StripWriter`] (rows in order, one strip in memory) and
//! [`TileWriter`] (rectangles in any order, only unfinished tiles in memory), both deflated, with
//! GeoTIFF tags and GDAL_NODATA, written to a temporary sibling and renamed into place.
//!
//! The `tiff` crate's encoder writes strips only and needs whole images, so these lay out the
//! file themselves: header, chunk data as it is produced, and the IFD at the end (its offset is
//! patched into the header), which is what makes one forward pass possible. Files whose raw size
//! could pass 3 GiB are written as BigTIFF, which GDAL and QGIS read like classic TIFF.

use crate::data::raster::GeoTags;
use crate::error::{Error, Result};
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

fn io_err(path: &Path, source: std::io::Error) -> Error {
    Error::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Sample type of a written TIFF.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SampleType {
    /// IEEE float32 (disparity, score).
    F32,
    /// Unsigned 8-bit (masks, mosaics).
    U8,
}

impl SampleType {
    /// Bytes per sample.
    pub fn bytes(self) -> usize {
        match self {
            SampleType::F32 => 4,
            SampleType::U8 => 1,
        }
    }
}

/// One IFD entry: (tag, type, count, little-endian value bytes). Types: 2 ASCII, 3 SHORT,
/// 4 LONG, 12 DOUBLE, 16 LONG8.
type Entry = (u16, u16, u64, Vec<u8>);

fn short(v: u16) -> Vec<u8> {
    v.to_le_bytes().to_vec()
}

fn long(v: u32) -> Vec<u8> {
    v.to_le_bytes().to_vec()
}

/// The open temporary file of a writer: position tracking, the final header patch and rename,
/// and removal of the temporary file when dropped unfinished.
struct TiffFile {
    path: PathBuf,
    tmp: PathBuf,
    out: Option<BufWriter<File>>,
    pos: u64,
    big: bool,
}

impl TiffFile {
    fn create(path: &Path, width: usize, height: usize, raw_bytes: u64) -> Result<TiffFile> {
        if width == 0 || height == 0 || u32::try_from(width.max(height)).is_err() {
            return Err(Error::Invalid(format!(
                "{}: bad output size {width}x{height}",
                path.display()
            )));
        }
        let tmp = crate::fsutil::temp_path(path);
        let file = File::create(&tmp).map_err(|e| io_err(path, e))?;
        let big = raw_bytes > (3u64 << 30);
        let mut f = TiffFile {
            path: path.to_path_buf(),
            tmp,
            out: Some(BufWriter::new(file)),
            pos: 0,
            big,
        };
        let header: Vec<u8> = if big {
            let mut h = b"II\x2b\x00\x08\x00\x00\x00".to_vec();
            h.extend_from_slice(&0u64.to_le_bytes());
            h
        } else {
            b"II\x2a\x00\x00\x00\x00\x00".to_vec()
        };
        f.write(&header)?;
        Ok(f)
    }

    fn write(&mut self, bytes: &[u8]) -> Result<()> {
        let out = self.out.as_mut().expect("writer used after finish");
        out.write_all(bytes).map_err(|e| io_err(&self.path, e))?;
        self.pos += bytes.len() as u64;
        Ok(())
    }

    /// Deflates `raw` and appends it; returns (offset, byte count).
    fn write_chunk(&mut self, raw: &[u8]) -> Result<(u64, u64)> {
        use tiff::encoder::compression::{CompressionAlgorithm, Deflate, DeflateLevel};
        let mut packed = Vec::with_capacity(raw.len() / 2);
        Deflate::with_level(DeflateLevel::Fast)
            .write_to(&mut packed, raw)
            .map_err(|e| io_err(&self.path, e))?;
        let at = self.pos;
        self.write(&packed)?;
        // Keep the next offset word aligned, as TIFF readers prefer.
        if self.pos % 2 == 1 {
            self.write(&[0])?;
        }
        Ok((at, packed.len() as u64))
    }

    /// The offsets (or byte counts) array as LONG or LONG8 values.
    fn offsets(&self, v: &[u64]) -> (u16, Vec<u8>) {
        if self.big {
            (16, v.iter().flat_map(|o| o.to_le_bytes()).collect())
        } else {
            (
                4,
                v.iter().flat_map(|o| (*o as u32).to_le_bytes()).collect(),
            )
        }
    }

    /// Writes the IFD, patches its offset into the header, syncs and renames into place.
    fn finish(mut self, entries: Vec<Entry>) -> Result<()> {
        let ifd_pos = self.pos;
        let ifd = build_ifd(self.big, ifd_pos, entries);
        self.write(&ifd)?;
        let mut out = self.out.take().expect("writer used after finish");
        let big = self.big;
        let patch = |out: &mut BufWriter<File>| -> std::io::Result<()> {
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
        patch(&mut out).map_err(|e| io_err(&self.path, e))?;
        drop(out);
        std::fs::rename(&self.tmp, &self.path).map_err(|e| io_err(&self.path, e))?;
        self.tmp = PathBuf::new();
        Ok(())
    }
}

impl Drop for TiffFile {
    fn drop(&mut self) {
        if !self.tmp.as_os_str().is_empty() {
            self.out.take();
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// The tags every output carries: size, sample layout, deflate, GeoTIFF and GDAL_NODATA.
fn common_entries(
    width: usize,
    height: usize,
    sample: SampleType,
    geo: Option<&GeoTags>,
    nodata: Option<&str>,
) -> Vec<Entry> {
    let mut entries: Vec<Entry> = vec![
        (256, 4, 1, long(width as u32)),
        (257, 4, 1, long(height as u32)),
        (258, 3, 1, short((sample.bytes() * 8) as u16)),
        (259, 3, 1, short(8)), // Adobe deflate
        (262, 3, 1, short(1)), // BlackIsZero
        (277, 3, 1, short(1)),
        (284, 3, 1, short(1)),
    ];
    let format = match sample {
        SampleType::F32 => 3,
        SampleType::U8 => 1,
    };
    entries.push((339, 3, 1, short(format)));
    let doubles = |v: &[f64]| v.iter().flat_map(|d| d.to_le_bytes()).collect::<Vec<u8>>();
    if let Some(g) = geo {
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
    if let Some(s) = nodata {
        let mut b = s.as_bytes().to_vec();
        b.push(0);
        entries.push((42113, 2, b.len() as u64, b));
    }
    entries
}

/// The IFD plus its out-of-line values, laid out to start at `at`, entries sorted by tag.
fn build_ifd(big: bool, at: u64, mut entries: Vec<Entry>) -> Vec<u8> {
    entries.sort_by_key(|e| e.0);
    let (entry_len, count_len, next_len, inline) = if big {
        (20u64, 8u64, 8u64, 8usize)
    } else {
        (12, 2, 4, 4)
    };
    let table_len = count_len + entry_len * entries.len() as u64 + next_len;
    let mut extra: Vec<u8> = Vec::new();
    let mut table: Vec<u8> = Vec::new();
    if big {
        table.extend_from_slice(&(entries.len() as u64).to_le_bytes());
    } else {
        table.extend_from_slice(&(entries.len() as u16).to_le_bytes());
    }
    for (tag, ty, count, bytes) in &entries {
        table.extend_from_slice(&tag.to_le_bytes());
        table.extend_from_slice(&ty.to_le_bytes());
        if big {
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
            if big {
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

/// Raw strip bytes above which the strip is kept around 256 KiB: small enough that a strip of a
/// 40 000-pixel-wide scene is a few rows, big enough that deflate has context.
const STRIP_BYTES: usize = 256 * 1024;

/// A single-band TIFF written strip by strip; dropped unfinished (an error anywhere), it deletes
/// its temporary file, so a failed run never leaves a partial output under the final name.
///
/// Rows are pushed in order in any grouping; full strips are deflated and written at once, so
/// memory is one strip (a few rows of the full width). `infer` writes [`TileWriter`]s instead,
/// whose memory does not depend on the width.
pub struct StripWriter {
    file: TiffFile,
    width: usize,
    height: usize,
    sample: SampleType,
    rows_per_strip: usize,
    pending: Vec<u8>,
    rows_done: usize,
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
        let raw = (width as u64) * (height as u64) * sample.bytes() as u64;
        let file = TiffFile::create(path, width, height, raw)?;
        let row_bytes = width * sample.bytes();
        let rows_per_strip = (STRIP_BYTES / row_bytes).clamp(1, height);
        Ok(StripWriter {
            file,
            width,
            height,
            sample,
            rows_per_strip,
            pending: Vec::with_capacity(rows_per_strip * row_bytes),
            rows_done: 0,
            offsets: Vec::new(),
            counts: Vec::new(),
            nodata: nodata.map(str::to_string),
            geo: geo.cloned(),
        })
    }

    /// The final path.
    pub fn path(&self) -> &Path {
        &self.file.path
    }

    /// Rows per strip (every strip but possibly the last).
    pub fn rows_per_strip(&self) -> usize {
        self.rows_per_strip
    }

    /// Appends whole rows of f32 samples (`rows.len()` a multiple of the width).
    pub fn push_f32(&mut self, rows: &[f32]) -> Result<()> {
        debug_assert_eq!(self.sample, SampleType::F32);
        // Converted one strip at a time so the byte copy never scales with the band.
        let mut bytes = Vec::with_capacity(self.rows_per_strip * self.width * 4);
        for chunk in rows.chunks(self.rows_per_strip * self.width) {
            bytes.clear();
            for v in chunk {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
            self.push_bytes(&bytes, chunk.len())?;
        }
        Ok(())
    }

    /// Appends whole rows of u8 samples.
    pub fn push_u8(&mut self, rows: &[u8]) -> Result<()> {
        debug_assert_eq!(self.sample, SampleType::U8);
        self.push_bytes(rows, rows.len())
    }

    fn push_bytes(&mut self, bytes: &[u8], samples: usize) -> Result<()> {
        if !samples.is_multiple_of(self.width)
            || self.rows_done + samples / self.width > self.height
        {
            return Err(Error::Invalid(format!(
                "{}: {samples} samples do not continue a {}x{} image at row {}",
                self.file.path.display(),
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
        if self.pending.is_empty() {
            return Ok(());
        }
        let (at, n) = self.file.write_chunk(&self.pending)?;
        self.pending.clear();
        self.offsets.push(at);
        self.counts.push(n);
        Ok(())
    }

    /// Writes the last strip and the IFD, syncs, and renames the file into place.
    pub fn finish(mut self) -> Result<()> {
        if self.rows_done != self.height {
            return Err(Error::Invalid(format!(
                "{}: only {} of {} rows were written",
                self.file.path.display(),
                self.rows_done,
                self.height
            )));
        }
        self.flush_strip()?;
        let mut entries = common_entries(
            self.width,
            self.height,
            self.sample,
            self.geo.as_ref(),
            self.nodata.as_deref(),
        );
        let n = self.offsets.len() as u64;
        let (ty, offs) = self.file.offsets(&self.offsets);
        let (_, cnts) = self.file.offsets(&self.counts);
        entries.push((273, ty, n, offs));
        entries.push((278, 4, 1, long(self.rows_per_strip as u32)));
        entries.push((279, ty, n, cnts));
        self.file.finish(entries)
    }
}

/// One TIFF tile that has received part of its pixels.
struct Partial {
    idx: usize,
    /// tile_w x tile_h samples, little-endian, zero padding outside the image.
    buf: Vec<u8>,
    /// Which of the tile_w x tile_h pixels have arrived, to reject overlapping rectangles.
    seen: Vec<bool>,
    filled: usize,
}

/// A single-band tiled TIFF (TileWidth/TileLength, TileOffsets/TileByteCounts) written tile by
/// tile: rectangles of pixels arrive in any order, and each tile is deflated and written the
/// moment its last pixel arrives, so memory is the tiles that are still incomplete. When the
/// rectangles are the tiles themselves (the processing tile a multiple of 16, as `infer`
/// arranges), that is nothing at all between calls.
///
/// Tiles are stored in the file in the order they finish; TileOffsets is indexed by tile number
/// as TIFF requires, so readers see an ordinary tiled image. Edge tiles are padded with zeros to
/// the full tile size, as the format requires. Dropped unfinished, the temporary file is removed.
pub struct TileWriter {
    file: TiffFile,
    width: usize,
    height: usize,
    sample: SampleType,
    tile_w: usize,
    tile_h: usize,
    across: usize,
    offsets: Vec<u64>,
    counts: Vec<u64>,
    partial: Vec<Partial>,
    done: usize,
    nodata: Option<String>,
    geo: Option<GeoTags>,
}

impl TileWriter {
    /// Creates the temporary file next to `path` for a `width` x `height` image cut into
    /// `tile_w` x `tile_h` tiles (both multiples of 16, as TIFF requires). `nodata` becomes the
    /// GDAL_NODATA tag, `geo` the GeoTIFF tags.
    pub fn create(
        path: &Path,
        width: usize,
        height: usize,
        (tile_w, tile_h): (usize, usize),
        sample: SampleType,
        nodata: Option<&str>,
        geo: Option<&GeoTags>,
    ) -> Result<TileWriter> {
        if tile_w == 0 || tile_h == 0 || tile_w % 16 != 0 || tile_h % 16 != 0 {
            return Err(Error::Invalid(format!(
                "{}: TIFF tiles must be positive multiples of 16, not {tile_w}x{tile_h}",
                path.display()
            )));
        }
        if u32::try_from(tile_w.max(tile_h)).is_err() {
            return Err(Error::Invalid(format!(
                "{}: tile {tile_w}x{tile_h} is too large",
                path.display()
            )));
        }
        let across = width.div_ceil(tile_w);
        let down = height.div_ceil(tile_h);
        let raw = (across * tile_w) as u64 * (down * tile_h) as u64 * sample.bytes() as u64;
        let file = TiffFile::create(path, width, height, raw)?;
        Ok(TileWriter {
            file,
            width,
            height,
            sample,
            tile_w,
            tile_h,
            across,
            offsets: vec![0; across * down],
            counts: vec![0; across * down],
            partial: Vec::new(),
            done: 0,
            nodata: nodata.map(str::to_string),
            geo: geo.cloned(),
        })
    }

    /// The final path.
    pub fn path(&self) -> &Path {
        &self.file.path
    }

    /// Tiles still waiting for pixels (for tests and memory checks).
    pub fn pending_tiles(&self) -> usize {
        self.partial.len()
    }

    /// Writes the `w` x `h` rectangle at (x0, y0) of f32 samples, row-major.
    pub fn put_f32(
        &mut self,
        x0: usize,
        y0: usize,
        w: usize,
        h: usize,
        data: &[f32],
    ) -> Result<()> {
        self.check(SampleType::F32, x0, y0, w, h, data.len())?;
        self.put(x0, y0, w, h, |i, out: &mut [u8]| {
            for (k, o) in out.chunks_exact_mut(4).enumerate() {
                o.copy_from_slice(&data[i + k].to_le_bytes());
            }
        })
    }

    /// Writes the `w` x `h` rectangle at (x0, y0) of u8 samples, row-major.
    pub fn put_u8(&mut self, x0: usize, y0: usize, w: usize, h: usize, data: &[u8]) -> Result<()> {
        self.check(SampleType::U8, x0, y0, w, h, data.len())?;
        self.put(x0, y0, w, h, |i, out: &mut [u8]| {
            out.copy_from_slice(&data[i..i + out.len()]);
        })
    }

    fn check(
        &self,
        sample: SampleType,
        x0: usize,
        y0: usize,
        w: usize,
        h: usize,
        n: usize,
    ) -> Result<()> {
        if sample != self.sample
            || w == 0
            || h == 0
            || n != w * h
            || x0 + w > self.width
            || y0 + h > self.height
        {
            return Err(Error::Invalid(format!(
                "{}: a {w}x{h} rectangle of {n} {sample:?} samples at ({x0}, {y0}) does not fit a {}x{} {:?} image",
                self.file.path.display(),
                self.width,
                self.height,
                self.sample
            )));
        }
        Ok(())
    }

    /// Pixels of tile `idx` that lie inside the image.
    fn inside(&self, idx: usize) -> usize {
        let (tx, ty) = (idx % self.across, idx / self.across);
        let w = self.tile_w.min(self.width - tx * self.tile_w);
        let h = self.tile_h.min(self.height - ty * self.tile_h);
        w * h
    }

    /// Copies the rectangle into its tiles; `fill(i, out)` writes the samples starting at
    /// rectangle index `i` into `out` (whole samples, little-endian).
    fn put(
        &mut self,
        x0: usize,
        y0: usize,
        w: usize,
        h: usize,
        fill: impl Fn(usize, &mut [u8]),
    ) -> Result<()> {
        let bps = self.sample.bytes();
        let (tw, th) = (self.tile_w, self.tile_h);
        for ty in y0 / th..=(y0 + h - 1) / th {
            for tx in x0 / tw..=(x0 + w - 1) / tw {
                let idx = ty * self.across + tx;
                if self.counts[idx] != 0 {
                    return Err(self.overlap(idx));
                }
                let (ax, ay) = (tx * tw, ty * th);
                let (c0, c1) = (x0.max(ax), (x0 + w).min(ax + tw));
                let (r0, r1) = (y0.max(ay), (y0 + h).min(ay + th));
                let slot = match self.partial.iter().position(|p| p.idx == idx) {
                    Some(s) => s,
                    None => {
                        self.partial.push(Partial {
                            idx,
                            buf: vec![0u8; tw * th * bps],
                            seen: vec![false; tw * th],
                            filled: 0,
                        });
                        self.partial.len() - 1
                    }
                };
                let p = &mut self.partial[slot];
                for y in r0..r1 {
                    let seen = &mut p.seen[(y - ay) * tw + c0 - ax..(y - ay) * tw + c1 - ax];
                    if seen.iter().any(|&s| s) {
                        return Err(self.overlap(idx));
                    }
                    seen.fill(true);
                    let at = ((y - ay) * tw + (c0 - ax)) * bps;
                    fill(
                        (y - y0) * w + (c0 - x0),
                        &mut p.buf[at..at + (c1 - c0) * bps],
                    );
                }
                p.filled += (c1 - c0) * (r1 - r0);
                if p.filled == self.inside(idx) {
                    let p = self.partial.swap_remove(slot);
                    let (at, n) = self.file.write_chunk(&p.buf)?;
                    self.offsets[idx] = at;
                    self.counts[idx] = n;
                    self.done += 1;
                }
            }
        }
        Ok(())
    }

    fn overlap(&self, idx: usize) -> Error {
        Error::Invalid(format!(
            "{}: tile {idx} received overlapping pixels",
            self.file.path.display()
        ))
    }

    /// Writes the IFD, syncs, and renames the file into place; fails if any tile is incomplete.
    pub fn finish(self) -> Result<()> {
        if self.done != self.offsets.len() {
            return Err(Error::Invalid(format!(
                "{}: only {} of {} tiles were written",
                self.file.path.display(),
                self.done,
                self.offsets.len()
            )));
        }
        let mut entries = common_entries(
            self.width,
            self.height,
            self.sample,
            self.geo.as_ref(),
            self.nodata.as_deref(),
        );
        let n = self.offsets.len() as u64;
        let (ty, offs) = self.file.offsets(&self.offsets);
        let (_, cnts) = self.file.offsets(&self.counts);
        entries.push((322, 4, 1, long(self.tile_w as u32)));
        entries.push((323, 4, 1, long(self.tile_h as u32)));
        entries.push((324, ty, n, offs));
        entries.push((325, ty, n, cnts));
        self.file.finish(entries)
    }
}

/// The TIFF tile side for processing tiles of side `tile` over `n` pixels: the tile itself when
/// it is a multiple of 16 (so every processing tile is exactly one TIFF tile), else rounded up to
/// one; capped at the image side rounded up, so a whole-scene tile is not padded to a square.
pub fn tiff_tile(tile: usize, n: usize) -> usize {
    tile.max(1).min(n.max(1)).next_multiple_of(16)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tiff::decoder::{Decoder, DecodingResult};
    use tiff::tags::Tag;

    fn geo() -> GeoTags {
        GeoTags {
            pixel_scale: Some(vec![0.5, 0.5, 0.0]),
            tiepoint: Some(vec![0.0, 0.0, 0.0, 1.0, 2.0, 0.0]),
            key_directory: Some(vec![1, 1, 0, 1, 3072, 0, 1, 32617]),
            ascii_params: Some("WGS 84|".into()),
            ..GeoTags::default()
        }
    }

    #[test]
    fn strip_writer_round_trips_through_the_tiff_crate_with_tags() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("o.tif");
        let (w, h) = (300usize, 517usize);
        let data: Vec<f32> = (0..w * h).map(|i| (i % 977) as f32 * 0.25 - 50.0).collect();
        let geo = geo();
        let mut wr =
            StripWriter::create(&path, w, h, SampleType::F32, Some("-999"), Some(&geo)).unwrap();
        // Uneven groups of rows, as tile rows of different heights would push them.
        let mut y = 0;
        for step in [1usize, 200, 7, 309] {
            wr.push_f32(&data[y * w..(y + step) * w]).unwrap();
            y += step;
        }
        assert!(wr.rows_per_strip() < h, "the test must span several strips");
        wr.finish().unwrap();
        let back = crate::data::raster::read_disparity(&path).unwrap();
        assert_eq!((back.width, back.height), (w, h));
        assert_eq!(back.data, data);
        let raster_geo = crate::io::stream::Source::open(&path).unwrap().geo;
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
        let mut wr =
            TileWriter::create(&path, 40, 20, (16, 16), SampleType::U8, None, None).unwrap();
        wr.put_u8(0, 0, 40, 10, &[1; 400]).unwrap();
        assert!(
            wr.finish().is_err(),
            "finishing with missing tiles must fail"
        );
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    /// Writes `data` (w x h) through a TileWriter in `rect` x `rect` pieces, visited in the
    /// given column order within each band of rows.
    fn tiled_f32(
        path: &Path,
        (w, h): (usize, usize),
        tile: (usize, usize),
        rect: usize,
        reverse: bool,
        data: &[f32],
        geo: Option<&GeoTags>,
    ) -> usize {
        let mut wr =
            TileWriter::create(path, w, h, tile, SampleType::F32, Some("-999"), geo).unwrap();
        let mut most_pending = 0;
        for y0 in (0..h).step_by(rect) {
            let mut xs: Vec<usize> = (0..w).step_by(rect).collect();
            if reverse {
                xs.reverse();
            }
            for x0 in xs {
                let (rw, rh) = (rect.min(w - x0), rect.min(h - y0));
                let piece: Vec<f32> = (0..rh)
                    .flat_map(|y| data[(y0 + y) * w + x0..(y0 + y) * w + x0 + rw].to_vec())
                    .collect();
                wr.put_f32(x0, y0, rw, rh, &piece).unwrap();
                most_pending = most_pending.max(wr.pending_tiles());
            }
        }
        wr.finish().unwrap();
        most_pending
    }

    #[test]
    fn tile_writer_reads_back_equal_with_geo_and_nodata_tags() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.tif");
        let (w, h) = (150usize, 97usize);
        let data: Vec<f32> = (0..w * h).map(|i| (i % 911) as f32 * 0.5 - 99.0).collect();
        let geo = geo();
        // Processing tiles equal to TIFF tiles: nothing is ever left pending.
        let pending = tiled_f32(&path, (w, h), (32, 32), 32, false, &data, Some(&geo));
        assert_eq!(pending, 0, "aligned tiles must be written at once");
        let back = crate::data::raster::read_disparity(&path).unwrap();
        assert_eq!((back.width, back.height), (w, h));
        assert_eq!(back.data, data);
        let mut dec = Decoder::new(File::open(&path).unwrap()).unwrap();
        assert_eq!(dec.get_chunk_type(), tiff::decoder::ChunkType::Tile);
        assert_eq!(dec.chunk_dimensions(), (32, 32));
        let nodata = dec.get_tag(Tag::GdalNodata).unwrap().into_string().unwrap();
        assert_eq!(nodata.trim_end_matches('\0'), "-999");
        assert_eq!(dec.get_tag_u32(Tag::Compression).unwrap(), 8);
        match dec.read_image().unwrap() {
            DecodingResult::F32(v) => assert_eq!(v, data),
            other => panic!("not f32: {:?}", std::mem::discriminant(&other)),
        }
        let src = crate::io::stream::Source::open(&path).unwrap();
        assert_eq!(src.geo.as_ref(), Some(&geo));
        assert_eq!(src.bit_depth, 32);
    }

    #[test]
    fn tile_writer_accepts_unaligned_pieces_in_any_order() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.tif");
        let (w, h) = (61usize, 45usize);
        let data: Vec<f32> = (0..w * h).map(|i| i as f32).collect();
        // 8 px pieces into 16 px tiles, right to left: tiles wait for their other pieces.
        let pending = tiled_f32(&path, (w, h), (16, 32), 8, true, &data, None);
        assert!(pending > 0);
        assert_eq!(
            crate::data::raster::read_disparity(&path).unwrap().data,
            data
        );
        let mut wr =
            TileWriter::create(&path, w, h, (16, 16), SampleType::F32, None, None).unwrap();
        wr.put_f32(0, 0, 4, 4, &[0.0; 16]).unwrap();
        let err = wr.put_f32(2, 2, 4, 4, &[0.0; 16]).unwrap_err().to_string();
        assert!(err.contains("overlapping"), "{err}");
        assert!(
            wr.put_f32(60, 0, 2, 1, &[0.0; 2]).is_err(),
            "outside the image"
        );
        assert!(TileWriter::create(&path, w, h, (24, 16), SampleType::U8, None, None).is_err());
    }

    #[test]
    fn tiled_u8_mask_reads_back_with_the_image_crate() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.tif");
        let (w, h) = (70usize, 33usize);
        let data: Vec<u8> = (0..w * h).map(|i| (i * 7 % 251) as u8).collect();
        let mut wr =
            TileWriter::create(&path, w, h, (32, 16), SampleType::U8, None, Some(&geo())).unwrap();
        wr.put_u8(0, 0, w, h, &data).unwrap();
        assert_eq!(wr.pending_tiles(), 0);
        wr.finish().unwrap();
        let img = image::open(&path).unwrap().into_luma8();
        assert_eq!((img.width() as usize, img.height() as usize), (w, h));
        assert_eq!(img.into_raw(), data);
    }

    #[test]
    fn tiff_tile_rounds_to_sixteen_and_caps_at_the_image() {
        assert_eq!(tiff_tile(512, 8192), 512);
        assert_eq!(tiff_tile(8, 100), 16);
        assert_eq!(tiff_tile(8192, 150), 160);
        assert_eq!(tiff_tile(40, 97), 48);
    }
}
