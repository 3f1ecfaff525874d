//! The chunks (strips or tiles) of a TIFF view, decoded on demand into intensity and kept only
//! while the windows of a sweep overlap them (see [`super::window::Source`]).

use crate::contract::{full_scale, INTENSITY_BANDS};
use crate::error::{Error, Result};
use crate::mask::Mask;
use crate::plane::Plane;
use std::fs::File;
use std::io::BufReader;
use std::path::Path;
use tiff::decoder::{ChunkType, Decoder, DecodingResult};
use tiff::tags::Tag;

/// Columns kept on either side of a window from a decoded strip, so that the next windows of a
/// left-to-right (or right-to-left) sweep find their columns without decoding the strip again.
pub const STRIP_LOOKAHEAD: usize = 1024;

/// The largest decoded chunk (as f32 samples) the streaming reader accepts: the `tiff`
/// decoder's default buffer limit (256 MiB), which real strips and tiles are far below.
const MAX_CHUNK_BYTES: u64 = 256 << 20;

pub(crate) fn tiff_err(path: &Path, e: tiff::TiffError) -> Error {
    Error::tiff_decode(path, e, "a TIFF chunk exceeds the decoding limit")
}

/// The view's fixed facts that decoding needs, passed to avoid borrowing the whole `Source`.
#[derive(Clone, Copy)]
pub(crate) struct Facts<'a> {
    pub(crate) path: &'a Path,
    pub(crate) w: usize,
    pub(crate) h: usize,
    pub(crate) bands: usize,
    pub(crate) bits: u8,
    pub(crate) mask: Mask,
}

/// The chunk offsets and byte counts of the decoder's image (strips or tiles).
pub(crate) fn chunk_table<R: std::io::Read + std::io::Seek>(
    path: &Path,
    dec: &mut Decoder<R>,
) -> Result<(Vec<u64>, Vec<u64>)> {
    let (offsets_tag, counts_tag) = match dec.get_chunk_type() {
        ChunkType::Strip => (Tag::StripOffsets, Tag::StripByteCounts),
        ChunkType::Tile => (Tag::TileOffsets, Tag::TileByteCounts),
    };
    let mut read = |tag| {
        dec.find_tag_unsigned_vec::<u64>(tag)
            .map_err(|e| tiff_err(path, e))
            .map(Option::unwrap_or_default)
    };
    Ok((read(offsets_tag)?, read(counts_tag)?))
}

/// Every chunk must hold bytes, start after the 8-byte header and end inside the file: a count
/// of 0 (a sparse or broken file) or an offset of 0 (which would decode the header as pixels)
/// is refused with the chunk's number rather than read as zeros or garbage.
pub(crate) fn check_chunk_table(
    path: &Path,
    offsets: &[u64],
    counts: &[u64],
    file_len: u64,
) -> Result<()> {
    for (i, (&o, &c)) in offsets.iter().zip(counts).enumerate() {
        let problem = if c == 0 {
            format!("chunk {i} has a byte count of 0 (a sparse or damaged TIFF)")
        } else if o < 8 {
            format!("chunk {i} starts at byte {o}, inside the TIFF header")
        } else if o.saturating_add(c) > file_len {
            format!(
                "truncated file: chunk {i} ends at byte {} but the file has {file_len}",
                o.saturating_add(c)
            )
        } else {
            continue;
        };
        return Err(Error::decode(path, problem));
    }
    Ok(())
}

/// The decoder of a TIFF view and the chunk parts the last window used.
pub(crate) struct TiffChunks {
    pub(crate) dec: Decoder<BufReader<File>>,
    chunk_w: usize,
    pub(crate) chunk_h: usize,
    pub(crate) across: usize,
    planar: bool,
    chunks_per_plane: usize,
    /// Decoded chunk parts that overlap the last window.
    pub(crate) cache: Vec<Cached>,
}

/// Intensity of columns [x0, x1) and rows [y0, y1) of chunk (cx, cy), in image coordinates.
pub(crate) struct Cached {
    cx: usize,
    cy: usize,
    pub(crate) x0: usize,
    pub(crate) x1: usize,
    pub(crate) y0: usize,
    pub(crate) y1: usize,
    pub(crate) data: Vec<f32>,
}

