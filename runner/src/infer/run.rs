//! `infer`: tiled, streaming inference over a scene of any size.
//!
//! Memory is bounded by the tile size, not by the scene: every tile reads only its own window of
//! both views (its interior plus the context margin, widened by the disparity search; see
//! [`super::plan`]), decoding just the input chunks under that window, and its outputs go
//! straight into tiled TIFFs whose tiles are the processing tiles, written as each tile finishes.
//! The preview is subsampled (see [`super::thumb`]), so its buffer is bounded too. What still
//! grows with the scene width is described in [`super::pipeline`].

use super::job::{check_scene, resolve_range, Job, SceneStats};
use super::pipeline::{run_bands, Bands, Outputs, Sinks, Tally};
use super::plan::Plan;
use super::report::{InferReport, InferTimings};
use super::thumb::Thumb;
use crate::error::Result;
use crate::ort::{self, Engine, ViewStats};
use crate::post::{fusion, WeightedMedian};
use cbem_core::io::tiff::{ScanStats, Source};
use cbem_core::plane::Plane;
use cbem_core::sys::{ms_since, peak_rss_mib};
use std::path::Path;
use std::time::Instant;

/// Both views, opened and validated by a full streaming pass, with their statistics.
struct Views {
    left: Source,
    right: Source,
    stats: (ViewStats, ViewStats),
}

impl Views {
    fn open(job: &Job) -> Result<Views> {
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
        let view_stats = |s: ScanStats| ViewStats {
            mean: s.mean as f32,
            std: s.std as f32,
        };
        let stats = (view_stats(left.scan()?), view_stats(right.scan()?));
        Ok(Views { left, right, stats })
    }

    fn size(&self) -> (usize, usize) {
        (self.left.width, self.left.height)
    }
}

/// The run's settings derived from the job, the model and the scene.
struct Setup {
    scales: Vec<usize>,
    model_range: (f32, f32),
    range: (f32, f32),
    shift: i64,
    plan: Plan,
    scene_stats: Option<(ViewStats, ViewStats)>,
    post: WeightedMedian,
}

impl Setup {
    fn new(job: &Job, engine: &Engine, views: &Views) -> Result<Setup> {
        let (w, h) = views.size();
        let mr = engine.manifest().disparity_range;
        let scales = job.scales.resolve(engine.has_cbem());
        // the base run decides the range; other scales are only used where it fits theirs
        let model_range = engine.range_at(scales[0]);
        let (range, shift) = resolve_range(model_range, job.range)?;
        check_scene((w, h), job.tile, &job.model, engine.manifest().min_size)?;
        // Widen by the model's full native range: the graph builds its cost volume over all of
        // it, whatever part of it the user asked for.
        let plan = Plan::new(w, h, job.tile, job.margin, mr.min, mr.max);
        // A tile standardised by its own mean and std sees other intensities than the whole
        // scene would, which moved disparities by up to 3 px at 1024 px with 256 px tiles; the
        // scene's statistics (from the validation scan, over the same [0,1] intensities the
        // graph gets) make every tile see what whole-image inference sees. A single tile is the
        // whole image, so by default it keeps the graph's own statistics and its results stay
        // as they always were.
        //
        // The right view's statistics are those of the unshifted view: with a range shift the
        // whole-image graph sees `shift` edge-replicated columns instead (a bias of order
        // shift / width, well below the per-tile variation this removes), but computing them on
        // the shifted view would need a second pass per range.
        let use_stats = engine.has_stats()
            && match job.scene_stats {
                SceneStats::Auto => plan.tiles() > 1,
                SceneStats::Always => true,
                SceneStats::Never => false,
            };
        let mut post = job.post;
        // score votes need a CBEM score; the report says what was applied
        post.score_votes &= engine.has_cbem();
        Ok(Setup {
            scales,
            model_range,
            range,
            shift,
            plan,
            scene_stats: use_stats.then_some(views.stats),
            post,
        })
    }
}

