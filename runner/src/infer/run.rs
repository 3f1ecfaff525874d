//! `infer`: tiled, streaming inference over a scene of any size.
//!
//! Memory is bounded by the tile size, not by the scene: every tile reads only its own window of
//! both views (its interior plus the context margin, widened by the disparity search; see
//! [`super::plan`]), decoding just the input chunks under that window, and its outputs go
//! straight into tiled TIFFs whose tiles are the processing tiles, written as each tile finishes.
//! The preview is subsampled (see [`super::thumb`]), so its buffer is bounded too. What still
//! grows with the scene width is described in [`super::pipeline`].

use super::job::{check_scene, resolve_range, Job, SceneStats, Settings};
use super::pipeline::{run_bands, Bands, Outputs, Sinks, Tally};
use super::plan::{run_tile, Interior, Plan};
use super::report::{InferReport, InferTimings};
use super::thumb::Thumb;
use crate::error::{Param, ParamProblem, RangeError, Result};
use crate::ort::{self, Conv3dKernel, Engine, Spent, ViewStats};
use crate::post::{fusion, Scale, WeightedMedian};
use cbem_core::contract::{sanitize, INVALID_DISP};
use cbem_core::io::tiff::{ScanStats, Source};
use cbem_core::plane::Plane;
use cbem_core::sys::{ms_since, peak_rss_mib};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Both views, opened and validated by a full streaming pass, with their statistics.
pub struct Views {
    left: Source,
    right: Source,
    stats: (ViewStats, ViewStats),
    /// Masked pixels of both views together.
    masked: u64,
}

impl Views {
    /// Opens both files and validates them (see [`Views::new`]).
    pub fn open(left: &Path, right: &Path) -> Result<Views> {
        Views::new(Source::open(left)?, Source::open(right)?)
    }

    /// Checks that the views have one size and scans both for their statistics (which decodes
    /// every chunk, so a corrupt body fails here, before any output exists).
    pub fn new(mut left: Source, mut right: Source) -> Result<Views> {
        if (left.width, left.height) != (right.width, right.height) {
            return Err(cbem_core::Error::SizeMismatch {
                what: format!(
                    "left {} and right {}",
                    left.path().display(),
                    right.path().display()
                ),
                a_w: left.width,
                a_h: left.height,
                b_w: right.width,
                b_h: right.height,
            }
            .into());
        }
        let (ls, rs) = (left.scan()?, right.scan()?);
        for (s, src) in [(&ls, &left), (&rs, &right)] {
            if s.valid == 0 {
                return Err(cbem_core::Error::decode(
                    src.path(),
                    "every pixel is no data (no-data value or alpha 0)",
                )
                .into());
            }
        }
        let view_stats = |s: &ScanStats| ViewStats {
            mean: s.mean as f32,
            std: s.std as f32,
        };
        let stats = (view_stats(&ls), view_stats(&rs));
        Ok(Views {
            left,
            right,
            stats,
            masked: ls.masked + rs.masked,
        })
    }

    /// Columns and rows.
    pub fn size(&self) -> (usize, usize) {
        (self.left.width, self.left.height)
    }

    /// What looks wrong with the pair (`files`: the paths it was read from): the same file as
    /// both views, identical statistics (likely one image twice), a constant view. The run
    /// goes on: such a pair has an answer, but not a meaningful one.
    pub fn warnings(&self, files: Option<(&Path, &Path)>) -> Vec<String> {
        let mut out = Vec::new();
        let same_file = files.is_some_and(|(l, r)| {
            match (std::fs::canonicalize(l), std::fs::canonicalize(r)) {
                (Ok(a), Ok(b)) => a == b,
                _ => l == r,
            }
        });
        if same_file {
            out.push("left and right are the same file: every disparity is 0 and the score means nothing".to_string());
        } else if self.stats.0 == self.stats.1 {
            out.push(format!(
                "left and right have identical statistics (mean {}, std {}): are they the same image?",
                self.stats.0.mean, self.stats.0.std
            ));
        }
        for (name, st) in [("left", self.stats.0), ("right", self.stats.1)] {
            // below what an 8-bit view can hold without being constant (1/255 over a pixel)
            if st.std < 1e-6 {
                out.push(format!(
                    "the {name} view is constant (intensity {}): there is no texture to match",
                    st.mean
                ));
            }
        }
        out
    }

    /// What a distributed run computes once and hands to every tile.
    pub fn facts(&self) -> SceneFacts {
        SceneFacts {
            size: self.size(),
            stats: self.stats,
            masked: self.masked,
        }
    }

