//! The `cbem-run` command line: argument parsing and the `infer` and `eval` commands.

use crate::error::{Error, Result};
use crate::model::Engine;
use crate::scene::{InferReport, Job};
use crate::{dev, model, ortlib, preview, scene};
use cbem_core::data::dataset::{list_pairs, load_sample, Format};
use cbem_core::data::raster::{write_disparity_tiff, Plane};
use cbem_core::metrics::{auroc, sparsification, DispStats, EvalReport};
use clap::{Args, Parser, Subcommand};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Disparity value written where the model gave no usable (finite) value: the project-wide invalid
/// marker (US3D convention).
pub const INVALID: f32 = cbem_core::data::raster::INVALID_DISP;

/// Command-line arguments of `cbem-run`.
#[derive(Debug, Parser)]
#[command(
    name = "cbem-run",
    version,
    about = "Run cbem-stereo models with onnxruntime on CPU: dense signed disparity for rectified pairs"
)]
pub struct Cli {
    /// The onnxruntime shared library (default: $ORT_DYLIB_PATH, then the project's .ort/, then
    /// next to this executable).
    #[arg(
        long,
        global = true,
        value_name = "PATH",
        help_heading = "Global options"
    )]
    pub ort_lib: Option<PathBuf>,
    /// onnxruntime intra-op threads (default: all available cores).
    #[arg(long, global = true, value_name = "N", help_heading = "Global options")]
    pub threads: Option<usize>,
    /// Print one JSON document on stdout instead of text.
    #[arg(long, global = true, help_heading = "Global options")]
    pub json: bool,
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Disparity for one rectified pair.
    Infer(InferArgs),
    /// Run every pair of a labelled dataset and report EPE, D1 and bad1.
    Eval(EvalArgs),
    /// Developer tools (scene mosaics, map differences, receptive field).
    #[command(subcommand, hide = true)]
    Dev(dev::Dev),
}

/// Arguments of `cbem-run infer`.
///
/// Scenes of any size run tile by tile with memory bounded by the tile size: each tile reads only
/// its window of a TIFF input (tiled or striped, any compression the `tiff` crate reads; a striped
/// TIFF still decodes one full-width strip at a time), and the outputs are tiled TIFFs written
/// tile by tile. `--right-out`/`--lr-mask` also hold one band of tile rows at full width. PNG
/// inputs are decoded whole, so large scenes belong in TIFF. NaN or infinite input pixels are an error
/// (with their count and first location), never silently masked.
#[derive(Debug, Args)]
pub struct InferArgs {
    /// Model folder with model.json (default: models/default, else models/tiny).
    #[arg(long, value_name = "DIR")]
    pub model: Option<PathBuf>,
    /// Left (reference) view: TIFF or PNG, 1/3/4 bands, 8/16-bit or single-band float.
    #[arg(long, value_name = "FILE")]
    pub left: PathBuf,
    /// Right view, same size as the left (its radiometry may differ: the graph standardises each
    /// view separately).
    #[arg(long, value_name = "FILE")]
    pub right: PathBuf,
    /// Output disparity: tiled, deflated float32 TIFF (tiles of --tile px, rounded up to a
    /// multiple of 16), -999 where invalid (GDAL_NODATA), the left view's GeoTIFF tags.
    #[arg(long, value_name = "DISP.tif")]
    pub out: PathBuf,
    /// Error score, float32 TIFF, higher = less trustworthy: CBEM's probability that the
    /// disparity is off by more than 1 px when the model folder has a CBEM graph (cbem.onnx),
    /// else the core's sigma (predicted uncertainty in px).
    #[arg(long, value_name = "SCORE.tif")]
    pub score: Option<PathBuf>,
    /// Right-view disparity, float32 TIFF in SPEC §2's convention for the right view (its pixel x
    /// matches the left pixel x - d), so it has the opposite sign of the left disparity.
    #[arg(long, value_name = "RDISP.tif")]
    pub right_out: Option<PathBuf>,
    /// Left-right consistency mask: u8 TIFF, 1 where |d_l(x) - d_r'(x - d_l(x))| <= 1 px (d_r' the
    /// right disparity with the left's sign), 0 elsewhere. Costs a second pass of the model.
    #[arg(long, value_name = "MASK.tif")]
    pub lr_mask: Option<PathBuf>,
    /// Colour preview PNG over the disparities found, with a legend strip (white tick at zero;
    /// subsampled to at most 2048 px on its long side);
    /// with --score, the score map is shown to the right of the disparity.
    #[arg(long, value_name = "P.png")]
    pub preview: Option<PathBuf>,
    /// Lowest disparity to search (default: the model's). The range may be moved anywhere but not
    /// widened beyond the model's.
    #[arg(long, allow_negative_numbers = true, value_name = "PX")]
    pub min_disp: Option<f32>,
    /// Upper end (exclusive) of the searched range (default: the model's).
    #[arg(long, allow_negative_numbers = true, value_name = "PX")]
    pub max_disp: Option<f32>,
    /// Interior tile side in pixels; 0 runs the whole scene as one tile (memory grows with it).
    #[arg(long, value_name = "PX", default_value_t = scene::DEFAULT_TILE)]
    pub tile: usize,
    /// Context margin around every tile in pixels (default: twice the measured receptive field).
    #[arg(long, value_name = "PX", default_value_t = scene::DEFAULT_MARGIN)]
    pub margin: usize,
    /// Standardise every tile by the whole scene's mean and std (as a whole-image run would)
    /// instead of its own: auto does it when the scene is more than one tile and the model's
    /// graph has the `left_stats`/`right_stats` inputs (older graphs are run as before).
    #[arg(long, value_enum, default_value_t = scene::SceneStats::Auto)]
    pub scene_stats: scene::SceneStats,
    /// Input scales the core runs at, fused by the post-filter: a list such as 1 or 1,2 (the first
    /// is the base run), or auto = 1,2 for a model with a CBEM graph (its score weighs the
    /// scales' votes) and 1 otherwise. A scale s > 1 runs the core on views upsampled by s
    /// (finer depth edges, 1/s of the range, s^2 the time) and is only used where the base run's
    /// disparities lie well inside that range; see the model card for its measured effect.
    #[arg(long, value_name = "LIST", default_value = "auto")]
    pub scales: crate::fusion::ScaleChoice,
    /// Post-filter.
    #[command(flatten)]
    pub post: PostArgs,
}

