//! Typed configurations with named presets. The resolved configuration is saved with every
//! checkpoint and export, so a run can always be reproduced or resumed from its folder alone.

use cbem_core::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// Architecture of the core model.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ModelConfig {
    /// Preset this configuration came from.
    pub preset: String,
    /// Encoder widths at 1/2, 1/4, 1/8 and 1/16 resolution.
    pub feat_channels: [usize; 4],
    /// Groups of the group-wise correlation volume.
    pub groups: usize,
    /// Channels of the concatenation features of each view.
    pub concat_channels: usize,
    /// Width of the 3-D aggregation network.
    pub agg_channels: usize,
    /// Number of 3x3x3 residual blocks in the aggregation.
    pub agg_blocks: usize,
    /// Largest |disparity| searched, in full-resolution pixels: the range is [-dmax, dmax).
    pub dmax: f32,
    /// Stages of the cascade: 1 (stage 1 at 1/8 only, the original model) or 3 (plus the
    /// refinement stages at 1/4 and 1/2). Absent in older config files, which means 1; not
    /// written when 1, so single-stage configurations serialise exactly as before.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub stages: usize,
    /// The refinement stages, coarse to fine (1/4, then 1/2): `stages - 1` entries.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub refine: Vec<RefineConfig>,
    /// Width of the full-resolution refinement after the last stage (a 2-D hourglass over the
    /// upsampled disparity and the left image that adds a residual), or absent for none. Absent in
    /// older configuration files and not written when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub full_refine: Option<usize>,
}

fn one() -> usize {
    1
}

fn is_one(v: &usize) -> bool {
    *v == 1
}

/// One refinement stage of the cascade (SPEC §3): a per-pixel range around the previous stage's
/// estimate, sampled by float hypotheses and scored by a small 3-D network with hourglasses.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RefineConfig {
    /// Hypotheses per pixel, both ends included (N interior samples + 2).
    pub hypotheses: usize,
    /// Width of the stage's group-correlation feature head.
    pub gwc_channels: usize,
    /// Groups of the group-wise correlation.
    pub groups: usize,
    /// Channels of the concatenation features of each view.
    pub concat_channels: usize,
    /// Width of the 3-D aggregation network.
    pub agg_channels: usize,
    /// Number of 3-D hourglasses in the aggregation.
    pub hourglasses: usize,
}

impl RefineConfig {
    fn new(
        hypotheses: usize,
        gwc_channels: usize,
        groups: usize,
        concat_channels: usize,
        agg_channels: usize,
        hourglasses: usize,
    ) -> Self {
        RefineConfig {
            hypotheses,
            gwc_channels,
            groups,
            concat_channels,
            agg_channels,
            hourglasses,
        }
    }
}

impl ModelConfig {
    /// Downsampling factor of stage 1 (the coarse cost volume).
    pub const STAGE1_SCALE: usize = 8;
    /// H and W are padded internally to a multiple of this.
    pub const SIZE_MULTIPLE: usize = cbem_core::contract::CORE_SIZE_MULTIPLE;
    /// Negative slope of the LeakyReLU activations.
    pub const LEAKY: f32 = 0.1;

    /// A named preset: `tiny` (stage 1 only: the quick start and CI), `tiny3` (its cascade, for
    /// tests), `small` (the CPU default) and `paper` (SPEC §3 widths), both three-stage cascades
    /// with refinement stages at 1/4 and 1/2; `small1` / `paper1` are their stage 1 alone.
    pub fn preset(name: &str) -> Result<Self> {
        // `small` and `paper` are the paper's core model: the cascade over the stage-1 preset of
        // the same widths (`small1`, `paper1`). `tiny` stays single-stage so the quick start and
        // CI train in seconds; `tiny3` is its cascade, used by the tests.
        if name == "small" || name == "paper" {
            let mut c = Self::preset(&format!("{name}1"))?;
            c.preset = name.into();
            return Ok(c.with_cascade(name));
        }
        if name == "tiny3" {
            let mut c = Self::preset("tiny")?;
            c.preset = name.into();
            return Ok(c.with_cascade("tiny"));
        }
        let c = match name {
            "tiny" => ModelConfig {
                preset: name.into(),
                feat_channels: [8, 16, 24, 32],
                groups: 8,
                concat_channels: 4,
                agg_channels: 12,
                agg_blocks: 1,
                dmax: 32.0,
                stages: 1,
                refine: vec![],
                full_refine: None,
            },
            "small1" => ModelConfig {
                preset: name.into(),
                feat_channels: [16, 32, 48, 64],
                groups: 16,
                concat_channels: 8,
                agg_channels: 16,
                agg_blocks: 2,
                dmax: 64.0,
                stages: 1,
                refine: vec![],
                full_refine: None,
            },
            "paper1" => ModelConfig {
                preset: name.into(),
                feat_channels: [64, 128, 192, 256],
                // CFNet's 40 groups split 320 channels; 32 groups of 6 fit our 192.
                groups: 32,
                concat_channels: 12,
                agg_channels: 32,
                agg_blocks: 2,
                dmax: 128.0,
                stages: 1,
                refine: vec![],
                full_refine: None,
            },
            other => {
                return Err(Error::Invalid(format!(
                "unknown preset {other:?} (expected tiny, tiny3, small, paper, small1 or paper1)"
            )))
            }
        };
        Ok(c)
    }

