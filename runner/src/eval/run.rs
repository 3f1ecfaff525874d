//! `eval`: every pair of a labelled dataset through the model, with EPE, D1 and bad1 against
//! the ground truth and how well the error score ranks the errors.

use super::report::{mean_finite, mpx_per_s, EvalSummary, ScoreQuality};
use crate::error::{Error, OutputKind, RangeError, Result};
use crate::infer::job::check_output_parent;
use crate::ort::{self, Conv3dKernel, Engine};
use crate::post::lr::lr_distance;
use crate::post::{fusion, ScaleChoice, UpscaledPass, WeightedMedian};
use crate::preview;
use cbem_core::contract::sanitize;
use cbem_core::dataset::{list_pairs, load_sample, Format, PairPaths};
use cbem_core::io::tiff::write_disparity_tiff;
use cbem_core::metrics::raised::RAISED_PX;
use cbem_core::metrics::{auroc, sparsification, DispStats, EvalReport};
use cbem_core::plane::Plane;
use cbem_core::sys::ms_since;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What `eval` is asked to do.
#[derive(Debug, Clone)]
pub struct EvalJob {
    /// Model folder.
    pub model: PathBuf,
    /// Dataset folder.
    pub data: PathBuf,
    /// Dataset layout.
    pub format: Format,
    /// The layout as the user wrote it, for the reports.
    pub format_name: String,
    /// Folder for each predicted disparity (`<name>.tif`) and its preview (`<name>.png`).
    pub out_dir: Option<PathBuf>,
    /// Evaluated range [min, max); `None` takes the model's (at the base scale).
    pub range: (Option<f32>, Option<f32>),
    /// JSON report of the per-image and pooled metrics and the score's quality.
    pub report: Option<PathBuf>,
    /// Input scales the core runs at.
    pub scales: ScaleChoice,
    /// How the upscaled runs compute their answer.
    pub upscaled: UpscaledPass,
    /// The post-filter applied to every disparity.
    pub post: WeightedMedian,
    /// Show a progress bar on stderr.
    pub progress: bool,
    /// Also score the errors by the plain left-right check (one more model pass per pair).
    pub lr_baseline: bool,
    /// Which kernel runs the 3-D convolutions.
    pub conv3d: Conv3dKernel,
}

use cbem_core::metrics::disparity::HIGHEST_FRACTION;

/// Everything gathered over the pairs.
#[derive(Default)]
struct Gathered {
    metrics: EvalReport,
    per_image_score: Vec<ScoreQuality>,
    /// Every valid pixel's (score, prediction, truth), for the pooled score quality.
    pooled: (Vec<f32>, Vec<f32>, Vec<f32>),
    /// The left-right distance of the same pixels, with `lr_baseline`.
    pooled_lr: Vec<f32>,
    per_image_lr: Vec<ScoreQuality>,
    infer_ms: f64,
    pixels: usize,
    fused_pairs: usize,
    /// Pooled over each image's highest 5 % of valid ground-truth pixels.
    highest: DispStats,
    /// Pooled over the pixels far above their local ground.
    raised: DispStats,
}

/// The per-run constants of the pair loop.
struct Ctx<'a> {
    job: &'a EvalJob,
    scales: &'a [crate::post::Scale],
    post: WeightedMedian,
    threads: usize,
    range: (f32, f32),
    /// The model's native range, for the previews' colours.
    preview_range: (f32, f32),
}

