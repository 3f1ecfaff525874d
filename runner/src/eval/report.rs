//! What `eval` measured, as the text or JSON report.

use crate::post::{fusion, WeightedMedian};
use cbem_core::metrics::EvalReport;
use serde::Serialize;
use std::path::PathBuf;

/// Mean over the finite values (images without valid pixels give NaN and are left out).
pub fn mean_finite(values: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = values
        .filter(|v| v.is_finite())
        .fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    if n == 0 {
        f64::NAN
    } else {
        sum / n as f64
    }
}

/// Megapixels per second, 0 for no time.
pub fn mpx_per_s(pixels: usize, ms: f64) -> f64 {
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
    /// Pooled over each image's highest 5 % of valid ground-truth disparities.
    pub highest: cbem_core::metrics::DispStats,
    /// Pooled over the pixels more than [`cbem_core::metrics::raised::RAISED_PX`] above their
    /// local ground: small tall objects, in either parallax direction.
    pub raised: cbem_core::metrics::DispStats,
    /// Session creation time in milliseconds.
    pub load_ms: f64,
    /// The post-filter applied to every disparity (None: none).
    pub post_filter: Option<WeightedMedian>,
    /// Input scales the core ran at (the base first; see [`crate::post::ScaleChoice`]).
    pub scales: Vec<crate::post::Scale>,
    /// Pairs on which a scale beyond the base was used (the others' disparities did not fit
    /// its range).
    pub fused_pairs: usize,
    /// Mean inference time per pair in milliseconds (graph run and post-filter).
    pub ms_per_pair: f64,
    /// Inference throughput in megapixels per second over all pairs.
    pub mpx_per_s: f64,
}

impl EvalSummary {
    /// The human-readable report.
    pub fn text(&self) -> String {
        format!(
            "{} pair(s) from {} ({}), range [{}, {}), model {}, {}, {}\n{}mean/image bad1 {:.2} %\nhighest 5 % of each image: EPE {:.3}, D1 {:.2} %, bad1 {:.2} %\n{}\ntime: load {:.1} ms, {:.1} ms per pair, {:.2} Mpx/s, {} thread(s)\n",
            self.pairs,
            self.data.display(),
            self.format,
            self.range.0,
            self.range.1,
            self.model.display(),
            WeightedMedian::describe(self.post_filter),
            fusion::describe(&self.scales, self.fused_pairs, self.pairs, "pairs"),
            self.metrics.table(),
            100.0 * self.mean_per_image_bad1,
            self.highest.epe(),
            100.0 * self.highest.d1(),
            100.0 * self.highest.bad1(),
            self.raised_line(),
            self.load_ms,
            self.ms_per_pair,
            self.mpx_per_s,
            self.threads
        )
    }

    /// The small-tall-objects line of [`EvalSummary::text`].
    fn raised_line(&self) -> String {
        let r = &self.raised;
        let what = format!(
            "more than {} px above the local ground",
            cbem_core::metrics::raised::RAISED_PX
        );
        if r.count == 0 {
            return format!("{what}: no pixels");
        }
        let share = r.count as f64 / self.metrics.pooled.count.max(1) as f64;
        format!(
            "{what} ({:.2} % of the pixels): EPE {:.3}, D1 {:.2} %, bad1 {:.2} %",
            100.0 * share,
            r.epe(),
            100.0 * r.d1(),
            100.0 * r.bad1()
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