    /// Both views opened (headers only) with facts computed before, e.g. by [`Views::open`] on
    /// another machine: a tile of a distributed run decodes only its own window.
    pub fn with_facts(left: &Path, right: &Path, facts: &SceneFacts) -> Result<Views> {
        let (l, r) = (Source::open(left)?, Source::open(right)?);
        for v in [&l, &r] {
            if (v.width, v.height) != facts.size {
                return Err(cbem_core::Error::SizeMismatch {
                    what: format!("{} and the scene it was scanned as", v.path().display()),
                    a_w: v.width,
                    a_h: v.height,
                    b_w: facts.size.0,
                    b_h: facts.size.1,
                }
                .into());
            }
        }
        Ok(Views {
            left: l,
            right: r,
            stats: facts.stats,
            masked: facts.masked,
        })
    }
}

/// Whole-scene facts of a pair: its size, the views' statistics over their valid pixels, and
/// how many pixels are masked.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneFacts {
    /// Columns and rows.
    pub size: (usize, usize),
    /// (left, right) statistics.
    pub stats: (ViewStats, ViewStats),
    /// Masked pixels of both views together.
    pub masked: u64,
}

/// The run's settings derived from the job, the model and the scene.
struct Setup {
    scales: Vec<Scale>,
    model_range: (f32, f32),
    range: (f32, f32),
    shift: i64,
    plan: Plan,
    scene_stats: Option<(ViewStats, ViewStats)>,
    post: WeightedMedian,
    progress: bool,
    /// Whether a view has masked pixels, which are filled before the graph and invalid after.
    masked: bool,
}

impl Setup {
    fn new(job: &Settings, model: &Path, engine: &Engine, views: &Views) -> Result<Setup> {
        let (w, h) = views.size();
        let mr = engine.manifest().disparity_range;
        let scales = job.scales.resolve(engine.has_cbem());
        // the base run decides the range; other scales are only used where it fits theirs
        let model_range = engine.range_at(scales[0].factor());
        let (range, shift) = resolve_range(model_range, job.range)?;
        check_scene((w, h), job.tile, model, engine.manifest().min_size)?;
        // Widen by the model's full native range: the graph builds its cost volume over all of
        // it, whatever part of it the user asked for.
        let plan = Plan::new(w, h, job.tile, job.margin, mr.min, mr.max);
        check_memory(&plan, &scales)?;
        // a requested range wholly beyond the scene's width cannot match any pixel
        if job.range != (None, None) && (range.0 >= w as f32 || range.1 <= -(w as f32)) {
            return Err(crate::error::Error::Range(RangeError::OutsideScene {
                range,
                width: w,
            }));
        }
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
        // Masked pixels are filled before the graph sees them; the scene's statistics (over
        // the valid pixels only) keep the fill out of the standardisation, tiled or not.
        let masked = views.masked > 0;
        let use_stats = engine.has_stats()
            && (masked
                || match job.scene_stats {
                    SceneStats::Auto => plan.tiles() > 1,
                    SceneStats::Always => true,
                    SceneStats::Never => false,
                });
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
            progress: job.progress,
            masked,
        })
    }
}

/// A loaded model, ready to match any number of scenes: the located library, the process's
/// onnxruntime environment and the engine (sessions built once, since building them dominates
/// small runs).
pub struct Matcher {
    lib: ort::Located,
    _env: ::ort::environment::Environment,
    engine: Engine,
    model: PathBuf,
    threads: usize,
    conv3d: Conv3dKernel,
    load_ms: f64,
}

/// What an in-memory match returns.
#[derive(Debug)]
pub struct Matched {
    /// Disparity, [`cbem_core::contract::INVALID_DISP`] where invalid.
    pub disp: Plane,
    /// Error score (CBEM's probability, else the sigma in px), invalid where the disparity is.
    pub score: Plane,
    /// The run's report (its output paths are empty).
    pub report: InferReport,
}

impl Matcher {
    /// Loads the model folder with the onnxruntime library at `ort_lib` (None: the default
    /// lookup, see [`ort::locate`]) on `threads` intra-op threads.
    pub fn load(model: &Path, ort_lib: Option<&Path>, threads: usize) -> Result<Matcher> {
        Self::load_with(model, ort_lib, threads, Conv3dKernel::default())
    }

