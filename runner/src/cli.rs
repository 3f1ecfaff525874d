//! The `cbem-run` command line: argument parsing and the `infer` and `eval` commands.

use crate::error::{Error, Result};
use crate::model::Engine;
use crate::{model, ortlib, preview};
use cbem::data::dataset::{list_pairs, load_sample, Format};
use cbem::data::raster::{read_raster, write_disparity_tiff, Plane};
use cbem::metrics::{DispStats, EvalReport};
use clap::{Args, Parser, Subcommand};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Disparity value written where the model gave no usable (finite) value: the project-wide invalid
/// marker (US3D convention).
pub const INVALID: f32 = cbem::data::raster::INVALID_DISP;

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
}

/// Arguments of `cbem-run infer`.
#[derive(Debug, Args)]
pub struct InferArgs {
    /// Model folder with model.json (default: models/default, else models/tiny).
    #[arg(long, value_name = "DIR")]
    pub model: Option<PathBuf>,
    /// Left (reference) view: TIFF or PNG, 1 or 3 bands, 8/16-bit or float.
    #[arg(long, value_name = "FILE")]
    pub left: PathBuf,
    /// Right view, same size as the left.
    #[arg(long, value_name = "FILE")]
    pub right: PathBuf,
    /// Output disparity: float32 TIFF, -999 where invalid, the left view's GeoTIFF tags.
    #[arg(long, value_name = "DISP.tif")]
    pub out: PathBuf,
    /// Also write a colour preview PNG with a legend strip.
    #[arg(long, value_name = "P.png")]
    pub preview: Option<PathBuf>,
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
    /// Dataset layout: us3d, whu or folder.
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
}