/// Runs an `infer` job with the onnxruntime library at `ort_lib` (None: the default lookup, see
/// [`ort::locate`]) on `threads` intra-op threads.
pub fn infer(job: &Job, ort_lib: Option<&Path>, threads: usize) -> Result<InferReport> {
    job.check_outputs()?;

    let t = Instant::now();
    let mut views = Views::open(job)?;
    let read_ms = ms_since(t);

    let t = Instant::now();
    let lib = ort::locate(ort_lib)?;
    let env = ort::init(&lib)?;
    let mut engine = Engine::load(&env, &job.model, threads)?;
    let load_ms = ms_since(t);
    let setup = Setup::new(job, &engine, &views)?;
    let (w, h) = views.size();
    let runs = setup.plan.tiles() * if job.two_way() { 2 } else { 1 };

    let mut outs = Outputs::create(job, (w, h), &setup.plan, views.left.geo.clone().as_ref())?;
    let label = job
        .left
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let bar = cbem_core::progress::bar(&label, "tiles", runs, 0, job.progress);
    let mut thumb = Thumb::new(w, h, job.preview.is_some(), job.score.is_some());
    let score_is_cbem = engine.has_cbem();

    let t = Instant::now();
    let mut fused_tiles = 0usize;
    let bands = Bands {
        plan: &setup.plan,
        shift: setup.shift,
        two_way: job.two_way(),
        stats: setup.scene_stats,
    };
    let sinks = Sinks {
        outs: &mut outs,
        thumb: &mut thumb,
        bar: &bar,
    };
    let model = |l: &Plane, r: &Plane, st: Option<(ViewStats, ViewStats)>, interior| {
        let pred = fusion::predict(
            &mut engine,
            l,
            r,
            st,
            &setup.scales,
            setup.post,
            threads,
            Some(interior),
        )?;
        fused_tiles += usize::from(!pred.fused.is_empty());
        Ok((pred.disp, pred.score))
    };
    let tally = run_bands(&bands, &mut views.left, &mut views.right, sinks, model)?;
    let infer_ms = ms_since(t);
    bar.finish_and_clear();

    let t = Instant::now();
    outs.finish()?;
    if let Some(p) = &job.preview {
        thumb.write(p, tally.minmax, setup.range, score_is_cbem)?;
    }
    let timings = InferTimings {
        read_ms,
        load_ms,
        infer_ms,
        write_ms: ms_since(t),
    };
    let run = Finished {
        lib,
        threads,
        size: (w, h),
        runs,
        fused_tiles,
        tally,
        timings,
    };
    Ok(report(job, &setup, run))
}

/// What a finished run measured, for [`report`].
struct Finished {
    lib: ort::Located,
    threads: usize,
    size: (usize, usize),
    runs: usize,
    fused_tiles: usize,
    tally: Tally,
    timings: InferTimings,
}

fn report(job: &Job, setup: &Setup, run: Finished) -> InferReport {
    let (w, h) = run.size;
    let mpx = (w * h) as f64 / 1e6;
    let infer_ms = run.timings.infer_ms;
    InferReport {
        model: job.model.clone(),
        ort_lib: run.lib.path,
        threads: run.threads,
        width: w,
        height: h,
        out: job.out.clone(),
        score: job.score.clone(),
        right_out: job.right_out.clone(),
        lr_mask: job.lr_mask.clone(),
        preview: job.preview.clone(),
        range: setup.range,
        model_range: setup.model_range,
        shift: setup.shift,
        tile: setup.plan.tile,
        margin: setup.plan.margin,
        post_filter: setup.post.active(),
        scales: setup.scales.clone(),
        fused_tiles: run.fused_tiles,
        tiles: run.runs,
        scene_stats: setup.scene_stats,
        invalid_pixels: run.tally.invalid,
        lr_consistent: job
            .lr_mask
            .as_ref()
            .map(|_| run.tally.consistent as f64 / (w * h) as f64),
        disparity_min_max: run.tally.minmax,
        timings: run.timings,
        mpx_per_s: if infer_ms > 0.0 {
            mpx / (infer_ms / 1e3)
        } else {
            0.0
        },
        s_per_mpx: infer_ms / 1e3 / mpx,
        peak_rss_mib: peak_rss_mib(),
    }
}