    /// [`Matcher::load`] with the 3-D convolutions on `conv3d`.
    pub fn load_with(
        model: &Path,
        ort_lib: Option<&Path>,
        threads: usize,
        conv3d: Conv3dKernel,
    ) -> Result<Matcher> {
        let t = Instant::now();
        let lib = ort::locate(ort_lib)?;
        let env = ort::init(&lib)?;
        let engine = Engine::load_with(&env, model, threads, conv3d)?;
        Ok(Matcher {
            lib,
            _env: env,
            engine,
            model: model.to_path_buf(),
            threads,
            conv3d: conv3d.resolve(),
            load_ms: ms_since(t),
        })
    }

    /// The model folder.
    pub fn model(&self) -> &Path {
        &self.model
    }

    /// The loaded engine (manifest, graphs).
    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    /// The onnxruntime library in use.
    pub fn library(&self) -> &ort::Located {
        &self.lib
    }

    /// Runs a file job with this model (the job's model folder is only used in messages).
    pub fn infer(&mut self, job: &Job) -> Result<InferReport> {
        job.check_outputs()?;
        let t = Instant::now();
        let views = Views::open(&job.left, &job.right)?;
        let read_ms = ms_since(t);
        self.infer_views(job, views, read_ms, 0.0)
    }

    fn infer_views(
        &mut self,
        job: &Job,
        mut views: Views,
        read_ms: f64,
        load_ms: f64,
    ) -> Result<InferReport> {
        self.engine
            .set_seeded_upscale(job.settings.upscaled == crate::post::UpscaledPass::Last)?;
        let setup = Setup::new(&job.settings, &self.model, &self.engine, &views)?;
        let geo = (views.left.geo.clone(), views.right.geo.clone());
        let mut outs = Outputs::create(
            job,
            views.size(),
            &setup.plan,
            (geo.0.as_ref(), geo.1.as_ref()),
        )?;
        let label = job
            .left
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let two_way = job.two_way();
        let mut thumb = Thumb::new(
            views.size().0,
            views.size().1,
            job.preview.is_some(),
            job.score.is_some(),
        );
        let before = self.engine.spent();
        let (scene, infer_ms) =
            self.run_scene(&setup, &mut views, two_way, &mut outs, &mut thumb, &label)?;
        let graphs = self.engine.spent().since(&before);
        let t = Instant::now();
        outs.finish()?;
        if let Some(p) = &job.preview {
            thumb.write(p, scene.tally.minmax, setup.range, self.engine.has_cbem())?;
        }
        let timings = InferTimings {
            read_ms,
            load_ms,
            infer_ms,
            write_ms: ms_since(t),
        };
        let warnings = views.warnings(Some((&job.left, &job.right)));
        let done = self.finished(views.size(), scene, (timings, graphs), warnings);
        Ok(report(job, &setup, done))
    }

    /// Matches two views held in memory with `settings`, returning the planes a file run would
    /// write as its disparity and score.
    pub fn match_views(&mut self, mut views: Views, settings: &Settings) -> Result<Matched> {
        self.engine
            .set_seeded_upscale(settings.upscaled == crate::post::UpscaledPass::Last)?;
        let setup = Setup::new(settings, &self.model, &self.engine, &views)?;
        let size = views.size();
        let mut outs = Outputs::memory(size);
        let mut thumb = Thumb::new(size.0, size.1, false, false);
        let before = self.engine.spent();
        let (scene, infer_ms) =
            self.run_scene(&setup, &mut views, false, &mut outs, &mut thumb, "arrays")?;
        let graphs = self.engine.spent().since(&before);
        let (disp, score) = outs.finish()?;
        let timings = InferTimings {
            read_ms: 0.0,
            load_ms: 0.0,
            infer_ms,
            write_ms: 0.0,
        };
        let job = Job {
            model: self.model.clone(),
            left: PathBuf::new(),
            right: PathBuf::new(),
            out: PathBuf::new(),
            score: None,
            right_out: None,
            lr_mask: None,
            preview: None,
            settings: settings.clone(),
            conv3d: self.conv3d,
        };
        let done = self.finished(size, scene, (timings, graphs), views.warnings(None));
        let report = report(&job, &setup, done);
        let missing = || crate::error::Error::Mismatch("in-memory outputs missing".into());
        Ok(Matched {
            disp: disp.ok_or_else(missing)?,
            score: score.ok_or_else(missing)?,
            report,
        })
    }

