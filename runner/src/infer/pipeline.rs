//! The band loop of `infer`: every band of tile rows is run tile by tile (and, for the right
//! view's disparity, once more on the mirrored pair), and each finished tile goes straight into
//! the tiled outputs and the preview.
//!
//! Two things grow with the scene width, and only when asked for: with a right disparity or an
//! LR mask, the left and right disparity of the current band are held at full width (two f32
//! buffers of tile x width), because the consistency check follows each pixel's match anywhere
//! along its row; and a striped input TIFF is decoded one full-width strip at a time (see
//! [`Source`]).

use super::job::Job;
use super::plan::{run_band, Flipped, Interior, Plan, TileOut};
use super::thumb::Thumb;
use crate::error::Result;
use crate::ort::ViewStats;
use crate::post::lr_check;
use cbem_core::contract::{sanitize, INVALID_DISP, NODATA_TEXT};
use cbem_core::io::tiff::GeoTags;
use cbem_core::io::tiff::{tiff_tile, SampleType, Source, TileWriter};
use cbem_core::plane::Plane;
use indicatif::ProgressBar;
use std::path::Path;

/// Where one output goes: a tiled TIFF being written, or a plane in memory (the binding's
/// arrays). Both receive the same tiles, so an in-memory run returns the numbers a file run
/// writes.
pub enum Sink {
    /// A tiled TIFF, moved into place by [`Outputs::finish`].
    File(Box<TileWriter>),
    /// A full-size plane.
    Memory(Plane),
}

impl Sink {
    fn put_f32(&mut self, x0: usize, y0: usize, w: usize, rows: usize, data: &[f32]) -> Result<()> {
        match self {
            Sink::File(t) => t.put_f32(x0, y0, w, rows, data)?,
            Sink::Memory(p) => {
                let pw = p.width;
                for (k, row) in data.chunks_exact(w).take(rows).enumerate() {
                    let at = (y0 + k) * pw + x0;
                    p.data[at..at + w].copy_from_slice(row);
                }
            }
        }
        Ok(())
    }

    fn put_u8(&mut self, x0: usize, y0: usize, w: usize, rows: usize, data: &[u8]) -> Result<()> {
        match self {
            Sink::File(t) => Ok(t.put_u8(x0, y0, w, rows, data)?),
            Sink::Memory(_) => {
                let as_f32: Vec<f32> = data.iter().map(|&v| f32::from(v)).collect();
                self.put_f32(x0, y0, w, rows, &as_f32)
            }
        }
    }

    fn finish(self) -> Result<Option<Plane>> {
        match self {
            Sink::File(t) => {
                t.finish()?;
                Ok(None)
            }
            Sink::Memory(p) => Ok(Some(p)),
        }
    }
}

/// Every output of one run; dropped before [`Outputs::finish`], all temporary files are removed.
pub struct Outputs {
    disp: Sink,
    score: Option<Sink>,
    right: Option<Sink>,
    mask: Option<Sink>,
}

impl Outputs {
    /// Creates the job's outputs for a `w` x `h` scene, one TIFF tile per processing tile
    /// (rounded up to the multiple of 16 TIFF requires), with the left view's GeoTIFF tags (the
    /// right view's on the right disparity).
    pub fn create(
        job: &Job,
        (w, h): (usize, usize),
        plan: &Plan,
        geo: (Option<&GeoTags>, Option<&GeoTags>),
    ) -> Result<Self> {
        let tiles = (tiff_tile(plan.tile, w), tiff_tile(plan.tile, h));
        let f32_out = |p: &Path, geo| {
            TileWriter::create(p, w, h, tiles, SampleType::F32, Some(NODATA_TEXT), geo)
                .map(|t| Sink::File(Box::new(t)))
        };
        Ok(Outputs {
            disp: f32_out(&job.out, geo.0)?,
            score: job
                .score
                .as_deref()
                .map(|p| f32_out(p, geo.0))
                .transpose()?,
            right: job
                .right_out
                .as_deref()
                .map(|p| f32_out(p, geo.1))
                .transpose()?,
            mask: job
                .lr_mask
                .as_deref()
                .map(|p| TileWriter::create(p, w, h, tiles, SampleType::U8, None, geo.0))
                .transpose()?
                .map(|t| Sink::File(Box::new(t))),
        })
    }

    /// A disparity and a score plane of `w` x `h` in memory.
    pub fn memory((w, h): (usize, usize)) -> Self {
        let plane = || Sink::Memory(Plane::new(w, h, vec![INVALID_DISP; w * h]));
        Outputs {
            disp: plane(),
            score: Some(plane()),
            right: None,
            mask: None,
        }
    }

    /// Finishes every file (moving it into place); returns the disparity and score planes of an
    /// in-memory run.
    pub fn finish(self) -> Result<(Option<Plane>, Option<Plane>)> {
        let Outputs {
            disp,
            score,
            right,
            mask,
        } = self;
        let disp = disp.finish()?;
        let score = score.map(Sink::finish).transpose()?.flatten();
        for s in [right, mask].into_iter().flatten() {
            s.finish()?;
        }
        Ok((disp, score))
    }
}

/// What the band loop counted.
#[derive(Debug, Default)]
pub struct Tally {
    /// Pixels written as invalid because the model gave a non-finite value.
    pub invalid: usize,
    /// LR-consistent pixels (with an LR mask).
    pub consistent: usize,
    /// Smallest and largest valid disparity.
    pub minmax: Option<(f32, f32)>,
}

/// How the bands are run.
pub struct Bands<'a> {
    /// The tiling.
    pub plan: &'a Plan,
    /// Whole pixels the right view is shifted by (see [`super::job::resolve_range`]).
    pub shift: i64,
    /// Whether the right view's disparity is needed too.
    pub two_way: bool,
    /// Whole-scene (left, right) statistics fed to the graph, if any.
    pub stats: Option<(ViewStats, ViewStats)>,
}