/// The edge-aware post-filter options shared by `infer` and `eval`.
#[derive(Debug, Args, Clone, Copy)]
pub struct PostArgs {
    /// Radius of the edge-aware weighted-median post-filter guided by the reference view
    /// (window 2r + 1); 0 turns it off. It moves depth edges onto intensity edges; see the model
    /// card for its measured effect. With one scale the score is that of the unfiltered
    /// disparity; with fused scales CBEM scores the fused disparity.
    #[arg(long, value_name = "PX", default_value_t = crate::postfilter::WeightedMedian::DEFAULT.radius)]
    pub wmf_radius: usize,
    /// Intensity scale of the post-filter's weights, in standard deviations of the reference view.
    #[arg(long, value_name = "K", default_value_t = crate::postfilter::WeightedMedian::DEFAULT.sigma_rel)]
    pub wmf_sigma: f32,
    /// Let only left-right consistent pixels vote in the post-filter, which fills occlusions from
    /// their look-alike neighbours; runs the model a second time on the mirrored pair.
    #[arg(long)]
    pub lr_fill: bool,
    /// Give every pixel a full vote in the post-filter. By default, with a model that has a CBEM
    /// graph, each vote is weighted by 1 - the pixel's CBEM score so that trusted neighbours
    /// outvote doubtful ones.
    #[arg(long = "no-score-votes", action = clap::ArgAction::SetFalse)]
    pub score_votes: bool,
}

impl PostArgs {
    /// The filter parameters, checked.
    pub fn filter(&self) -> Result<crate::postfilter::WeightedMedian> {
        if !(self.wmf_sigma.is_finite() && self.wmf_sigma > 0.0) {
            return Err(Error::Usage(format!(
                "--wmf-sigma must be a positive number, got {}",
                self.wmf_sigma
            )));
        }
        if self.wmf_radius > 64 {
            return Err(Error::Usage(format!(
                "--wmf-radius {} is above the supported 64 px",
                self.wmf_radius
            )));
        }
        if self.lr_fill && self.wmf_radius == 0 {
            return Err(Error::Usage(
                "--lr-fill needs the post-filter (--wmf-radius > 0)".into(),
            ));
        }
        Ok(crate::postfilter::WeightedMedian {
            radius: self.wmf_radius,
            sigma_rel: self.wmf_sigma,
            lr_support: self.lr_fill,
            score_votes: self.score_votes,
        })
    }
}

