//! The `cbem-run` command line as clap structs; the flags' help texts are the user's manual.

use super::dev;
use crate::infer::{SceneStats, DEFAULT_MARGIN, DEFAULT_TILE};
use crate::ort::Conv3dKernel;
use crate::post::{ScaleChoice, UpscaledPass, WeightedMedian};
use cbem_core::cli::FormatArg;
use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;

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
    /// Which kernel runs the models' 3-D convolutions: cbem (the project's, as an onnxruntime
    /// custom operator, where AVX-512 or AVX2 is available), cbem-bf16 (the same with bf16
    /// operands and f32 sums, where AVX-512 BF16 is available; else as cbem), onnxruntime (its
    /// own Conv), or auto (cbem with AVX-512, where it is the faster, onnxruntime otherwise).
    #[arg(
        long,
        global = true,
        value_name = "KERNEL",
        default_value = "auto",
        help_heading = "Global options"
    )]
    pub conv3d: Conv3dKernel,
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
    /// Right-view disparity, float32 TIFF in docs/DESIGN.md §2's convention for the right view (its pixel x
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
    #[arg(long, value_name = "PX", default_value_t = DEFAULT_TILE)]
    pub tile: usize,
    /// Context margin around every tile in pixels (default: twice the measured receptive field).
    #[arg(long, value_name = "PX", default_value_t = DEFAULT_MARGIN)]
    pub margin: usize,
    /// Standardise every tile by the whole scene's mean and std (as a whole-image run would)
    /// instead of its own: auto does it when the scene is more than one tile and the model's
    /// graph has the `left_stats`/`right_stats` inputs (older graphs are run as before).
    #[arg(long, value_enum, default_value_t = SceneStats::Auto)]
    pub scene_stats: SceneStats,
    /// Input scales the core runs at, fused by the post-filter: a list such as 1 or 1,2 or 1,1.75
    /// (multiples of 0.25 from 1 to 4; the first is the base run), or auto = 1,1.75 for a model
    /// with a CBEM graph (its score weighs the scales' votes) and 1 otherwise. A scale s > 1 runs
    /// the core on views upsampled by s (finer depth edges, 1/s of the range, s^2 the time) and
    /// is only used where the base run's disparities lie well inside that range; see the model
    /// card for its measured effect.
    #[arg(long, value_name = "LIST", default_value = "auto")]
    pub scales: ScaleChoice,
    /// How the upscaled runs of a two-scale fusion compute their answer: full (the whole network
    /// on the upsampled views) or last (its last stage alone, seeded by the base run: about half
    /// the time of full; needs the model folder's core_last.onnx). See the model card.
    #[arg(long, value_name = "PASS", default_value = "full")]
    pub upscaled_pass: UpscaledPass,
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
    #[arg(long, value_name = "PX", default_value_t = WeightedMedian::DEFAULT.radius)]
    pub wmf_radius: usize,
    /// Intensity scale of the post-filter's weights, in standard deviations of the reference view.
    #[arg(long, value_name = "K", default_value_t = WeightedMedian::DEFAULT.sigma_rel)]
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

/// Arguments of `cbem-run eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Model folder with model.json (default: models/default, else models/tiny).
    #[arg(long, value_name = "DIR")]
    pub model: Option<PathBuf>,
    /// Dataset folder.
    #[arg(long, value_name = "DIR")]
    pub data: PathBuf,
    /// Dataset layout.
    #[arg(long, value_enum, value_name = "FORMAT")]
    pub format: FormatArg,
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
    /// Input scales the core runs at, fused by the post-filter: a list such as 1 or 1,2 or 1,1.75
    /// (multiples of 0.25 from 1 to 4; the first is the base run), or auto = 1,1.75 for a model
    /// with a CBEM graph (its score weighs the scales' votes) and 1 otherwise. A scale s > 1 runs
    /// the core on views upsampled by s (finer depth edges, 1/s of the range, s^2 the time) and
    /// is only used where the base run's disparities lie well inside that range; see the model
    /// card for its measured effect.
    #[arg(long, value_name = "LIST", default_value = "auto")]
    pub scales: ScaleChoice,
    /// How the upscaled runs of a two-scale fusion compute their answer: full (the whole network
    /// on the upsampled views) or last (its last stage alone, seeded by the base run: about half
    /// the time of full; needs the model folder's core_last.onnx). See the model card.
    #[arg(long, value_name = "PASS", default_value = "full")]
    pub upscaled_pass: UpscaledPass,
    /// Post-filter.
    #[command(flatten)]
    pub post: PostArgs,
    /// Also rank the errors by the plain left-right check |d_l(x) - d_r(x - d_l(x))| (one more
    /// pass of the model per pair on the mirrored pair) and report its AUROC and
    /// sparsification next to the score's, on the same pixels (in the --report file).
    #[arg(long, requires = "report")]
    pub lr_baseline: bool,
}