/// The sinks of the band loop.
pub struct Sinks<'a> {
    /// The output files.
    pub outs: &'a mut Outputs,
    /// The preview being gathered.
    pub thumb: &'a mut Thumb,
    /// Ticked once per tile run.
    pub bar: &'a ProgressBar,
}

/// Runs `model` over every band of `b.plan` and hands the results to `sinks`. `model` gets the
/// tile windows of both views, the statistics to feed and where the interior lies.
pub fn run_bands<M>(
    b: &Bands,
    left: &mut Source,
    right: &mut Source,
    sinks: Sinks,
    mut model: M,
) -> Result<Tally>
where
    M: FnMut(&Plane, &Plane, Option<(ViewStats, ViewStats)>, Interior) -> Result<(Plane, Plane)>,
{
    let Sinks { outs, thumb, bar } = sinks;
    let w = b.plan.width;
    // Flipping changes neither statistic, so the mirrored pass gets the same values swapped.
    let flipped_stats = b.stats.map(|(l, r)| (r, l));
    let mut tally = Tally::default();
    // Full-width disparity of the current band, left and right reference, for the LR check.
    let (mut band_l, mut band_r): (Vec<f32>, Vec<f32>) = (Vec::new(), Vec::new());
    for (y0, y1) in b.plan.rows() {
        let rows = y1 - y0;
        if b.two_way {
            band_l = vec![INVALID_DISP; w * rows];
            band_r = vec![INVALID_DISP; w * rows];
        }
        run_band(
            b.plan,
            left,
            right,
            (y0, y1),
            b.shift,
            |l: &Plane, r: &Plane, i| model(l, r, b.stats, i),
            |t: TileOut| {
                bar.inc(1);
                let band = b.two_way.then_some((band_l.as_mut_slice(), w));
                left_tile(t, outs, thumb, &mut tally, band)
            },
        )?;
        if b.two_way {
            // The right view as reference is the mirrored problem: flip both views, swap them,
            // and the model's answer, flipped back, is the right view's disparity with the left
            // view's sign (x_l = x_r + d); the same shift applies because matched pixels have the
            // same disparity from either side.
            run_band(
                b.plan,
                &mut Flipped(right),
                &mut Flipped(left),
                (y0, y1),
                b.shift,
                |l: &Plane, r: &Plane, i| model(l, r, flipped_stats, i),
                |t: TileOut| {
                    bar.inc(1);
                    right_tile(t, &mut band_r, w);
                    Ok(())
                },
            )?;
            tally.consistent += finish_band(outs, y0, w, &band_l, &mut band_r)?;
        }
    }
    Ok(tally)
}

/// One finished tile of the left view: sanitised, counted, written, and kept in `band` (the
/// full-width band buffer and its width) for the LR check.
fn left_tile(
    mut t: TileOut,
    outs: &mut Outputs,
    thumb: &mut Thumb,
    tally: &mut Tally,
    band: Option<(&mut [f32], usize)>,
) -> Result<()> {
    let ((x0, x1), (y0, y1)) = (t.cols, t.rows);
    let (tw, rows) = (x1 - x0, y1 - y0);
    tally.invalid += sanitize(&mut t.disp.data);
    for &v in &t.disp.data {
        if v != INVALID_DISP {
            tally.minmax = Some(
                tally
                    .minmax
                    .map_or((v, v), |(lo, hi)| (lo.min(v), hi.max(v))),
            );
        }
    }
    outs.disp.put_f32(x0, y0, tw, rows, &t.disp.data)?;
    if let Some(o) = outs.score.as_mut() {
        o.put_f32(x0, y0, tw, rows, &t.sigma.data)?;
    }
    thumb.add(t.cols, t.rows, &t.disp, &t.sigma);
    if let Some((band, w)) = band {
        for (k, row) in t.disp.data.chunks_exact(tw).enumerate() {
            band[k * w + x0..k * w + x1].copy_from_slice(row);
        }
    }
    Ok(())
}

/// One finished tile of the mirrored pass, flipped back into the right view's band.
fn right_tile(mut t: TileOut, band_r: &mut [f32], w: usize) {
    sanitize(&mut t.disp.data);
    let (x0, x1) = t.cols;
    let tw = x1 - x0;
    // Flipped columns [x0, x1) are the original columns [w - x1, w - x0).
    let a = w - x1;
    for (k, row) in t.disp.data.chunks_exact(tw).enumerate() {
        let dst = &mut band_r[k * w + a..k * w + a + tw];
        for (d, v) in dst.iter_mut().zip(row.iter().rev()) {
            *d = *v;
        }
    }
}

/// Writes the LR mask and the right disparity of the band starting at row `y0`; returns the
/// band's LR-consistent pixels.
fn finish_band(
    outs: &mut Outputs,
    y0: usize,
    w: usize,
    band_l: &[f32],
    band_r: &mut [f32],
) -> Result<usize> {
    let rows = band_l.len() / w;
    let mut consistent = 0;
    if let Some(m) = outs.mask.as_mut() {
        let mask = lr_check(band_l, band_r, w);
        consistent = mask.iter().filter(|&&v| v == 1).count();
        m.put_u8(0, y0, w, rows, &mask)?;
    }
    if let Some(o) = outs.right.as_mut() {
        // Written in docs/DESIGN.md §2's convention for the right view (its pixel x matches the
        // left pixel x - d), hence the opposite sign of the left disparity.
        for v in band_r.iter_mut() {
            if *v != INVALID_DISP {
                *v = -*v;
            }
        }
        o.put_f32(0, y0, w, rows, band_r)?;
    }
    Ok(consistent)
}
