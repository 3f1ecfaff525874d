//! What `infer` did, as the text or JSON report.

use crate::ort::{Conv3dKernel, GraphSpend, Spent, ViewStats};
use crate::post::{fusion, WeightedMedian};
use serde::Serialize;
use std::path::PathBuf;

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
    /// Which kernel ran the 3-D convolutions.
    pub conv3d: Conv3dKernel,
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
    pub post_filter: Option<WeightedMedian>,
    /// Input scales the core ran at (the base first).
    pub scales: Vec<crate::post::Scale>,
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
    /// Time and input pixels of each graph during the inference (the rest of `infer_ms` is
    /// reading, resampling, post-filtering and writing).
    pub graphs: Spent,
    /// Inference throughput in megapixels per second.
    pub mpx_per_s: f64,
    /// Inference time per megapixel in seconds.
    pub s_per_mpx: f64,
    /// Peak resident memory of the process (VmHWM) in MiB; None where /proc is unavailable.
    pub peak_rss_mib: Option<f64>,
    /// What looked wrong with the input but did not stop the run (the CLI prints each on
    /// stderr): the same file as both views, a constant view.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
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
            WeightedMedian::describe(self.post_filter),
            fusion::describe(&self.scales, self.fused_tiles, self.tiles, "tile runs")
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
        s += &self.breakdown();
        if let Some(m) = self.peak_rss_mib {
            s += &format!("peak memory {m:.0} MiB\n");
        }
        s
    }

    /// One line: each graph's share of the inference time and the pixels it computed per scene
    /// pixel, and what the rest took.
    fn breakdown(&self) -> String {
        let scene_mpx = (self.width * self.height) as f64 / 1e6;
        let infer = self.timings.infer_ms;
        let share = |ms: f64| if infer > 0.0 { 100.0 * ms / infer } else { 0.0 };
        let part = |name: &str, g: &GraphSpend| {
            format!(
                "{name} {:.1} s ({:.0} %, {} run(s), {:.2}x the scene's pixels)",
                g.ms / 1e3,
                share(g.ms),
                g.runs,
                g.mpx / scene_mpx.max(1e-12)
            )
        };
        let g = &self.graphs;
        let mut parts = vec![part("core", &g.core)];
        if g.core_last.runs > 0 {
            parts.push(part("last stage", &g.core_last));
        }
        if g.cbem.runs > 0 {
            parts.push(part("CBEM", &g.cbem));
        }
        let rest = (infer - g.graph_ms()).max(0.0);
        parts.push(format!(
            "the rest (reads, resampling, post-filter, writes) {:.1} s ({:.0} %)",
            rest / 1e3,
            share(rest)
        ));
        format!("where the time went: {}\n", parts.join("; "))
    }
}