/// Runs an `eval` job with the onnxruntime library at `ort_lib` (None: the default lookup) on
/// `threads` intra-op threads.
pub fn eval(job: &EvalJob, ort_lib: Option<&Path>, threads: usize) -> Result<EvalSummary> {
    // list_pairs reports a missing folder and an empty listing itself.
    let pairs = list_pairs(&job.data, job.format)?;
    if let Some(r) = &job.report {
        check_output_parent(r, OutputKind::Report)?;
    }
    if let Some(out) = &job.out_dir {
        std::fs::create_dir_all(out).map_err(|source| Error::Io {
            path: out.clone(),
            source,
        })?;
    }

    let t = Instant::now();
    let lib = ort::locate(ort_lib)?;
    let env = ort::init(&lib)?;
    let mut engine = Engine::load_with(&env, &job.model, threads, job.conv3d)?;
    engine.set_seeded_upscale(job.upscaled == UpscaledPass::Last)?;
    let mut post = job.post;
    // score votes need a CBEM score; the report says what was applied
    post.score_votes &= engine.has_cbem();
    let scales = job.scales.resolve(engine.has_cbem());
    let load_ms = ms_since(t);
    let mr = engine.manifest().disparity_range;
    let base_range = engine.range_at(scales[0].factor());
    let range = (
        job.range.0.unwrap_or(base_range.0),
        job.range.1.unwrap_or(base_range.1),
    );
    if range.0 >= range.1 {
        return Err(Error::Range(RangeError::EvalEmpty { range }));
    }
    let ctx = Ctx {
        job,
        scales: &scales,
        post,
        threads,
        range,
        preview_range: (mr.min, mr.max),
    };

    let bar = cbem_core::progress::bar("eval", "pairs", pairs.len(), 0, job.progress);
    let mut g = Gathered::default();
    for pair in &pairs {
        bar.set_message(pair.name.clone());
        evaluate_pair(&ctx, &mut engine, pair, &mut g)?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    if let Some(path) = &job.report {
        write_report(&ctx, engine.has_cbem(), path, &g)?;
    }
    let n = pairs.len();
    Ok(EvalSummary {
        model: job.model.clone(),
        data: job.data.clone(),
        format: job.format_name.clone(),
        range,
        pairs: n,
        threads,
        mean_per_image_bad1: mean_finite(g.metrics.per_image.iter().map(|(_, s)| s.bad1())),
        metrics: g.metrics,
        highest: g.highest,
        raised: g.raised,
        load_ms,
        post_filter: post.active(),
        scales: scales.clone(),
        fused_pairs: g.fused_pairs,
        ms_per_pair: g.infer_ms / n as f64,
        mpx_per_s: mpx_per_s(g.pixels, g.infer_ms),
    })
}

/// One pair: predicted, measured, and written when asked.
fn evaluate_pair(ctx: &Ctx, engine: &mut Engine, pair: &PairPaths, g: &mut Gathered) -> Result<()> {
    let sample = load_sample(pair)?;
    let gt = sample.disp.as_ref().ok_or_else(|| Error::NoGroundTruth {
        pair: pair.name.clone(),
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
    let mut run = |l: &Plane, r: &Plane| {
        fusion::predict(engine, l, r, None, ctx.scales, ctx.post, ctx.threads, None)
    };
    let pred = run(&sample.left, &sample.right)?;
    g.fused_pairs += usize::from(!pred.fused.is_empty());
    let (mut disp, sigma) = (pred.disp, pred.score);
    g.infer_ms += ms_since(t);
    g.pixels += disp.width * disp.height;
    let (dmin, dmax) = ctx.range;
    // Metrics see the raw output: they count a non-finite prediction as an error, whereas
    // the invalid marker written to disk would read as a (huge) ordinary value.
    let mut stats = DispStats::default();
    stats.accumulate(&disp.data, &gt.data, dmin, dmax);
    g.metrics.push(sample.name.clone(), stats);
    g.highest
        .accumulate_highest(&disp.data, &gt.data, dmin, dmax, HIGHEST_FRACTION);
    g.raised.accumulate_raised(
        &disp.data, &gt.data, gt.width, gt.height, dmin, dmax, RAISED_PX,
    );
    if ctx.job.report.is_some() {
        g.per_image_score.push(ScoreQuality {
            name: sample.name.clone(),
            auroc: auroc(&sigma.data, &disp.data, &gt.data, dmin, dmax),
            sparsification: sparsification(&sigma.data, &disp.data, &gt.data, dmin, dmax),
        });
        if ctx.job.lr_baseline {
            // the mirrored, swapped pair gives the right view's disparity in the left's sign
            let mirrored = run(&sample.right.flip_x(), &sample.left.flip_x())?;
            let lr = lr_distance(&disp.data, &mirrored.disp.flip_x().data, disp.width);
            g.per_image_lr.push(ScoreQuality {
                name: sample.name.clone(),
                auroc: auroc(&lr, &disp.data, &gt.data, dmin, dmax),
                sparsification: sparsification(&lr, &disp.data, &gt.data, dmin, dmax),
            });
            g.pooled_lr.extend_from_slice(&lr);
        }
        g.pooled.0.extend_from_slice(&sigma.data);
        g.pooled.1.extend_from_slice(&disp.data);
        g.pooled.2.extend_from_slice(&gt.data);
    }
    if let Some(out) = &ctx.job.out_dir {
        sanitize(&mut disp.data);
        write_disparity_tiff(
            &out.join(format!("{}.tif", sample.name)),
            &disp,
            sample.geo.as_ref(),
        )?;
        let (vmin, vmax) = ctx.preview_range;
        preview::write(&out.join(format!("{}.png", sample.name)), &disp, vmin, vmax)?;
    }
    Ok(())
}

/// The JSON report of the per-image and pooled metrics with the score's quality.
fn write_report(ctx: &Ctx, has_cbem: bool, path: &Path, g: &Gathered) -> Result<()> {
    let (dmin, dmax) = ctx.range;
    let (score, pred, gt) = &g.pooled;
    let pooled_score = ScoreQuality {
        name: "pooled".into(),
        auroc: auroc(score, pred, gt, dmin, dmax),
        sparsification: sparsification(score, pred, gt, dmin, dmax),
    };
    let what = if has_cbem {
        "CBEM error probability; AUROC against |d - gt| > 1 px"
    } else {
        "model sigma (predicted uncertainty); AUROC against |d - gt| > 1 px"
    };
    let lr_check = (!g.pooled_lr.is_empty()).then(|| {
        serde_json::json!({
            "what": "left-right distance |d_l(x) - d_r(x - d_l(x))|, the same pixels",
            "pooled": ScoreQuality {
                name: "pooled".into(),
                auroc: auroc(&g.pooled_lr, pred, gt, dmin, dmax),
                sparsification: sparsification(&g.pooled_lr, pred, gt, dmin, dmax),
            },
            "per_image": g.per_image_lr,
        })
    });
    let doc = serde_json::json!({
        "model": ctx.job.model,
        "data": ctx.job.data,
        "format": ctx.job.format_name,
        "range": [dmin, dmax],
        "metrics": &g.metrics,
        "score": {
            "what": what,
            "pooled": pooled_score,
            "per_image": g.per_image_score,
        },
        "lr_check": lr_check,
    });
    let text = serde_json::to_string_pretty(&doc)?;
    cbem_core::fsutil::write_atomic(path, text.as_bytes())?;
    Ok(())
}
