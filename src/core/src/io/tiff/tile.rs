//! [`TileWriter`]: a single-band tiled TIFF written rectangles in any order, only unfinished
//! tiles in memory, deflated, with GeoTIFF tags and GDAL_NODATA, renamed into place when done.

use super::geo::GeoTags;
use super::layout::{common_entries, entry, long, SampleType, TiffFile};
use crate::error::{Error, Result};
use std::path::Path;
use tiff::tags::{Tag, Type};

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
            return Err(Error::Writer {
                path: path.to_path_buf(),
                reason: format!(
                    "TIFF tiles must be positive multiples of 16, not {tile_w}x{tile_h}"
                ),
            });
        }
        if u32::try_from(tile_w.max(tile_h)).is_err() {
            return Err(Error::Writer {
                path: path.to_path_buf(),
                reason: format!("tile {tile_w}x{tile_h} is too large"),
            });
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
            return Err(Error::Writer {
 path: self.file.path.to_path_buf(),
 reason: format!("a {w}x{h} rectangle of {n} {sample:?} samples at ({x0}, {y0}) does not fit a {}x{} {:?} image", self.width, self.height, self.sample),
 });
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
        Error::Writer {
            path: self.file.path.to_path_buf(),
            reason: format!("tile {idx} received overlapping pixels"),
        }
    }

    /// Writes the IFD, syncs, and renames the file into place; fails if any tile is incomplete.
    pub fn finish(self) -> Result<()> {
        if self.done != self.offsets.len() {
            return Err(Error::Writer {
                path: self.file.path.to_path_buf(),
                reason: format!(
                    "only {} of {} tiles were written",
                    self.done,
                    self.offsets.len()
                ),
            });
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
        entries.push(entry(
            Tag::TileWidth,
            Type::LONG,
            1,
            long(self.tile_w as u32),
        ));
        entries.push(entry(
            Tag::TileLength,
            Type::LONG,
            1,
            long(self.tile_h as u32),
        ));
        entries.push((Tag::TileOffsets.to_u16(), ty, n, offs));
        entries.push((Tag::TileByteCounts.to_u16(), ty, n, cnts));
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
    use crate::io::tiff::geo::sample_geo as geo;
    use std::fs::File;
    use tiff::decoder::{Decoder, DecodingResult};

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
        let back = crate::io::read::read_disparity(&path).unwrap();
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
        let src = crate::io::tiff::window::Source::open(&path).unwrap();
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
        assert_eq!(crate::io::read::read_disparity(&path).unwrap().data, data);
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