/// Arguments of `cbem-run eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Model folder with model.json (default: models/default, else models/tiny).
    #[arg(long, value_name = "DIR")]
    pub model: Option<PathBuf>,
    /// Dataset folder.
    #[arg(long, value_name = "DIR")]
    pub data: PathBuf,
    /// Dataset layout: us3d, whu, folder or sceneflow.
    #[arg(long, value_name = "FORMAT")]
    pub format: String,
    /// Write each predicted disparity as <name>.tif (and a preview <name>.png) into this folder.
    #[arg(long, value_name = "DIR")]
    pub out_dir: Option<PathBuf>,
    /// Lower end of the evaluated disparity range (default: the model's range).
    #[arg(long, allow_negative_numbers = true)]
    pub dmin: Option<f32>,
    /// Upper end (exclusive) of the evaluated range (default: the model's range).
    #[arg(long, allow_negative_numbers = true)]
    pub dmax: Option<f32>,
    /// Also write the per-image and pooled metrics, with the AUROC and sparsification curve of
    /// the score (sigma) against |err| > 1 px, to this JSON file.
    #[arg(long, value_name = "REPORT.json")]
    pub report: Option<PathBuf>,
    /// Input scales the core runs at, fused by the post-filter: a list such as 1 or 1,2 (the first
    /// is the base run), or auto = 1,2 for a model with a CBEM graph (its score weighs the
    /// scales' votes) and 1 otherwise. A scale s > 1 runs the core on views upsampled by s
    /// (finer depth edges, 1/s of the range, s^2 the time) and is only used where the base run's
    /// disparities lie well inside that range; see the model card for its measured effect.
    #[arg(long, value_name = "LIST", default_value = "auto")]
    pub scales: crate::fusion::ScaleChoice,
    /// Post-filter.
    #[command(flatten)]
    pub post: PostArgs,
}

/// Runs a parsed command line, printing its report on stdout.
pub fn run(cli: Cli) -> Result<()> {
    let threads = resolve_threads(cli.threads)?;
    match cli.command {
        Command::Infer(a) => {
            let report = infer(&a, cli.ort_lib.as_deref(), threads, !cli.json)?;
            print_report(&report, cli.json, InferReport::text)
        }
        Command::Eval(a) => {
            let report = eval(&a, cli.ort_lib.as_deref(), threads, cli.json)?;
            print_report(&report, cli.json, EvalSummary::text)
        }
        Command::Dev(d) => dev::run(&d, cli.ort_lib.as_deref(), threads),
    }
}

fn print_report<T: Serialize>(report: &T, json: bool, text: fn(&T) -> String) -> Result<()> {
    if json {
        let doc = serde_json::to_string_pretty(report)
            .map_err(|e| Error::Usage(format!("cannot render the JSON report: {e}")))?;
        println!("{doc}");
    } else {
        print!("{}", text(report));
    }
    Ok(())
}

fn resolve_threads(requested: Option<usize>) -> Result<usize> {
    match requested {
        Some(0) => Err(Error::Usage("--threads must be at least 1".into())),
        Some(n) => Ok(n),
        None => Ok(std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)),
    }
}

fn model_dir(arg: Option<&Path>) -> Result<PathBuf> {
    match arg {
        Some(p) => Ok(p.to_path_buf()),
        None => model::default_model_dir(),
    }
}

/// Replaces non-finite model outputs with the invalid marker, so that downstream tools that only
/// know -999 never see NaN. Returns how many values were replaced.
pub fn sanitize(disp: &mut Plane) -> usize {
    let mut n = 0;
    for v in &mut disp.data {
        if !v.is_finite() {
            *v = INVALID;
            n += 1;
        }
    }
    n
}