impl TiffChunks {
    /// Reads the chunk layout and checks that it matches the image and that every chunk lies
    /// inside the file's `file_len` bytes.
    pub(crate) fn new(
        path: &Path,
        mut dec: Decoder<BufReader<File>>,
        (width, height): (usize, usize),
        bands: usize,
        planar: bool,
        file_len: u64,
    ) -> Result<TiffChunks> {
        let (offsets, counts) = chunk_table(path, &mut dec)?;
        let (cw, ch) = dec.chunk_dimensions();
        let (chunk_w, chunk_h) = (cw as usize, ch as usize);
        if chunk_w == 0 || chunk_h == 0 {
            return Err(Error::decode(path, "zero chunk size"));
        }
        // The decoded chunk and its intensity buffer are allocated before decoding: a chunk
        // larger than the decoder's own buffer limit would end in an allocation abort instead of
        // the decoder's error (a mutated RowsPerStrip or width does that).
        let rows = chunk_h.min(height.max(1));
        let chunk_bytes = (chunk_w as u64)
            .saturating_mul(rows as u64)
            .saturating_mul(bands.max(1) as u64)
            .saturating_mul(4);
        if chunk_bytes > MAX_CHUNK_BYTES {
            return Err(Error::decode(
                path,
                format!(
                    "a chunk of {chunk_w} x {rows} pixels exceeds the decoding limit of {} MiB",
                    MAX_CHUNK_BYTES >> 20
                ),
            ));
        }
        let across = width.div_ceil(chunk_w);
        let chunks_per_plane = across * height.div_ceil(chunk_h);
        let want = chunks_per_plane * if planar { bands } else { 1 };
        if offsets.len() != want || counts.len() != want {
            return Err(Error::decode(
                path,
                format!(
                    "{} chunk offsets and {} byte counts, the layout needs {want}",
                    offsets.len(),
                    counts.len()
                ),
            ));
        }
        check_chunk_table(path, &offsets, &counts, file_len)?;
        Ok(TiffChunks {
            dec,
            chunk_w,
            chunk_h,
            across,
            planar,
            chunks_per_plane,
            cache: Vec::new(),
        })
    }

    pub(crate) fn window(
        &mut self,
        f: Facts<'_>,
        x0: usize,
        x1: usize,
        y0: usize,
        y1: usize,
    ) -> Result<Plane> {
        let (cw, ch) = (self.chunk_w, self.chunk_h);
        // The columns of chunk cx this window needs.
        let need = |cx: usize| (x0.max(cx * cw), x1.min((cx + 1) * cw));
        self.cache.retain(|c| {
            let (a, b) = need(c.cx);
            c.y0 < y1 && y0 < c.y1 && a < b && c.x0 <= a && b <= c.x1
        });
        let (ww, wh) = (x1 - x0, y1 - y0);
        let mut out = vec![0.0f32; ww * wh];
        for cy in y0 / ch..=(y1 - 1) / ch {
            for cx in x0 / cw..=(x1 - 1) / cw {
                let slot = match self.cache.iter().position(|c| c.cx == cx && c.cy == cy) {
                    Some(s) => s,
                    None => {
                        let keep = (
                            x0.saturating_sub(STRIP_LOOKAHEAD),
                            (x1 + STRIP_LOOKAHEAD).min(f.w),
                        );
                        let c = self.decode_chunk(f, cx, cy, keep)?;
                        self.cache.push(c);
                        self.cache.len() - 1
                    }
                };
                let c = &self.cache[slot];
                let (a, b) = need(cx);
                let cwid = c.x1 - c.x0;
                for y in y0.max(c.y0)..y1.min(c.y1) {
                    let src = (y - c.y0) * cwid + (a - c.x0);
                    let dst = (y - y0) * ww + (a - x0);
                    out[dst..dst + (b - a)].copy_from_slice(&c.data[src..src + (b - a)]);
                }
            }
        }
        Ok(Plane {
            width: ww,
            height: wh,
            data: out,
        })
    }

    /// Decodes chunk (cx, cy) (a strip, or a tile) into intensity, keeping only the columns in
    /// `keep` (clipped to the chunk); pixels the view's mask flags become NaN.
    pub(crate) fn decode_chunk(
        &mut self,
        f: Facts<'_>,
        cx: usize,
        cy: usize,
        keep: (usize, usize),
    ) -> Result<Cached> {
        let path = f.path;
        let cx0 = cx * self.chunk_w;
        let y0 = cy * self.chunk_h;
        let nrows = self.chunk_h.min(f.h - y0);
        let (k0, k1) = (keep.0.max(cx0), keep.1.min(cx0 + self.chunk_w).min(f.w));
        if k0 >= k1 {
            return Err(Error::ChunkColumns {
                cx,
                cy,
                x0: keep.0,
                x1: keep.1,
            });
        }
        let cols = k1 - k0;
        let used = f.bands.min(INTENSITY_BANDS);
        let scale = full_scale(f.bits);
        let mut acc = Acc::new(nrows * cols, f.mask, used);
        // a planar alpha band is one more plane to read
        let alpha_plane = f.mask.alpha.filter(|_| self.planar);
        let planes = if self.planar {
            used + usize::from(alpha_plane.is_some())
        } else {
            1
        };
        for p in 0..planes {
            let plane = if p < used || !self.planar {
                p
            } else {
                alpha_plane.unwrap_or(p)
            };
            let role = match (self.planar, p < used) {
                (false, _) => Role::Chunky {
                    spp: f.bands,
                    take: used,
                    alpha: f.mask.alpha,
                },
                (true, true) => Role::Band,
                (true, false) => Role::Alpha,
            };
            let idx = plane * self.chunks_per_plane + cy * self.across + cx;
            let idx32 = u32::try_from(idx).map_err(|_| Error::decode(path, "too many chunks"))?;
            let (dw, dh) = self
                .dec
                .image_chunk_data_dims(idx32)
                .map_err(|e| tiff_err(path, e))?;
            let data = self.dec.read_chunk(idx32).map_err(|e| tiff_err(path, e))?;
            // The decoder strips tile padding: rows are `dw` pixels apart.
            let g = Grid {
                cols,
                rows: dh.min(nrows),
                dw,
                c: (k0 - cx0, (k1 - cx0).min(dw)),
            };
            let short = || {
                Error::decode(
                    path,
                    format!("chunk {idx} decoded short or with an unexpected sample type"),
                )
            };
            match &data {
                DecodingResult::U8(v) => acc.add(v, f32::from, g, role),
                DecodingResult::U16(v) => acc.add(v, f32::from, g, role),
                DecodingResult::F32(v) => acc.add(v, |s| s, g, role),
                _ => None,
            }
            .ok_or_else(short)?;
        }
        Ok(Cached {
            cx,
            cy,
            x0: k0,
            x1: k1,
            y0,
            y1: y0 + nrows,
            data: acc.finish(1.0 / (scale * used as f32)),
        })
    }
}