    /// The one tile of `settings`' tiling with interior columns `cols` and rows `rows` (a tile
    /// of [`Settings::tile`] on the grid from the origin): the disparity and score a whole-scene
    /// run with the same settings writes there. A distributed run assembles a scene from these.
    pub fn match_tile(
        &mut self,
        mut views: Views,
        settings: &Settings,
        cols: (usize, usize),
        rows: (usize, usize),
    ) -> Result<(Plane, Plane)> {
        self.engine
            .set_seeded_upscale(settings.upscaled == crate::post::UpscaledPass::Last)?;
        let setup = Setup::new(settings, &self.model, &self.engine, &views)?;
        let plan = setup.plan;
        let on_grid = |(a, b): (usize, usize), n: usize| {
            a % plan.tile == 0 && a < n && b == (a + plan.tile).min(n)
        };
        if !on_grid(cols, plan.width) || !on_grid(rows, plan.height) {
            return Err(crate::error::Error::Mismatch(format!(
                "tile columns {cols:?} rows {rows:?} are not a tile of {} px on a {}x{} scene",
                plan.tile, plan.width, plan.height
            )));
        }
        let threads = self.threads;
        let engine = &mut self.engine;
        let st = setup.scene_stats;
        let mut model = |l: &Plane, r: &Plane, interior| {
            predict_tile(engine, &setup, threads, (l, r), st, interior).map(|(d, s, _)| (d, s))
        };
        let mut t = run_tile(
            &plan,
            &mut views.left,
            &mut views.right,
            cols,
            rows,
            setup.shift,
            &mut model,
        )?;
        sanitize(&mut t.disp.data);
        Ok((t.disp, t.sigma))
    }

    /// The band loop over a whole scene; returns what it counted and its milliseconds.
    fn run_scene(
        &mut self,
        setup: &Setup,
        views: &mut Views,
        two_way: bool,
        outs: &mut Outputs,
        thumb: &mut Thumb,
        label: &str,
    ) -> Result<(Scene, f64)> {
        let runs = setup.plan.tiles() * if two_way { 2 } else { 1 };
        let bar = cbem_core::progress::bar(label, "tiles", runs, 0, setup.progress);
        let t = Instant::now();
        let mut fused_tiles = 0usize;
        let bands = Bands {
            plan: &setup.plan,
            shift: setup.shift,
            two_way,
            stats: setup.scene_stats,
        };
        let sinks = Sinks {
            outs,
            thumb,
            bar: &bar,
        };
        let threads = self.threads;
        let engine = &mut self.engine;
        let model = |l: &Plane, r: &Plane, st: Option<(ViewStats, ViewStats)>, interior| {
            let (d, sc, fused) = predict_tile(engine, setup, threads, (l, r), st, interior)?;
            fused_tiles += usize::from(fused);
            Ok((d, sc))
        };
        let tally = run_bands(&bands, &mut views.left, &mut views.right, sinks, model)?;
        let infer_ms = ms_since(t);
        bar.finish_and_clear();
        Ok((
            Scene {
                runs,
                fused_tiles,
                tally,
            },
            infer_ms,
        ))
    }

    fn finished(
        &self,
        size: (usize, usize),
        scene: Scene,
        (timings, graphs): (InferTimings, Spent),
        warnings: Vec<String>,
    ) -> Finished {
        Finished {
            warnings,
            lib: self.lib.clone(),
            threads: self.threads,
            conv3d: self.conv3d,
            size,
            runs: scene.runs,
            fused_tiles: scene.fused_tiles,
            tally: scene.tally,
            timings,
            graphs,
        }
    }
}

/// What the band loop of one scene counted.
struct Scene {
    runs: usize,
    fused_tiles: usize,
    tally: Tally,
}

/// The fused prediction of one tile window, with masked pixels filled before the graph and
/// invalid after; returns (disparity, score, whether a second scale was fused).
fn predict_tile(
    engine: &mut Engine,
    setup: &Setup,
    threads: usize,
    (l, r): (&Plane, &Plane),
    st: Option<(ViewStats, ViewStats)>,
    interior: Interior,
) -> Result<(Plane, Plane, bool)> {
    // masked pixels take the view's mean: standardised, they are 0 (docs/DESIGN.md §2.6)
    let filled = setup.masked.then(|| {
        let mean = |p: &Plane, s: Option<f32>| s.unwrap_or_else(|| valid_mean(p));
        (
            fill_masked(l, mean(l, st.map(|s| s.0.mean))),
            fill_masked(r, mean(r, st.map(|s| s.1.mean))),
        )
    });
    let (lv, rv) = match &filled {
        Some((a, b)) => (a.as_ref().unwrap_or(l), b.as_ref().unwrap_or(r)),
        None => (l, r),
    };
    let mut pred = fusion::predict(
        engine,
        lv,
        rv,
        st,
        &setup.scales,
        setup.post,
        threads,
        Some(interior),
    )?;
    if matches!(&filled, Some((Some(_), _))) {
        invalidate_masked(l, &mut pred.disp, &mut pred.score);
    }
    Ok((pred.disp, pred.score, !pred.fused.is_empty()))
}

