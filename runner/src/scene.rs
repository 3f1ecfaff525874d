//! `cbem-run infer`: tiled, streaming inference over a scene of any size.
//!
//! Memory is bounded by the tile size, not by the scene: every tile reads only its own window of
//! both views (its interior plus the context margin, widened by the disparity search; see
//! [`crate::tiling`]), decoding just the input chunks under that window, and its outputs go
//! straight into tiled TIFFs whose tiles are the processing tiles, written as each tile finishes.
//! The preview is subsampled to at most [`PREVIEW_MAX`] pixels on its long side, so its buffer
//! is bounded too.
//!
//! Two things still grow with the scene width, and only when asked for: with `--right-out` or
//! `--lr-mask`, the left and right disparity of the current band of tile rows are held at full
//! width (two f32 buffers of tile x width), because the consistency check follows each pixel's
//! match anywhere along its row; and a striped input TIFF is decoded one full-width strip at a
//! time (see [`Source`]). Tiled inputs and the default outputs have no width dependence.

use crate::error::{Error, Result};
use crate::model::{Engine, ViewStats};
use crate::tiling::{run_band, Flipped, Plan, TileOut};
use crate::{ortlib, preview};
use cbem_core::data::raster::Plane;
use cbem_core::io::stream::{tiff_tile, SampleType, Source, TileWriter};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Disparity written where there is no usable value (SPEC §2).
pub const INVALID: f32 = cbem_core::data::raster::INVALID_DISP;

/// The GDAL_NODATA value of every float output, as GDAL writes it.
pub const NODATA: &str = cbem_core::contract::NODATA_TEXT;

/// Default interior tile side. 512 keeps a tile's graph run within a few hundred MB for the tiny
/// and default models while the margin overhead stays moderate.
pub const DEFAULT_TILE: usize = 512;

/// Default context margin. Measured on the tiny model (`cbem-run dev receptive`): a one-pixel
/// perturbation changes the output by more than 1e-3 px up to about 60 px away; the default is
/// twice that rounded up to a multiple of 32, because the graph pads to multiples of 32 and
/// stage 1 works at 1/8 resolution.
pub const DEFAULT_MARGIN: usize = 128;

/// Longest side of the preview PNG; larger scenes are subsampled by an integer factor so the
/// preview costs the same memory for every scene.
pub const PREVIEW_MAX: usize = 2048;

/// When `infer` feeds whole-scene statistics to the graph's optional stats inputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum SceneStats {
    /// When the scene runs as more than one tile (whole-image runs stay as they always were).
    #[default]
    Auto,
    /// Always, also for a single tile.
    Always,
    /// Never: every tile is standardised by its own statistics.
    Never,
}

/// What `infer` is asked to do (the CLI's arguments, resolved).
#[derive(Debug, Clone)]
pub struct Job {
    /// Model folder.
    pub model: PathBuf,
    /// Left view.
    pub left: PathBuf,
    /// Right view.
    pub right: PathBuf,
    /// Disparity output.
    pub out: PathBuf,
    /// Error-score output: CBEM's probability of an error > 1 px when the model has a CBEM graph,
    /// else the model's sigma in pixels.
    pub score: Option<PathBuf>,
    /// Right-view disparity output.
    pub right_out: Option<PathBuf>,
    /// Left-right consistency mask output.
    pub lr_mask: Option<PathBuf>,
    /// Colour preview output.
    pub preview: Option<PathBuf>,
    /// Requested search range; `None` takes the model's.
    pub range: (Option<f32>, Option<f32>),
    /// Interior tile side; 0 for one tile over the whole scene.
    pub tile: usize,
    /// Context margin.
    pub margin: usize,
    /// When to standardise tiles by whole-scene statistics.
    pub scene_stats: SceneStats,
    /// Edge-aware post-filter of each tile's disparity (radius 0: none). It runs on the tile
    /// with its context margin, so tiles agree with a whole-image run when the margin is at
    /// least the radius.
    pub post: crate::postfilter::WeightedMedian,
    /// Input scales the core runs at, fused per tile (see [`crate::fusion`]).
    pub scales: crate::fusion::ScaleChoice,
    /// Show a progress bar on stderr (only drawn when stderr is a terminal).
    pub progress: bool,
}

