//! The contract between training, the exported graphs and every runtime that executes them
//! (docs/DESIGN.md, "Binding conventions"). Each value is defined here once; the candle model, the
//! ONNX emission, the runner and the tests all read it from here.

/// Disparity written where there is no usable value, and the US3D ground-truth invalid marker.
/// Non-finite values are invalid too.
pub const INVALID_DISP: f32 = -999.0;

/// [`INVALID_DISP`] as the text of a TIFF `GDAL_NODATA` tag.
pub const NODATA_TEXT: &str = "-999";

/// The core graph's image inputs, in order: f32 [1, 1, H, W] intensity planes.
pub const CORE_INPUTS: [&str; 2] = ["left", "right"];

/// The core graph's outputs, in order: disparity and its uncertainty sigma, f32 [1, 1, H, W], px.
pub const CORE_OUTPUTS: [&str; 2] = ["disparity", "sigma"];

/// The seeded last-stage graph's extra inputs, in order: a disparity and its sigma, f32
/// [1, 1, H, W] at the views' size, in their pixels (docs/DESIGN.md §8).
pub const SEED_INPUTS: [&str; 2] = ["seed_disparity", "seed_sigma"];

/// The core graph's optional standardisation inputs, f32 [1, 3] = (mean, std, w) for the left and
/// the right view; defaults (0, 1, 0) keep each image's own statistics.
pub const STATS_INPUTS: [&str; 2] = ["left_stats", "right_stats"];

/// The CBEM graph's inputs, in order: both views, the core's disparity and sigma.
pub const CBEM_INPUTS: [&str; 4] = ["left", "right", "disparity", "sigma"];

/// The extra input of a CBEM graph that takes the left-right distance (docs/DESIGN.md §5): the
/// right view's disparity in the left view's sign (x_l = x_r + d), f32 [N, 1, H, W], px.
pub const CBEM_RIGHT_INPUT: &str = "right_disparity";

/// The CBEM graph's output: the probability that the disparity is off by more than 1 px.
pub const CBEM_OUTPUT: &str = "score";

/// The core graph pads its inputs to a multiple of this (stage 1 at 1/8 plus two hourglass
/// halvings) and crops the outputs back, so any H, W is accepted.
pub const CORE_SIZE_MULTIPLE: usize = 32;

/// CBEM's padding multiple (two 2-D hourglass halvings plus its stem).
pub const CBEM_SIZE_MULTIPLE: usize = 8;

/// Added to the standard deviation in the graph's standardisation (x - mean) / (std + eps).
pub const STD_EPS: f64 = 1e-3;

/// Number of leading bands averaged into the intensity plane.
pub const INTENSITY_BANDS: usize = 3;

/// The full scale an integer sample of `bit_depth` bits is divided by (8 -> 255, 16 -> 65535);
/// float samples are used as they are (1).
pub fn full_scale(bit_depth: u8) -> f32 {
    match bit_depth {
        8 => 255.0,
        16 => 65535.0,
        _ => 1.0,
    }
}

/// How a runtime must prepare each view, as written into every model folder's manifest.
pub const INPUT_DESCRIPTION: &str = "one intensity band in [0,1]: mean of the first three bands \
(or the single band) divided by the bit depth's full scale; per-image standardisation happens \
inside the graph (optional inputs `left_stats`/`right_stats` = [[mean, std, 1]] replace the image's own \
(mean, std) with whole-scene values, for tiling)";

/// Replaces non-finite values with [`INVALID_DISP`], so that tools that only know -999 never see
/// NaN; returns how many were replaced.
pub fn sanitize(values: &mut [f32]) -> usize {
    let mut n = 0;
    for v in values {
        if !v.is_finite() {
            *v = INVALID_DISP;
            n += 1;
        }
    }
    n
}

/// File names inside a model folder.
pub mod files {
    /// The core graph.
    pub const CORE_ONNX: &str = "core.onnx";
    /// The core's last refinement stage alone, seeded by a disparity (optional; the
    /// two-scale run's cheaper 2x pass).
    pub const CORE_LAST_ONNX: &str = "core_last.onnx";
    /// The core's weights, named by their VarBuilder paths as in the ONNX initializers.
    pub const CORE_WEIGHTS: &str = "core.safetensors";
    /// The CBEM graph (optional).
    pub const CBEM_ONNX: &str = "cbem.onnx";
    /// CBEM's weights.
    pub const CBEM_WEIGHTS: &str = "cbem.safetensors";
    /// The manifest: config, range, normalisation, provenance and checksums.
    pub const MANIFEST: &str = "model.json";
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nodata_text_is_the_invalid_marker() {
        assert_eq!(NODATA_TEXT.parse::<f32>().unwrap(), INVALID_DISP);
    }

    #[test]
    fn full_scales() {
        assert_eq!(full_scale(8), 255.0);
        assert_eq!(full_scale(16), 65535.0);
        assert_eq!(full_scale(32), 1.0);
    }
}