/// Bytes one graph run needs per pixel of its input, at least: measured peak RSS over input
/// pixels is about 1.8 KiB for the default model and 0.7 KiB for the tiny one (`--json`
/// `peak_rss_mib` of one-tile runs); half a KiB keeps the estimate a lower bound for any
/// shipped model, so that only hopeless settings are refused.
const MIN_GRAPH_BYTES_PER_PIXEL: u64 = 512;

/// Refuses a tiling whose largest window (at the largest scale) cannot fit in the memory this
/// process can get, before anything is read: a whole-scene tile of a 30000 px scene would
/// otherwise end in an allocation abort.
fn check_memory(plan: &Plan, scales: &[Scale]) -> Result<()> {
    let (ww, wh) = plan.max_window();
    let s = scales.iter().copied().max().unwrap_or(Scale::ONE);
    let need = (s.size(ww) as u64)
        .saturating_mul(s.size(wh) as u64)
        .saturating_mul(MIN_GRAPH_BYTES_PER_PIXEL);
    match cbem_core::sys::available_memory_bytes() {
        Some(avail) if need > avail => Err(crate::error::Error::Param {
            param: Param::Tile,
            problem: ParamProblem::Memory {
                need_mib: need >> 20,
                avail_mib: avail >> 20,
            },
        }),
        _ => Ok(()),
    }
}

/// A copy of `p` with its masked (NaN) pixels set to `value`, or None when it has none.
fn fill_masked(p: &Plane, value: f32) -> Option<Plane> {
    p.data.iter().any(|v| v.is_nan()).then(|| {
        let data = p
            .data
            .iter()
            .map(|&v| if v.is_nan() { value } else { v })
            .collect();
        Plane::new(p.width, p.height, data)
    })
}

/// The mean of a plane's valid (non-NaN) pixels; 0 when it has none.
fn valid_mean(p: &Plane) -> f32 {
    let (s, n) = p
        .data
        .iter()
        .filter(|v| !v.is_nan())
        .fold((0f64, 0usize), |(s, n), &v| (s + f64::from(v), n + 1));
    if n > 0 {
        (s / n as f64) as f32
    } else {
        0.0
    }
}

/// Marks the outputs invalid where the reference view `l` is masked.
fn invalidate_masked(l: &Plane, disp: &mut Plane, score: &mut Plane) {
    for (i, v) in l.data.iter().enumerate() {
        if v.is_nan() {
            disp.data[i] = INVALID_DISP;
            score.data[i] = INVALID_DISP;
        }
    }
}

/// Runs an `infer` job with the onnxruntime library at `ort_lib` (None: the default lookup, see
/// [`ort::locate`]) on `threads` intra-op threads.
pub fn infer(job: &Job, ort_lib: Option<&Path>, threads: usize) -> Result<InferReport> {
    job.check_outputs()?;
    let t = Instant::now();
    let views = Views::open(&job.left, &job.right)?;
    let read_ms = ms_since(t);
    let mut m = Matcher::load_with(&job.model, ort_lib, threads, job.conv3d)?;
    let load_ms = m.load_ms;
    m.infer_views(job, views, read_ms, load_ms)
}

/// What a finished run measured, for [`report`].
struct Finished {
    warnings: Vec<String>,
    lib: ort::Located,
    threads: usize,
    conv3d: Conv3dKernel,
    size: (usize, usize),
    runs: usize,
    fused_tiles: usize,
    tally: Tally,
    timings: InferTimings,
    graphs: Spent,
}

fn report(job: &Job, setup: &Setup, run: Finished) -> InferReport {
    let (w, h) = run.size;
    let mpx = (w * h) as f64 / 1e6;
    let infer_ms = run.timings.infer_ms;
    InferReport {
        model: job.model.clone(),
        ort_lib: run.lib.path,
        threads: run.threads,
        conv3d: run.conv3d,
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
        graphs: run.graphs,
        mpx_per_s: if infer_ms > 0.0 {
            mpx / (infer_ms / 1e3)
        } else {
            0.0
        },
        s_per_mpx: infer_ms / 1e3 / mpx,
        peak_rss_mib: peak_rss_mib(),
        warnings: run.warnings,
    }
}