/// Timings of one `infer` run, in milliseconds.
#[derive(Debug, Serialize)]
pub struct InferTimings {
    /// Opening and validating both views (a full streaming pass over each).
    pub read_ms: f64,
    /// Loading onnxruntime and building the session.
    pub load_ms: f64,
    /// Tiled inference including band reads and output writes.
    pub infer_ms: f64,
    /// Finishing the outputs and writing the preview.
    pub write_ms: f64,
}

/// What `infer` did, for the text or JSON report.
#[derive(Debug, Serialize)]
pub struct InferReport {
    /// Model folder used.
    pub model: PathBuf,
    /// onnxruntime library used.
    pub ort_lib: PathBuf,
    /// Intra-op threads.
    pub threads: usize,
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// Disparity TIFF written.
    pub out: PathBuf,
    /// Score TIFF written, if any.
    pub score: Option<PathBuf>,
    /// Right disparity TIFF written, if any.
    pub right_out: Option<PathBuf>,
    /// LR mask written, if any.
    pub lr_mask: Option<PathBuf>,
    /// Preview PNG written, if any.
    pub preview: Option<PathBuf>,
    /// Searched range [min, max).
    pub range: (f32, f32),
    /// The model's native range.
    pub model_range: (f32, f32),
    /// Pixels the right view was shifted by to search `range` with the model's range.
    pub shift: i64,
    /// Interior tile side.
    pub tile: usize,
    /// Context margin.
    pub margin: usize,
    /// The post-filter applied to the disparity (None: none).
    pub post_filter: Option<crate::postfilter::WeightedMedian>,
    /// Input scales the core ran at (the base first).
    pub scales: Vec<usize>,
    /// Tile runs on which a scale beyond the base was used.
    pub fused_tiles: usize,
    /// Graph runs (twice the tile count with a right disparity or LR mask).
    pub tiles: usize,
    /// Whole-scene (left, right) statistics fed to the graph, if any.
    pub scene_stats: Option<(ViewStats, ViewStats)>,
    /// Pixels written as -999 because the model gave a non-finite value.
    pub invalid_pixels: usize,
    /// Fraction of LR-consistent pixels, with `--lr-mask`.
    pub lr_consistent: Option<f64>,
    /// Smallest and largest valid disparity.
    pub disparity_min_max: Option<(f32, f32)>,
    /// Timings.
    pub timings: InferTimings,
    /// Inference throughput in megapixels per second.
    pub mpx_per_s: f64,
    /// Inference time per megapixel in seconds.
    pub s_per_mpx: f64,
    /// Peak resident memory of the process (VmHWM) in MiB; None where /proc is unavailable.
    pub peak_rss_mib: Option<f64>,
}

