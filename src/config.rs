//! Typed configurations with named presets. The resolved configuration is saved with every
//! checkpoint and export, so a run can always be reproduced or resumed from its folder alone.

use crate::error::{Error, Result};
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
}

impl ModelConfig {
    /// Downsampling factor of stage 1 (the coarse cost volume).
    pub const STAGE1_SCALE: usize = 8;
    /// H and W are padded internally to a multiple of this.
    pub const SIZE_MULTIPLE: usize = 32;
    /// Negative slope of the LeakyReLU activations.
    pub const LEAKY: f32 = 0.1;

    /// A named preset: `tiny` (tests, CI, the quick-start), `small` (the CPU default) or `paper`.
    pub fn preset(name: &str) -> Result<Self> {
        let c = match name {
            "tiny" => ModelConfig {
                preset: name.into(),
                feat_channels: [8, 16, 24, 32],
                groups: 8,
                concat_channels: 4,
                agg_channels: 12,
                agg_blocks: 1,
                dmax: 32.0,
            },
            "small" => ModelConfig {
                preset: name.into(),
                feat_channels: [16, 32, 48, 64],
                groups: 16,
                concat_channels: 8,
                agg_channels: 16,
                agg_blocks: 2,
                dmax: 64.0,
            },
            "paper" => ModelConfig {
                preset: name.into(),
                feat_channels: [64, 128, 192, 256],
                // CFNet's 40 groups split 320 channels; 32 groups of 6 fit our 192.
                groups: 32,
                concat_channels: 12,
                agg_channels: 32,
                agg_blocks: 2,
                dmax: 128.0,
            },
            other => {
                return Err(Error::Invalid(format!(
                    "unknown preset {other:?} (expected tiny, small or paper)"
                )))
            }
        };
        Ok(c)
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
        Ok(())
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
}

impl Default for LossConfig {
    fn default() -> Self {
        LossConfig {
            alpha: 0.85,
            w_ap: 1.0,
            w_sm: 0.1,
            edge_alpha: 10.0,
        }
    }
}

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
}

impl TrainConfig {
    /// The training schedule that goes with a model preset.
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
        };
        Ok(match name {
            "tiny" => base,
            "small" => TrainConfig {
                crop: 256,
                batch: 2,
                steps: 20_000,
                steps_per_epoch: 500,
                lr: 1e-3,
                ..base
            },
            "paper" => TrainConfig {
                crop: 512,
                batch: 8,
                steps: 100_000,
                steps_per_epoch: 2000,
                lr: 1e-4,
                ..base
            },
            other => {
                return Err(Error::Invalid(format!(
                    "unknown preset {other:?} (expected tiny, small or paper)"
                )))
            }
        })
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
        for p in ["tiny", "small", "paper"] {
            ModelConfig::preset(p).unwrap().validate().unwrap();
            TrainConfig::preset(p).unwrap();
        }
        assert!(ModelConfig::preset("huge").is_err());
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