/// Runs a parsed command line, printing its report on stdout.
pub fn run(cli: Cli) -> Result<()> {
    let threads = resolve_threads(cli.threads)?;
    match cli.command {
        Command::Infer(a) => {
            let report = infer(&a, cli.ort_lib.as_deref(), threads)?;
            print_report(&report, cli.json, InferReport::text)
        }
        Command::Eval(a) => {
            let report = eval(&a, cli.ort_lib.as_deref(), threads, cli.json)?;
            print_report(&report, cli.json, EvalSummary::text)
        }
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

/// Fails before any expensive work when an output cannot possibly be written; the atomic writer
/// would catch it too, but only after the whole inference.
fn check_output_parent(path: &Path, what: &str) -> Result<()> {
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

/// Timings of one `infer` run, in milliseconds.
#[derive(Debug, Serialize)]
pub struct InferTimings {
    /// Decoding both views.
    pub read_ms: f64,
    /// Loading onnxruntime and building the session.
    pub load_ms: f64,
    /// The graph run itself.
    pub infer_ms: f64,
    /// Writing the TIFF and the preview.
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
    /// Preview PNG written, if any.
    pub preview: Option<PathBuf>,
    /// Pixels written as -999 because the model gave a non-finite value.
    pub invalid_pixels: usize,
    /// Smallest and largest valid disparity.
    pub disparity_min_max: Option<(f32, f32)>,
    /// Timings.
    pub timings: InferTimings,
    /// Inference throughput in megapixels per second.
    pub mpx_per_s: f64,
}

impl InferReport {
    fn text(&self) -> String {
        let t = &self.timings;
        let mut s = format!(
            "disparity {}x{} -> {}\n",
            self.width,
            self.height,
            self.out.display()
        );
        if let Some(p) = &self.preview {
            s += &format!("preview -> {}\n", p.display());
        }
        if let Some((lo, hi)) = self.disparity_min_max {
            s += &format!("disparity range {lo:.2} .. {hi:.2} px");
        }
        if self.invalid_pixels > 0 {
            s += &format!(", {} invalid pixel(s) written as -999", self.invalid_pixels);
        }
        s += "\n";
        s += &format!(
            "time: read {:.1} ms, load {:.1} ms, infer {:.1} ms ({:.2} Mpx/s, {} thread(s)), write {:.1} ms\n",
            t.read_ms, t.load_ms, t.infer_ms, self.mpx_per_s, self.threads, t.write_ms
        );
        s
    }
}

fn read_view(path: &Path) -> Result<(cbem::data::raster::Raster, Plane)> {
    let raster = read_raster(path)?;
    let plane = raster.intensity(path)?;
    Ok((raster, plane))
}

fn mpx_per_s(pixels: usize, ms: f64) -> f64 {
    if ms > 0.0 {
        pixels as f64 / 1e6 / (ms / 1e3)
    } else {
        0.0
    }
}

/// `cbem-run infer`.
pub fn infer(a: &InferArgs, ort_lib: Option<&Path>, threads: usize) -> Result<InferReport> {
    let dir = model_dir(a.model.as_deref())?;
    check_output_parent(&a.out, "--out")?;
    if let Some(p) = &a.preview {
        check_output_parent(p, "--preview")?;
        if p == &a.out {
            return Err(Error::Usage(
                "--preview and --out name the same file".into(),
            ));
        }
    }

    let t = Instant::now();
    let (left_raster, left) = read_view(&a.left)?;
    let (_, right) = read_view(&a.right)?;
    if (left.width, left.height) != (right.width, right.height) {
        return Err(cbem::Error::SizeMismatch {
            what: format!("left {} and right {}", a.left.display(), a.right.display()),
            a_w: left.width,
            a_h: left.height,
            b_w: right.width,
            b_h: right.height,
        }
        .into());
    }
    let read_ms = ms(t);

    let t = Instant::now();
    let lib = ortlib::locate(ort_lib)?;
    let env = ortlib::init(&lib)?;
    let mut engine = Engine::load(&env, &dir, threads)?;
    let load_ms = ms(t);

    let t = Instant::now();
    let (mut disp, _sigma) = engine.run(&left, &right)?;
    let infer_ms = ms(t);
    let invalid_pixels = sanitize(&mut disp);

    let t = Instant::now();
    write_disparity_tiff(&a.out, &disp, left_raster.geo.as_ref())?;
    let range = engine.manifest().disparity_range;
    if let Some(p) = &a.preview {
        preview::write(p, &disp, range.min, range.max)?;
    }
    let write_ms = ms(t);

    let disparity_min_max =
        disp.data
            .iter()
            .filter(|v| **v != INVALID)
            .fold(None, |acc: Option<(f32, f32)>, &v| match acc {
                None => Some((v, v)),
                Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
            });
    Ok(InferReport {
        model: dir,
        ort_lib: lib.path,
        threads,
        width: left.width,
        height: left.height,
        out: a.out.clone(),
        preview: a.preview.clone(),
        invalid_pixels,
        disparity_min_max,
        mpx_per_s: mpx_per_s(left.width * left.height, infer_ms),
        timings: InferTimings {
            read_ms,
            load_ms,
            infer_ms,
            write_ms,
        },
    })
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
    /// Mean inference time per pair in milliseconds (graph run only).
    pub ms_per_pair: f64,
    /// Inference throughput in megapixels per second over all pairs.
    pub mpx_per_s: f64,
}

impl EvalSummary {
    fn text(&self) -> String {
        format!(
            "{} pair(s) from {} ({}), range [{}, {}), model {}\n{}mean/image bad1 {:.2} %\ntime: load {:.1} ms, {:.1} ms per pair, {:.2} Mpx/s, {} thread(s)\n",
            self.pairs,
            self.data.display(),
            self.format,
            self.range.0,
            self.range.1,
            self.model.display(),
            self.metrics.table(),
            100.0 * self.mean_per_image_bad1,
            self.load_ms,
            self.ms_per_pair,
            self.mpx_per_s,
            self.threads
        )
    }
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
        .map_err(|e: cbem::Error| Error::Usage(format!("--format {}: {e}", a.format)))?;
    let dir = model_dir(a.model.as_deref())?;
    // list_pairs reports a missing folder and an empty listing itself.
    let pairs = list_pairs(&a.data, format)?;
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
    let load_ms = ms(t);
    let range = engine.manifest().disparity_range;
    let (dmin, dmax) = (a.dmin.unwrap_or(range.min), a.dmax.unwrap_or(range.max));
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
    let (mut infer_ms, mut pixels) = (0.0, 0usize);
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
            return Err(cbem::Error::SizeMismatch {
                what: format!("pair {}: ground truth and left view", pair.name),
                a_w: gt.width,
                a_h: gt.height,
                b_w: sample.left.width,
                b_h: sample.left.height,
            }
            .into());
        }
        let t = Instant::now();
        let (mut disp, _sigma) = engine.run(&sample.left, &sample.right)?;
        infer_ms += ms(t);
        pixels += disp.width * disp.height;
        // Metrics see the raw output: they count a non-finite prediction as an error, whereas
        // the invalid marker written to disk would read as a (huge) ordinary value.
        let mut stats = DispStats::default();
        stats.accumulate(&disp.data, &gt.data, dmin, dmax);
        metrics.push(sample.name.clone(), stats);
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
        ms_per_pair: infer_ms / pairs.len() as f64,
        mpx_per_s: mpx_per_s(pixels, infer_ms),
    })
}