    /// This stage-1 configuration with the refinement stages at 1/4 and 1/2 of the named width
    /// family (`tiny`, `small` or `paper`).
    fn with_cascade(mut self, family: &str) -> Self {
        self.stages = 3;
        self.refine = match family {
            // (hypotheses, gwc channels, groups, concat, aggregation width, hourglasses)
            "tiny" => vec![
                RefineConfig::new(8, 16, 8, 4, 8, 1),
                RefineConfig::new(8, 8, 4, 2, 8, 1),
            ],
            "small" => vec![
                RefineConfig::new(12, 32, 16, 8, 16, 1),
                RefineConfig::new(8, 16, 8, 4, 8, 1),
            ],
            // SPEC §3: 16 then 12 hypotheses, 40 / 20 groups, 12 / 6 concat, width 32 / 16.
            _ => vec![
                RefineConfig::new(16, 160, 40, 12, 32, 2),
                RefineConfig::new(12, 80, 20, 6, 16, 2),
            ],
        };
        self
    }

    /// Number of stage-1 hypotheses: one per coarse pixel of the signed range.
    pub fn stage1_hypotheses(&self) -> usize {
        (2.0 * self.dmax / Self::STAGE1_SCALE as f32).round() as usize
    }

    /// Stage-1 hypotheses in coarse pixels: -D/2 .. D/2-1, an integer shift each.
    pub fn stage1_shifts(&self) -> Vec<i64> {
        let d = self.stage1_hypotheses() as i64;
        (0..d).map(|k| k - d / 2).collect()
    }

    /// Checks the configuration for values the model cannot build with.
    pub fn validate(&self) -> Result<()> {
        let c8 = self.feat_channels[2];
        if self.groups == 0 || !c8.is_multiple_of(self.groups) {
            return Err(Error::Invalid(format!(
                "groups ({}) must divide the 1/8 feature width ({c8})",
                self.groups
            )));
        }
        if self.stage1_hypotheses() < 2 || self.dmax % Self::STAGE1_SCALE as f32 != 0.0 {
            return Err(Error::Invalid(format!(
                "dmax ({}) must be a positive multiple of {}",
                self.dmax,
                Self::STAGE1_SCALE
            )));
        }
        if self.stages != 1 && self.stages != 3 {
            return Err(Error::Invalid(format!(
                "stages ({}) must be 1 or 3",
                self.stages
            )));
        }
        if self.refine.len() != self.stages - 1 {
            return Err(Error::Invalid(format!(
                "{} stages need {} refinement entries, got {}",
                self.stages,
                self.stages - 1,
                self.refine.len()
            )));
        }
        for (i, r) in self.refine.iter().enumerate() {
            if r.groups == 0 || !r.gwc_channels.is_multiple_of(r.groups) || r.hypotheses < 2 {
                return Err(Error::Invalid(format!(
                    "refinement stage {}: groups ({}) must divide gwc_channels ({}) and there \
                     must be at least 2 hypotheses ({})",
                    i + 2,
                    r.groups,
                    r.gwc_channels,
                    r.hypotheses
                )));
            }
        }
        if self.full_refine == Some(0) {
            return Err(Error::Invalid(
                "full_refine must be a positive width (or absent)".into(),
            ));
        }
        Ok(())
    }

    /// Downsampling factor of every stage, coarse to fine (8, then 4 and 2 for the cascade).
    pub fn stage_scales(&self) -> Vec<usize> {
        (0..self.stages).map(|i| Self::STAGE1_SCALE >> i).collect()
    }
}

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

/// How training runs.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TrainConfig {
    /// Crop width and height (multiples of 32).
    pub crop: usize,
    /// Pairs per step.
    pub batch: usize,
    /// Total optimisation steps.
    pub steps: usize,
    /// Steps per epoch (validation and checkpoint every epoch).
    pub steps_per_epoch: usize,
    /// Peak learning rate of Adam.
    pub lr: f64,
    /// Learning-rate warm-up steps (linear), then cosine decay to lr/10.
    pub warmup: usize,
    /// Seed of crops, augmentation and initialisation.
    pub seed: u64,
    /// Fraction of pairs held out for validation (at least one pair when there are two or more).
    pub val_fraction: f32,
    /// Loss weights.
    pub loss: LossConfig,
    /// Supervised pretraining instead of the unsupervised loss: smooth L1 of every stage against
    /// the ground truth (the paper pretrains on SceneFlow; `--format sceneflow`).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub supervised: bool,
    /// Start from the weights of this run (e.g. a supervised pretraining) instead of a seeded
    /// initialisation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_from: Option<std::path::PathBuf>,
}