/// Mean over the finite values (images without valid pixels give NaN and are left out).
fn mean_finite(values: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = values
        .filter(|v| v.is_finite())
        .fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    if n == 0 {
        f64::NAN
    } else {
        sum / n as f64
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// `cbem-run infer`: resolves the arguments and runs [`scene::infer`].
pub fn infer(
    a: &InferArgs,
    ort_lib: Option<&Path>,
    threads: usize,
    progress: bool,
) -> Result<InferReport> {
    let job = Job {
        model: model_dir(a.model.as_deref())?,
        left: a.left.clone(),
        right: a.right.clone(),
        out: a.out.clone(),
        score: a.score.clone(),
        right_out: a.right_out.clone(),
        lr_mask: a.lr_mask.clone(),
        preview: a.preview.clone(),
        range: (a.min_disp, a.max_disp),
        tile: a.tile,
        margin: a.margin,
        scene_stats: a.scene_stats,
        post: a.post.filter()?,
        scales: a.scales.clone(),
        progress,
    };
    scene::infer(&job, ort_lib, threads)
}

fn mpx_per_s(pixels: usize, ms: f64) -> f64 {
    if ms > 0.0 {
        pixels as f64 / 1e6 / (ms / 1e3)
    } else {
        0.0
    }
}

/// What `eval` measured, for the text or JSON report.
#[derive(Debug, Serialize)]
pub struct EvalSummary {
    /// Model folder used.
    pub model: PathBuf,
    /// Dataset folder.
    pub data: PathBuf,
    /// Dataset layout.
    pub format: String,
    /// Evaluated range [dmin, dmax).
    pub range: (f32, f32),
    /// Number of pairs.
    pub pairs: usize,
    /// Intra-op threads.
    pub threads: usize,
    /// Pooled and per-image metrics.
    pub metrics: EvalReport,
    /// Mean of the per-image bad1 fractions (the report itself carries the EPE and D1 means).
    pub mean_per_image_bad1: f64,
    /// Session creation time in milliseconds.
    pub load_ms: f64,
    /// The post-filter applied to every disparity (None: none).
    pub post_filter: Option<crate::postfilter::WeightedMedian>,
    /// Input scales the core ran at (the base first; see `--scales`).
    pub scales: Vec<usize>,
    /// Pairs on which a scale beyond the base was used (the others' disparities did not fit
    /// its range).
    pub fused_pairs: usize,
    /// Mean inference time per pair in milliseconds (graph run and post-filter).
    pub ms_per_pair: f64,
    /// Inference throughput in megapixels per second over all pairs.
    pub mpx_per_s: f64,
}

impl EvalSummary {
    fn text(&self) -> String {
        format!(
            "{} pair(s) from {} ({}), range [{}, {}), model {}, {}, {}\n{}mean/image bad1 {:.2} %\ntime: load {:.1} ms, {:.1} ms per pair, {:.2} Mpx/s, {} thread(s)\n",
            self.pairs,
            self.data.display(),
            self.format,
            self.range.0,
            self.range.1,
            self.model.display(),
            crate::postfilter::WeightedMedian::describe(self.post_filter),
            crate::fusion::describe(&self.scales, self.fused_pairs, self.pairs, "pairs"),
            self.metrics.table(),
            100.0 * self.mean_per_image_bad1,
            self.load_ms,
            self.ms_per_pair,
            self.mpx_per_s,
            self.threads
        )
    }
}

/// How well the score ranks the errors of one image (or of all pixels pooled).
///
/// Pooling needs every valid pixel's (score, prediction, truth) at once, 12 bytes a pixel; eval
/// sets are tiles of a few megapixels, so that is accepted here (`infer` never does it).
#[derive(Debug, Serialize)]
pub struct ScoreQuality {
    /// Image name, or "pooled".
    pub name: String,
    /// AUROC of the score for |d - gt| > 1 px; None when one class is empty.
    pub auroc: Option<f64>,
    /// (k %, EPE of the k % lowest-score pixels), k = 10..100.
    pub sparsification: Vec<(u32, f64)>,
}

/// `cbem-run eval`.
pub fn eval(
    a: &EvalArgs,
    ort_lib: Option<&Path>,
    threads: usize,
    quiet: bool,
) -> Result<EvalSummary> {
    let format: Format = a
        .format
        .parse()
        .map_err(|e: cbem_core::Error| Error::Usage(format!("--format {}: {e}", a.format)))?;
    let mut post = a.post.filter()?;
    let dir = model_dir(a.model.as_deref())?;
    // list_pairs reports a missing folder and an empty listing itself.
    let pairs = list_pairs(&a.data, format)?;
    if let Some(r) = &a.report {
        scene::check_output_parent(r, "--report")?;
    }
    if let Some(out) = &a.out_dir {
        std::fs::create_dir_all(out).map_err(|source| Error::Io {
            path: out.clone(),
            source,
        })?;
    }

    let t = Instant::now();
    let lib = ortlib::locate(ort_lib)?;
    let env = ortlib::init(&lib)?;
    let mut engine = Engine::load(&env, &dir, threads)?;
    // score votes need a CBEM score; the report says what was applied
    post.score_votes &= engine.has_cbem();
    let scales = a.scales.resolve(engine.has_cbem());
    let load_ms = ms(t);
    let range = engine.manifest().disparity_range;
    let base_range = engine.range_at(scales[0]);
    let (dmin, dmax) = (
        a.dmin.unwrap_or(base_range.0),
        a.dmax.unwrap_or(base_range.1),
    );
    if dmin >= dmax {
        return Err(Error::Usage(format!(
            "evaluated range [{dmin}, {dmax}) is empty"
        )));
    }

    let bar = if quiet {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(pairs.len() as u64)
    };
    let mut metrics = EvalReport::default();
    let mut per_image_score = Vec::new();
    let (mut all_score, mut all_pred, mut all_gt) = (Vec::new(), Vec::new(), Vec::new());
    let (mut infer_ms, mut pixels) = (0.0, 0usize);
    let mut fused_pairs = 0usize;
    for pair in &pairs {
        bar.set_message(pair.name.clone());
        let sample = load_sample(pair)?;
        let gt = sample.disp.as_ref().ok_or_else(|| {
            Error::Usage(format!(
                "pair {}: no ground-truth disparity to evaluate against",
                pair.name
            ))
        })?;
        if (gt.width, gt.height) != (sample.left.width, sample.left.height) {
            return Err(cbem_core::Error::SizeMismatch {
                what: format!("pair {}: ground truth and left view", pair.name),
                a_w: gt.width,
                a_h: gt.height,
                b_w: sample.left.width,
                b_h: sample.left.height,
            }
            .into());
        }
        let t = Instant::now();
        let pred = crate::fusion::predict(
            &mut engine,
            &sample.left,
            &sample.right,
            None,
            &scales,
            post,
            threads,
            None,
        )?;
        fused_pairs += usize::from(!pred.fused.is_empty());
        let (mut disp, sigma) = (pred.disp, pred.score);
        infer_ms += ms(t);
        pixels += disp.width * disp.height;
        // Metrics see the raw output: they count a non-finite prediction as an error, whereas
        // the invalid marker written to disk would read as a (huge) ordinary value.
        let mut stats = DispStats::default();
        stats.accumulate(&disp.data, &gt.data, dmin, dmax);
        metrics.push(sample.name.clone(), stats);
        if a.report.is_some() {
            per_image_score.push(ScoreQuality {
                name: sample.name.clone(),
                auroc: auroc(&sigma.data, &disp.data, &gt.data, dmin, dmax),
                sparsification: sparsification(&sigma.data, &disp.data, &gt.data, dmin, dmax),
            });
            all_score.extend_from_slice(&sigma.data);
            all_pred.extend_from_slice(&disp.data);
            all_gt.extend_from_slice(&gt.data);
        }
        if let Some(out) = &a.out_dir {
            sanitize(&mut disp);
            write_disparity_tiff(
                &out.join(format!("{}.tif", sample.name)),
                &disp,
                sample.geo.as_ref(),
            )?;
            preview::write(
                &out.join(format!("{}.png", sample.name)),
                &disp,
                range.min,
                range.max,
            )?;
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let pooled_score = ScoreQuality {
        name: "pooled".into(),
        auroc: auroc(&all_score, &all_pred, &all_gt, dmin, dmax),
        sparsification: sparsification(&all_score, &all_pred, &all_gt, dmin, dmax),
    };
    if let Some(path) = &a.report {
        let what = if engine.has_cbem() {
            "CBEM error probability; AUROC against |d - gt| > 1 px"
        } else {
            "model sigma (predicted uncertainty); AUROC against |d - gt| > 1 px"
        };
        let doc = serde_json::json!({
            "model": dir,
            "data": a.data,
            "format": a.format,
            "range": [dmin, dmax],
            "metrics": &metrics,
            "score": {
                "what": what,
                "pooled": pooled_score,
                "per_image": per_image_score,
            },
        });
        let text = serde_json::to_string_pretty(&doc)
            .map_err(|e| Error::Usage(format!("cannot render the JSON report: {e}")))?;
        cbem_core::fsutil::write_atomic(path, text.as_bytes())?;
    }
    Ok(EvalSummary {
        model: dir,
        data: a.data.clone(),
        format: a.format.clone(),
        range: (dmin, dmax),
        pairs: pairs.len(),
        threads,
        mean_per_image_bad1: mean_finite(metrics.per_image.iter().map(|(_, s)| s.bad1())),
        metrics,
        load_ms,
        post_filter: post.active(),
        scales,
        fused_pairs,
        ms_per_pair: infer_ms / pairs.len() as f64,
        mpx_per_s: mpx_per_s(pixels, infer_ms),
    })
}