impl InferReport {
    /// The human-readable report.
    pub fn text(&self) -> String {
        let t = &self.timings;
        let mut s = format!(
            "disparity {}x{} -> {}\n",
            self.width,
            self.height,
            self.out.display()
        );
        for (what, p) in [
            ("score", &self.score),
            ("right disparity", &self.right_out),
            ("lr mask", &self.lr_mask),
            ("preview", &self.preview),
        ] {
            if let Some(p) = p {
                s += &format!("{what} -> {}\n", p.display());
            }
        }
        s += &format!(
            "searched [{}, {}) (model [{}, {}), shift {}), {} tile run(s) of {} px + {} px margin\n",
            self.range.0,
            self.range.1,
            self.model_range.0,
            self.model_range.1,
            self.shift,
            self.tiles,
            self.tile,
            self.margin
        );
        s += &format!(
            "{}, {}\n",
            crate::postfilter::WeightedMedian::describe(self.post_filter),
            crate::fusion::describe(&self.scales, self.fused_tiles, self.tiles, "tile runs")
        );
        if let Some((l, r)) = self.scene_stats {
            s += &format!(
                "standardised by whole-scene statistics: left mean {:.4} std {:.4}, right mean {:.4} std {:.4}\n",
                l.mean, l.std, r.mean, r.std
            );
        }
        if let Some((lo, hi)) = self.disparity_min_max {
            s += &format!("disparity range {lo:.2} .. {hi:.2} px");
        }
        if self.invalid_pixels > 0 {
            s += &format!(", {} invalid pixel(s) written as -999", self.invalid_pixels);
        }
        if let Some(f) = self.lr_consistent {
            s += &format!(", {:.1} % LR-consistent", 100.0 * f);
        }
        s += "\n";
        s += &format!(
            "time: read {:.1} ms, load {:.1} ms, infer {:.1} ms ({:.2} Mpx/s, {} thread(s)), write {:.1} ms\n",
            t.read_ms, t.load_ms, t.infer_ms, self.mpx_per_s, self.threads, t.write_ms
        );
        if let Some(m) = self.peak_rss_mib {
            s += &format!("peak memory {m:.0} MiB\n");
        }
        s
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Peak resident set size of this process in MiB (Linux `VmHWM`).
pub fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Fails before any expensive work when an output cannot possibly be written.
pub fn check_output_parent(path: &Path, what: &str) -> Result<()> {
    let parent = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    if !parent.is_dir() {
        return Err(Error::Usage(format!(
            "{what} {}: output folder {} does not exist",
            path.display(),
            parent.display()
        )));
    }
    if path.is_dir() {
        return Err(Error::Usage(format!(
            "{what} {} is a folder, not a file name",
            path.display()
        )));
    }
    Ok(())
}

/// Resolves a requested range against the model's and returns (range, shift).
///
/// The model searches [mmin, mmax). A range [a, b) no wider than that is searched by shifting the
/// right view by c = round(centre(a, b) - centre(mmin, mmax)) pixels (the model then sees
/// x_r' = x_r + c, so it finds d - c) and adding c to the output; no retraining and no graph change.
/// Because c is rounded to whole pixels, the model actually covers [mmin + c, mmax + c), which
/// contains [a, b) whenever b - a <= mmax - mmin - 1; an exactly model-wide range needs an integral
/// centre offset. Values outside [a, b) are kept (not clipped): they are the model's answer.
pub fn resolve_range(
    model: (f32, f32),
    want: (Option<f32>, Option<f32>),
) -> Result<((f32, f32), i64)> {
    let (mmin, mmax) = model;
    let (a, b) = match want {
        (None, None) => return Ok(((mmin, mmax), 0)),
        (Some(a), Some(b)) => (a, b),
        (Some(a), None) => (a, a + (mmax - mmin)),
        (None, Some(b)) => (b - (mmax - mmin), b),
    };
    if !(a.is_finite() && b.is_finite()) || a >= b {
        return Err(Error::Usage(format!(
            "disparity range [{a}, {b}) is empty; --min-disp must be below --max-disp"
        )));
    }
    if b - a > mmax - mmin {
        return Err(Error::Usage(format!(
            "disparity range [{a}, {b}) is {} px wide but the model searches at most {} px ([{mmin}, {mmax})); narrow --min-disp/--max-disp",
            b - a,
            mmax - mmin
        )));
    }
    let c = ((a + b) / 2.0 - (mmin + mmax) / 2.0).round() as i64;
    if a < mmin + c as f32 || b > mmax + c as f32 {
        return Err(Error::Usage(format!(
            "disparity range [{a}, {b}) does not fit the model's [{mmin}, {mmax}) after a whole-pixel shift of {c}; make it at least 1 px narrower"
        )));
    }
    Ok(((a, b), c))
}

/// Replaces non-finite values with the invalid marker; returns how many.
pub fn sanitize(values: &mut [f32]) -> usize {
    let mut n = 0;
    for v in values {
        if !v.is_finite() {
            *v = INVALID;
            n += 1;
        }
    }
    n
}

/// Left-right consistency: 1 where the right view's disparity at the matched pixel agrees within
/// 1 px. `right_same_sign` is the right-view disparity in the left view's sign (x_l = x_r + d).
pub fn lr_check(left: &[f32], right_same_sign: &[f32], width: usize) -> Vec<u8> {
    let mut mask = vec![0u8; left.len()];
    for (i, &d) in left.iter().enumerate() {
        if d == INVALID || !d.is_finite() {
            continue;
        }
        let (x, row) = (i % width, i - i % width);
        let xr = (x as f32 - d).round();
        if xr < 0.0 || xr >= width as f32 {
            continue;
        }
        let dr = right_same_sign[row + xr as usize];
        if dr != INVALID && (d - dr).abs() <= 1.0 {
            mask[i] = 1;
        }
    }
    mask
}

/// Every output of one run; dropped before `finish`, all temporary files are removed.
struct Outputs {
    disp: TileWriter,
    score: Option<TileWriter>,
    right: Option<TileWriter>,
    mask: Option<TileWriter>,
}

/// `cbem-run infer`.
pub fn infer(job: &Job, ort_lib: Option<&Path>, threads: usize) -> Result<InferReport> {
    let mut names: Vec<(&Path, &str)> = vec![(&job.out, "--out")];
    for (p, what) in [
        (&job.score, "--score"),
        (&job.right_out, "--right-out"),
        (&job.lr_mask, "--lr-mask"),
        (&job.preview, "--preview"),
    ] {
        if let Some(p) = p {
            names.push((p, what));
        }
    }
    for (i, (p, what)) in names.iter().enumerate() {
        check_output_parent(p, what)?;
        if let Some((_, other)) = names[..i].iter().find(|(q, _)| q == p) {
            return Err(Error::Usage(format!(
                "{what} and {other} name the same file"
            )));
        }
        if *p == job.left.as_path() || *p == job.right.as_path() {
            return Err(Error::Usage(format!("{what} would overwrite an input")));
        }
    }

    let t = Instant::now();
    let mut left = Source::open(&job.left)?;
    let mut right = Source::open(&job.right)?;
    if (left.width, left.height) != (right.width, right.height) {
        return Err(cbem_core::Error::SizeMismatch {
            what: format!(
                "left {} and right {}",
                job.left.display(),
                job.right.display()
            ),
            a_w: left.width,
            a_h: left.height,
            b_w: right.width,
            b_h: right.height,
        }
        .into());
    }
    let (w, h) = (left.width, left.height);
    let view_stats = |s: cbem_core::io::stream::ScanStats| ViewStats {
        mean: s.mean as f32,
        std: s.std as f32,
    };
    let left_stats = view_stats(left.scan()?);
    let right_stats = view_stats(right.scan()?);
    let read_ms = ms(t);

    let t = Instant::now();
    let lib = ortlib::locate(ort_lib)?;
    let env = ortlib::init(&lib)?;
    let mut engine = Engine::load(&env, &job.model, threads)?;
    let load_ms = ms(t);
    let mr = engine.manifest().disparity_range;
    let scales = job.scales.resolve(engine.has_cbem());
    // the base run decides the range; other scales are only used where it fits theirs
    let model_range = engine.range_at(scales[0]);
    let (range, shift) = resolve_range(model_range, job.range)?;
    let min = engine.manifest().min_size;
    if w < min || h < min {
        return Err(Error::Usage(format!(
            "input is {w}x{h} but model {} needs at least {min}x{min}",
            job.model.display()
        )));
    }
    if job.tile != 0 && job.tile < min {
        return Err(Error::Usage(format!(
            "--tile {} is below the model's minimum size {min}",
            job.tile
        )));
    }
    // Widen by the model's full native range: the graph builds its cost volume over all of it,
    // whatever part of it the user asked for.
    let plan = Plan::new(w, h, job.tile, job.margin, mr.min, mr.max);
    let two_way = job.right_out.is_some() || job.lr_mask.is_some();
    let runs = plan.tiles() * if two_way { 2 } else { 1 };

    let geo = left.geo.clone();
    // One TIFF tile per processing tile (rounded up to the multiple of 16 TIFF requires).
    let tiles = (tiff_tile(plan.tile, w), tiff_tile(plan.tile, h));
    let f32_out =
        |p: &Path| TileWriter::create(p, w, h, tiles, SampleType::F32, Some(NODATA), geo.as_ref());
    let mut outs = Outputs {
        disp: f32_out(&job.out)?,
        score: job.score.as_deref().map(f32_out).transpose()?,
        right: job.right_out.as_deref().map(f32_out).transpose()?,
        mask: job
            .lr_mask
            .as_deref()
            .map(|p| TileWriter::create(p, w, h, tiles, SampleType::U8, None, geo.as_ref()))
            .transpose()?,
    };

    let bar = if job.progress {
        indicatif::ProgressBar::new(runs as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} tiles, {eta} left")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_message(
        job.left
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
    );

    let factor = w.max(h).div_ceil(PREVIEW_MAX).max(1);
    let (thumb_w, thumb_h) = (w.div_ceil(factor), h.div_ceil(factor));
    debug_assert!(thumb_w.max(thumb_h) <= PREVIEW_MAX);
    // Allocated only when asked for, and at most PREVIEW_MAX squared whatever the scene.
    let mut thumb: Vec<f32> = if job.preview.is_some() {
        vec![INVALID; thumb_w * thumb_h]
    } else {
        Vec::new()
    };
    // With a score output the preview shows the score beside the disparity.
    let mut thumb_s: Vec<f32> = if job.preview.is_some() && job.score.is_some() {
        vec![0.0; thumb_w * thumb_h]
    } else {
        Vec::new()
    };
    let score_is_cbem = engine.has_cbem();
    let (mut invalid, mut consistent) = (0usize, 0usize);
    let mut minmax: Option<(f32, f32)> = None;
    let t = Instant::now();
    let dir = job.model.clone();
    // A tile standardised by its own mean and std sees other intensities than the whole scene
    // would, which moved disparities by up to 3 px at 1024 px with 256 px tiles; the scene's
    // statistics (from the validation scan above, over the same [0,1] intensities the graph gets)
    // make every tile see what whole-image inference sees. A single tile is the whole image, so
    // by default it keeps the graph's own statistics and its results stay as they always were.
    //
    // The right view's statistics are those of the unshifted view: with a range shift the
    // whole-image graph sees `shift` edge-replicated columns instead (a bias of order
    // shift / width, well below the per-tile variation this removes), but computing them on the
    // shifted view would need a second pass per range. Flipping changes neither statistic, so
    // the mirrored pass for the right disparity gets the same values with the views swapped.
    let use_stats = engine.has_stats()
        && match job.scene_stats {
            SceneStats::Auto => plan.tiles() > 1,
            SceneStats::Always => true,
            SceneStats::Never => false,
        };
    let scene_stats = use_stats.then_some((left_stats, right_stats));
    let flipped_stats = scene_stats.map(|(l, r)| (r, l));
    let mut post = job.post;
    // score votes need a CBEM score; the report says what was applied
    post.score_votes &= score_is_cbem;
    let mut fused_tiles = 0usize;
    let mut model = |l: &Plane, r: &Plane, st: Option<(ViewStats, ViewStats)>, interior| {
        let pred = crate::fusion::predict(
            &mut engine,
            l,
            r,
            st,
            &scales,
            post,
            threads,
            Some(interior),
        )?;
        fused_tiles += usize::from(!pred.fused.is_empty());
        Ok((pred.disp, pred.score))
    };
    // Full-width disparity of the current band, left and right reference, for the LR check.
    let (mut band_l, mut band_r): (Vec<f32>, Vec<f32>) = (Vec::new(), Vec::new());
    for (y0, y1) in plan.rows() {
        let rows = y1 - y0;
        if two_way {
            band_l = vec![INVALID; w * rows];
            band_r = vec![INVALID; w * rows];
        }
        run_band(
            &plan,
            &mut left,
            &mut right,
            (y0, y1),
            shift,
            |l: &Plane, r: &Plane, i| model(l, r, scene_stats, i),
            |mut t: TileOut| {
                bar.inc(1);
                let (x0, x1) = t.cols;
                let tw = x1 - x0;
                invalid += sanitize(&mut t.disp.data);
                for &v in &t.disp.data {
                    if v != INVALID {
                        minmax = Some(minmax.map_or((v, v), |(lo, hi)| (lo.min(v), hi.max(v))));
                    }
                }
                outs.disp.put_f32(x0, y0, tw, rows, &t.disp.data)?;
                if let Some(o) = outs.score.as_mut() {
                    o.put_f32(x0, y0, tw, rows, &t.sigma.data)?;
                }
                if !thumb.is_empty() {
                    for y in (y0..y1).filter(|y| y % factor == 0) {
                        let row = &t.disp.data[(y - y0) * tw..(y - y0 + 1) * tw];
                        let srow = &t.sigma.data[(y - y0) * tw..(y - y0 + 1) * tw];
                        let at = (y / factor) * thumb_w;
                        for x in (x0.next_multiple_of(factor)..x1).step_by(factor) {
                            thumb[at + x / factor] = row[x - x0];
                            if !thumb_s.is_empty() {
                                thumb_s[at + x / factor] = srow[x - x0];
                            }
                        }
                    }
                }
                if two_way {
                    for (k, row) in t.disp.data.chunks_exact(tw).enumerate() {
                        band_l[k * w + x0..k * w + x1].copy_from_slice(row);
                    }
                }
                Ok(())
            },
        )?;
        if two_way {
            // The right view as reference is the mirrored problem: flip both views, swap them,
            // and the model's answer, flipped back, is the right view's disparity with the left
            // view's sign (x_l = x_r + d); the same shift applies because matched pixels have the
            // same disparity from either side.
            run_band(
                &plan,
                &mut Flipped(&mut right),
                &mut Flipped(&mut left),
                (y0, y1),
                shift,
                |l: &Plane, r: &Plane, i| model(l, r, flipped_stats, i),
                |mut t: TileOut| {
                    bar.inc(1);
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
                    Ok(())
                },
            )?;
            if let Some(m) = outs.mask.as_mut() {
                let mask = lr_check(&band_l, &band_r, w);
                consistent += mask.iter().filter(|&&v| v == 1).count();
                m.put_u8(0, y0, w, rows, &mask)?;
            }
            if let Some(o) = outs.right.as_mut() {
                // Written in SPEC §2's convention for the right view (its pixel x matches the
                // left pixel x - d), hence the opposite sign of the left disparity.
                for v in band_r.iter_mut() {
                    if *v != INVALID {
                        *v = -*v;
                    }
                }
                o.put_f32(0, y0, w, rows, &band_r)?;
            }
        }
    }

    let infer_ms = ms(t);
    bar.finish_and_clear();

    let t = Instant::now();
    let Outputs {
        disp,
        score,
        right: right_w,
        mask,
    } = outs;
    for wr in [Some(disp), score, right_w, mask].into_iter().flatten() {
        wr.finish()?;
    }
    if let Some(p) = &job.preview {
        let plane = Plane {
            width: thumb_w,
            height: thumb_h,
            data: thumb,
        };
        // The colours span the disparities found (not the searched range, which would leave a
        // scene of small disparities in one flat colour); the legend shows that span.
        let range = match minmax {
            Some((lo, hi)) if hi > lo => (lo, hi),
            _ => range,
        };
        if thumb_s.is_empty() {
            preview::write(p, &plane, range.0, range.1)?;
        } else {
            // CBEM's score is a probability; sigma is in pixels, shown up to its 99th percentile
            let smax = if score_is_cbem {
                1.0
            } else {
                let mut v: Vec<f32> = thumb_s.iter().copied().filter(|v| v.is_finite()).collect();
                v.sort_by(f32::total_cmp);
                v.get(v.len() * 99 / 100).copied().unwrap_or(1.0).max(1e-3)
            };
            let score = Plane {
                width: thumb_w,
                height: thumb_h,
                data: thumb_s,
            };
            preview::write_with_score(p, &plane, range.0, range.1, &score, smax)?;
        }
    }
    let write_ms = ms(t);
    let mpx = (w * h) as f64 / 1e6;
    Ok(InferReport {
        model: dir,
        ort_lib: lib.path,
        threads,
        width: w,
        height: h,
        out: job.out.clone(),
        score: job.score.clone(),
        right_out: job.right_out.clone(),
        lr_mask: job.lr_mask.clone(),
        preview: job.preview.clone(),
        range,
        model_range,
        shift,
        tile: plan.tile,
        margin: plan.margin,
        post_filter: post.active(),
        scales,
        fused_tiles,
        tiles: runs,
        scene_stats,
        invalid_pixels: invalid,
        lr_consistent: job
            .lr_mask
            .as_ref()
            .map(|_| consistent as f64 / (w * h) as f64),
        disparity_min_max: minmax,
        timings: InferTimings {
            read_ms,
            load_ms,
            infer_ms,
            write_ms,
        },
        mpx_per_s: if infer_ms > 0.0 {
            mpx / (infer_ms / 1e3)
        } else {
            0.0
        },
        s_per_mpx: infer_ms / 1e3 / mpx,
        peak_rss_mib: peak_rss_mib(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn range_resolution_shifts_by_the_centre_difference() {
        let m = (-32.0, 32.0);
        assert_eq!(resolve_range(m, (None, None)).unwrap(), ((-32.0, 32.0), 0));
        assert_eq!(
            resolve_range(m, (Some(0.0), Some(48.0))).unwrap(),
            ((0.0, 48.0), 24)
        );
        assert_eq!(resolve_range(m, (Some(-80.0), Some(-20.0))).unwrap().1, -50);
        assert_eq!(
            resolve_range(m, (Some(10.0), None)).unwrap(),
            ((10.0, 74.0), 42)
        );
        let e = resolve_range(m, (Some(-40.0), Some(40.0)))
            .unwrap_err()
            .to_string();
        assert!(e.contains("at most 64 px"), "{e}");
        let e = resolve_range(m, (Some(5.0), Some(5.0)))
            .unwrap_err()
            .to_string();
        assert!(e.contains("empty"), "{e}");
        // 64 px wide with a half-pixel centre cannot be covered after rounding.
        assert!(resolve_range(m, (Some(0.5), Some(64.5))).is_err());
    }

    #[test]
    fn lr_check_accepts_agreement_and_rejects_the_rest() {
        let w = 6;
        let left = vec![2.0, 2.0, 2.0, 2.0, INVALID, 2.0];
        let mut right = vec![2.0; w];
        right[3] = 5.0; // left x = 5 maps to right x = 3, which disagrees
        let m = lr_check(&left, &right, w);
        // x = 0, 1 map outside the image; x = 4 is invalid.
        assert_eq!(m, vec![0, 0, 1, 1, 0, 0]);
    }
}