impl TrainConfig {
    /// The training schedule that goes with a model preset. The cascades (`tiny3`, `small`,
    /// `paper`) add the census term and the occlusion mask to the appearance and smoothness terms.
    pub fn preset(name: &str) -> Result<Self> {
        let base = TrainConfig {
            crop: 128,
            batch: 4,
            steps: 600,
            steps_per_epoch: 100,
            lr: 2e-3,
            warmup: 30,
            seed: 0,
            val_fraction: 0.1,
            loss: LossConfig::default(),
            supervised: false,
            init_from: None,
        };
        // Crop 128 x batch 4 measured 1.94 s per step of the small cascade on 2 cores (`cbem
        // bench --presets small`), so its 2400 steps take ~80 min: a useful model in one sitting.
        let small = TrainConfig {
            steps: 2400,
            steps_per_epoch: 200,
            lr: 1e-3,
            warmup: 50,
            ..base.clone()
        };
        let paper = TrainConfig {
            crop: 512,
            batch: 8,
            steps: 100_000,
            steps_per_epoch: 2000,
            lr: 1e-4,
            ..base.clone()
        };
        let mut t = match name {
            "tiny" | "tiny3" => base,
            "small" | "small1" => small,
            "paper" | "paper1" => paper,
            other => {
                return Err(Error::Invalid(format!(
                "unknown preset {other:?} (expected tiny, tiny3, small, paper, small1 or paper1)"
            )))
            }
        };
        // The cascades train with the paper's full loss: census and the occlusion mask, both
        // with a warm-up; the appearance pyramid serves the same warm-up only (see
        // `LossConfig::full_res_from`).
        if matches!(name, "tiny3" | "small" | "paper") {
            t.loss.w_census = CASCADE_CENSUS_WEIGHT;
            t.loss.w_sm = CASCADE_SMOOTH_WEIGHT;
            t.loss.occlusion = true;
            t.loss.occlusion_from = t.steps / 4;
            t.loss.full_res_from = Some(t.steps / 4);
        }
        Ok(t)
    }

    /// Learning rate at a step: linear warm-up, then cosine decay to a tenth of the peak.
    pub fn lr_at(&self, step: usize) -> f64 {
        if step < self.warmup {
            return self.lr * (step + 1) as f64 / self.warmup as f64;
        }
        let t =
            (step - self.warmup) as f64 / (self.steps.saturating_sub(self.warmup).max(1)) as f64;
        let t = t.min(1.0);
        self.lr * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * t).cos()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_unknown_is_an_error() {
        for p in ["tiny", "small", "paper", "tiny3", "small1", "paper1"] {
            ModelConfig::preset(p).unwrap().validate().unwrap();
            TrainConfig::preset(p).unwrap();
        }
        assert!(ModelConfig::preset("huge").is_err());
    }

    #[test]
    fn old_configs_load_as_one_stage_and_serialise_unchanged() {
        let c = ModelConfig::preset("tiny").unwrap();
        let json = serde_json::to_string(&c).unwrap();
        assert!(
            !json.contains("stages") && !json.contains("refine"),
            "{json}"
        );
        let back: ModelConfig = serde_json::from_str(&json).unwrap();
        assert_eq!(back.stages, 1);
        assert_eq!(back, c);
        let c3 = ModelConfig::preset("tiny3").unwrap();
        let back3: ModelConfig =
            serde_json::from_str(&serde_json::to_string(&c3).unwrap()).unwrap();
        assert_eq!(back3, c3);
        assert_eq!(c3.stage_scales(), vec![8, 4, 2]);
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

    #[test]
    fn shifts_cover_the_signed_range() {
        let c = ModelConfig::preset("tiny").unwrap();
        let s = c.stage1_shifts();
        assert_eq!(s.len(), 8);
        assert_eq!(s[0], -4);
        assert_eq!(*s.last().unwrap(), 3);
    }

    #[test]
    fn lr_schedule_warms_up_and_decays() {
        let t = TrainConfig::preset("tiny").unwrap();
        assert!(t.lr_at(0) < t.lr_at(t.warmup));
        assert!((t.lr_at(t.warmup) - t.lr).abs() < 1e-12);
        assert!((t.lr_at(t.steps) - t.lr / 10.0).abs() < 1e-9);
    }
}
