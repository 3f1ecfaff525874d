//! Weights and schedule of the unsupervised loss terms, saved with every run's configuration.

use serde::{Deserialize, Serialize};

/// Weights of the unsupervised loss terms.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct LossConfig {
    /// SSIM share of the appearance term (monodepth2's 0.85).
    pub alpha: f32,
    /// Weight of the appearance term.
    pub w_ap: f32,
    /// Weight of the edge-aware smoothness term (on disparity divided by dmax).
    pub w_sm: f32,
    /// Edge sensitivity: the smoothness weight is exp(-edge_alpha |grad I|).
    pub edge_alpha: f32,
    /// Weight of the 7x7 soft census term (0: off, the single-stage presets' loss).
    #[serde(default)]
    pub w_census: f32,
    /// Mask the photometric terms by forward-backward consistency (costs a second forward pass
    /// on the flipped, swapped pair).
    #[serde(default)]
    pub occlusion: bool,
    /// Training step from which the occlusion mask applies. Before it the model is so
    /// inconsistent that the mask keeps ~3 % of the pixels (measured on the untrained small
    /// cascade at tau 1), which starves the loss; UnFlow-style, the mask starts after a warm-up.
    #[serde(default)]
    pub occlusion_from: usize,
    /// Squared-disparity consistency thresholds per stage, coarse to fine (full-resolution px^2).
    #[serde(default = "default_tau")]
    pub occ_tau: Vec<f32>,
    /// Weight of each stage's loss, coarse to fine (CFNet-style); a single-stage model uses 1.
    #[serde(default = "default_stage_weights")]
    pub stage_weights: Vec<f32>,
    /// Factors of the image pyramid the appearance term is averaged over (1 = full resolution);
    /// coarse levels keep the loss informative while the disparity is several pixels off.
    #[serde(default = "default_levels")]
    pub levels: Vec<usize>,
    /// Training step from which the appearance term uses full resolution only. Against the
    /// ground truth of held-out synthetic pairs, the 1/8 level scores the truth worse than a
    /// blurred estimate (0.068 vs 0.042 on non-occluded pixels, while full resolution scores it
    /// better, 0.065 vs 0.071), so the pyramid only serves the first steps. Absent: always.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub full_res_from: Option<usize>,
}

impl LossConfig {
    /// Extends the per-stage weights and consistency thresholds to `n` outputs, repeating the
    /// finest stage's value (an added full-resolution output is treated like the finest stage).
    pub fn cover_outputs(&mut self, n: usize) {
        for v in [&mut self.stage_weights, &mut self.occ_tau] {
            if let Some(&last) = v.last() {
                v.resize(v.len().max(n), last);
            }
        }
    }

    /// The loss that applies at a training step: without the occlusion mask before
    /// `occlusion_from`.
    pub fn at_step(&self, step: usize) -> LossConfig {
        let levels = match self.full_res_from {
            Some(s) if step >= s => vec![1],
            _ => self.levels.clone(),
        };
        LossConfig {
            occlusion: self.occlusion && step >= self.occlusion_from,
            levels,
            ..self.clone()
        }
    }
}

fn default_tau() -> Vec<f32> {
    vec![5.0, 2.0, 1.0]
}

fn default_levels() -> Vec<usize> {
    vec![1, 2, 4, 8]
}

fn default_stage_weights() -> Vec<f32> {
    vec![0.5, 1.0, 2.0]
}

impl Default for LossConfig {
    fn default() -> Self {
        LossConfig {
            alpha: 0.85,
            w_ap: 1.0,
            w_sm: 0.1,
            edge_alpha: 10.0,
            w_census: 0.0,
            occlusion: false,
            occlusion_from: 0,
            occ_tau: default_tau(),
            stage_weights: default_stage_weights(),
            levels: default_levels(),
            full_res_from: None,
        }
    }
}

/// Census weight of the cascade presets: on untrained tiny3 the per-pixel census penalty (a
/// Charbonnier of a soft Hamming sum over 49 taps) measured ~18 against ~0.2 for the appearance
/// term, so 0.01 puts the two on a par (not tuned further).
pub const CASCADE_CENSUS_WEIGHT: f32 = 0.01;

/// Smoothness weight of the cascade presets. At 0.1 the term (on disparity / dmax) was ~1e-3 of
/// the loss; fine-tuning the small cascade 200 steps at 1.0 lowered the validation EPE from 1.233
/// to 1.193, and the ground truth of held-out pairs is smoother than the estimate (0.0031 vs
/// 0.0087), so the stronger prior pulls the right way.
pub const CASCADE_SMOOTH_WEIGHT: f32 = 1.0;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn old_loss_configs_load_as_the_default() {
        let old_loss = r#"{"alpha":0.85,"w_ap":1.0,"w_sm":0.1,"edge_alpha":10.0}"#;
        let l: LossConfig = serde_json::from_str(old_loss).unwrap();
        assert_eq!(l, LossConfig::default());
    }

    #[test]
    fn pyramid_levels_give_way_to_full_resolution_at_full_res_from() {
        let mut l = LossConfig::default();
        assert_eq!(l.at_step(1_000_000).levels, vec![1, 2, 4, 8]);
        l.full_res_from = Some(600);
        assert_eq!(l.at_step(599).levels, vec![1, 2, 4, 8]);
        assert_eq!(l.at_step(600).levels, vec![1]);
        // absent from a configuration written before the switch existed
        let json = serde_json::to_string(&LossConfig::default()).unwrap();
        assert!(!json.contains("full_res_from"), "{json}");
    }

    #[test]
    fn cover_outputs_repeats_the_finest_stage() {
        let mut l = LossConfig::default();
        l.cover_outputs(4);
        assert_eq!(l.stage_weights, vec![0.5, 1.0, 2.0, 2.0]);
        assert_eq!(l.occ_tau, vec![5.0, 2.0, 1.0, 1.0]);
        l.cover_outputs(2);
        assert_eq!(l.stage_weights.len(), 4);
    }
}
