//! The file layout shared by the streaming TIFF writers: header, chunk data as it is produced,
//! and the IFD at the end (its offset patched into the header), which is what makes one forward
//! pass possible. Files whose raw size could pass 3 GiB are written as BigTIFF, which GDAL and
//! QGIS read like classic TIFF.

use super::geo::{GeoTags, GeoValue, NODATA_TAG};
use crate::error::{Error, Result};
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use tiff::tags::{CompressionMethod, PhotometricInterpretation, PlanarConfiguration, Tag, Type};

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

/// One IFD entry: (tag, type, count, little-endian value bytes).
pub(crate) type Entry = (u16, u16, u64, Vec<u8>);

/// An entry from the `tiff` crate's tag and type definitions.
pub(crate) fn entry(tag: Tag, ty: Type, count: u64, bytes: Vec<u8>) -> Entry {
    (tag.to_u16(), ty.to_u16(), count, bytes)
}

/// One SHORT value.
pub(crate) fn short(v: u16) -> Vec<u8> {
    v.to_le_bytes().to_vec()
}

/// One LONG value.
pub(crate) fn long(v: u32) -> Vec<u8> {
    v.to_le_bytes().to_vec()
}

/// The open temporary file of a writer: position tracking, the final header patch and rename,
/// and removal of the temporary file when dropped unfinished.
pub(crate) struct TiffFile {
    /// The final path.
    pub(crate) path: PathBuf,
    tmp: PathBuf,
    out: Option<BufWriter<File>>,
    pos: u64,
    big: bool,
}

impl TiffFile {
    /// Creates the temporary sibling of `path` and writes the header; BigTIFF when the raw
    /// pixel bytes could pass 3 GiB, so that offsets fit.
    pub(crate) fn create(
        path: &Path,
        width: usize,
        height: usize,
        raw_bytes: u64,
    ) -> Result<TiffFile> {
        if width == 0 || height == 0 || u32::try_from(width.max(height)).is_err() {
            return Err(Error::Writer {
                path: path.to_path_buf(),
                reason: format!("bad output size {width}x{height}"),
            });
        }
        let tmp = crate::fsutil::begin(path)?;
        let file = match File::create(&tmp) {
            Ok(f) => f,
            Err(e) => {
                crate::fsutil::abandon(&tmp);
                return Err(Error::io(path, e));
            }
        };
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
        out.write_all(bytes).map_err(|e| Error::io(&self.path, e))?;
        self.pos += bytes.len() as u64;
        Ok(())
    }

    /// Deflates `raw` and appends it; returns (offset, byte count).
    pub(crate) fn write_chunk(&mut self, raw: &[u8]) -> Result<(u64, u64)> {
        use tiff::encoder::compression::{CompressionAlgorithm, Deflate, DeflateLevel};
        let mut packed = Vec::with_capacity(raw.len() / 2);
        Deflate::with_level(DeflateLevel::Fast)
            .write_to(&mut packed, raw)
            .map_err(|e| Error::io(&self.path, e))?;
        let at = self.pos;
        self.write(&packed)?;
        // Keep the next offset word aligned, as TIFF readers prefer.
        if self.pos % 2 == 1 {
            self.write(&[0])?;
        }
        Ok((at, packed.len() as u64))
    }

    /// The offsets (or byte counts) array as LONG or LONG8 values.
    pub(crate) fn offsets(&self, v: &[u64]) -> (u16, Vec<u8>) {
        if self.big {
            (
                Type::LONG8.to_u16(),
                v.iter().flat_map(|o| o.to_le_bytes()).collect(),
            )
        } else {
            (
                Type::LONG.to_u16(),
                v.iter().flat_map(|o| (*o as u32).to_le_bytes()).collect(),
            )
        }
    }

    /// Writes the IFD, patches its offset into the header, syncs and renames into place.
    pub(crate) fn finish(mut self, entries: Vec<Entry>) -> Result<()> {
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
        patch(&mut out).map_err(|e| Error::io(&self.path, e))?;
        drop(out);
        crate::fsutil::finish(&self.tmp, &self.path).map_err(|e| Error::io(&self.path, e))?;
        self.tmp = PathBuf::new();
        Ok(())
    }
}

impl Drop for TiffFile {
    fn drop(&mut self) {
        if !self.tmp.as_os_str().is_empty() {
            self.out.take();
            crate::fsutil::abandon(&self.tmp);
        }
    }
}

/// The tags every output carries: size, sample layout, deflate, GeoTIFF and GDAL_NODATA.
pub(crate) fn common_entries(
    width: usize,
    height: usize,
    sample: SampleType,
    geo: Option<&GeoTags>,
    nodata: Option<&str>,
) -> Vec<Entry> {
    let format = match sample {
        SampleType::F32 => 3,
        SampleType::U8 => 1,
    };
    let mut entries: Vec<Entry> = vec![
        entry(Tag::ImageWidth, Type::LONG, 1, long(width as u32)),
        entry(Tag::ImageLength, Type::LONG, 1, long(height as u32)),
        entry(
            Tag::BitsPerSample,
            Type::SHORT,
            1,
            short((sample.bytes() * 8) as u16),
        ),
        entry(
            Tag::Compression,
            Type::SHORT,
            1,
            short(CompressionMethod::Deflate.to_u16()),
        ),
        entry(
            Tag::PhotometricInterpretation,
            Type::SHORT,
            1,
            short(PhotometricInterpretation::BlackIsZero.to_u16()),
        ),
        entry(Tag::SamplesPerPixel, Type::SHORT, 1, short(1)),
        entry(
            Tag::PlanarConfiguration,
            Type::SHORT,
            1,
            short(PlanarConfiguration::Chunky.to_u16()),
        ),
        entry(Tag::SampleFormat, Type::SHORT, 1, short(format)),
    ];
    if let Some(g) = geo {
        entries.extend(g.entries().into_iter().map(|(tag, v)| geo_entry(tag, v)));
    }
    if let Some(s) = nodata {
        entries.push(ascii(NODATA_TAG, s));
    }
    entries
}

fn geo_entry(tag: Tag, value: GeoValue<'_>) -> Entry {
    match value {
        GeoValue::Doubles(v) => {
            let b: Vec<u8> = v.iter().flat_map(|d| d.to_le_bytes()).collect();
            entry(tag, Type::DOUBLE, v.len() as u64, b)
        }
        GeoValue::Shorts(v) => {
            let b: Vec<u8> = v.iter().flat_map(|s| s.to_le_bytes()).collect();
            entry(tag, Type::SHORT, v.len() as u64, b)
        }
        GeoValue::Ascii(s) => ascii(tag, s),
    }
}

/// An ASCII entry with its one terminating NUL.
fn ascii(tag: Tag, s: &str) -> Entry {
    let mut b = s.as_bytes().to_vec();
    b.push(0);
    entry(tag, Type::ASCII, b.len() as u64, b)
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
