//! [`StripWriter`]: a single-band TIFF written rows in order, one strip in memory, deflated,
//! with GeoTIFF tags and GDAL_NODATA, written to a temporary sibling and renamed into place.

use super::geo::GeoTags;
use super::layout::{common_entries, entry, long, SampleType, TiffFile};
use crate::error::{Error, Result};
use std::path::Path;
use tiff::tags::{Tag, Type};

/// Raw strip bytes above which the strip is kept around 256 KiB: small enough that a strip of a
/// 40 000-pixel-wide scene is a few rows, big enough that deflate has context.
const STRIP_BYTES: usize = 256 * 1024;

/// A single-band TIFF written strip by strip; dropped unfinished (an error anywhere), it deletes
/// its temporary file, so a failed run never leaves a partial output under the final name.
///
/// Rows are pushed in order in any grouping; full strips are deflated and written at once, so
/// memory is one strip (a few rows of the full width). `infer` writes [`TileWriter`](super::tile::TileWriter)s instead,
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
            return Err(Error::Writer {
                path: self.file.path.to_path_buf(),
                reason: format!(
                    "{samples} samples do not continue a {}x{} image at row {}",
                    self.width, self.height, self.rows_done
                ),
            });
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
            return Err(Error::Writer {
                path: self.file.path.to_path_buf(),
                reason: format!(
                    "only {} of {} rows were written",
                    self.rows_done, self.height
                ),
            });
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
        entries.push((Tag::StripOffsets.to_u16(), ty, n, offs));
        entries.push(entry(
            Tag::RowsPerStrip,
            Type::LONG,
            1,
            long(self.rows_per_strip as u32),
        ));
        entries.push((Tag::StripByteCounts.to_u16(), ty, n, cnts));
        self.file.finish(entries)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::tiff::geo::sample_geo as geo;
    use crate::io::tiff::tile::TileWriter;
    use std::fs::File;
    use tiff::decoder::Decoder;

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
        let back = crate::io::read::read_disparity(&path).unwrap();
        assert_eq!((back.width, back.height), (w, h));
        assert_eq!(back.data, data);
        let raster_geo = crate::io::tiff::window::Source::open(&path).unwrap().geo;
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
}