/// Where a decoded chunk's kept pixels lie: `cols` kept columns a row, `rows` rows of `dw`
/// pixels, columns [c.0, c.1) of the chunk kept.
#[derive(Clone, Copy)]
struct Grid {
    cols: usize,
    rows: usize,
    dw: usize,
    c: (usize, usize),
}

/// What the samples of one decoded chunk are.
#[derive(Clone, Copy)]
enum Role {
    /// Interleaved pixels of `spp` samples: the first `take` are intensity bands, `alpha` (if
    /// any) the alpha sample.
    Chunky {
        spp: usize,
        take: usize,
        alpha: Option<usize>,
    },
    /// One intensity band of a planar TIFF.
    Band,
    /// The alpha band of a planar TIFF.
    Alpha,
}

/// A chunk's intensity sums and mask evidence, gathered band by band.
struct Acc {
    sum: Vec<f32>,
    mask: Mask,
    used: usize,
    /// Per pixel, how many bands equal the no-data value (only with a no-data value).
    hits: Vec<u8>,
    /// Per pixel, whether its alpha is 0 (only with an alpha band).
    clear: Vec<bool>,
}

impl Acc {
    fn new(n: usize, mask: Mask, used: usize) -> Acc {
        Acc {
            sum: vec![0.0; n],
            mask,
            used,
            hits: if mask.nodata.is_some() {
                vec![0; n]
            } else {
                Vec::new()
            },
            clear: if mask.alpha.is_some() {
                vec![false; n]
            } else {
                Vec::new()
            },
        }
    }

    /// Adds the samples of a decoded chunk in `role`. `None` if the chunk is shorter than its
    /// dimensions say.
    fn add<T: Copy>(
        &mut self,
        v: &[T],
        conv: impl Fn(T) -> f32,
        g: Grid,
        role: Role,
    ) -> Option<()> {
        let spp = match role {
            Role::Chunky { spp, .. } => spp,
            Role::Band | Role::Alpha => 1,
        };
        let nd = self.mask.nodata.is_some();
        for yy in 0..g.rows {
            for xx in g.c.0..g.c.1 {
                let base = (yy * g.dw + xx) * spp;
                let px = v.get(base..base + spp)?;
                let i = yy * g.cols + xx - g.c.0;
                match role {
                    Role::Chunky { take, alpha, .. } => {
                        let mut s = 0.0f32;
                        let mut hit = 0u8;
                        for &b in &px[..take] {
                            let x = conv(b);
                            s += x;
                            hit += u8::from(nd && self.mask.is_nodata(x));
                        }
                        self.sum[i] += s;
                        if nd {
                            self.hits[i] += hit;
                        }
                        if let Some(a) = alpha {
                            self.clear[i] |= conv(*px.get(a)?) == 0.0;
                        }
                    }
                    Role::Band => {
                        let x = conv(px[0]);
                        self.sum[i] += x;
                        if nd && self.mask.is_nodata(x) {
                            self.hits[i] += 1;
                        }
                    }
                    Role::Alpha => self.clear[i] |= conv(px[0]) == 0.0,
                }
            }
        }
        Some(())
    }

    /// The intensity: sums times `inv`, NaN where the mask flags the pixel.
    fn finish(mut self, inv: f32) -> Vec<f32> {
        for v in &mut self.sum {
            *v *= inv;
        }
        if !self.hits.is_empty() {
            for (v, &h) in self.sum.iter_mut().zip(&self.hits) {
                if usize::from(h) == self.used {
                    *v = f32::NAN;
                }
            }
        }
        for (v, &c) in self.sum.iter_mut().zip(&self.clear) {
            if c {
                *v = f32::NAN;
            }
        }
        self.sum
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
