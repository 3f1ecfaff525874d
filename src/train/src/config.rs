//! The training schedule of the core model, with named presets that go with the model presets.

use crate::error::Result;
use cbem_nn::loss::{LossConfig, CASCADE_CENSUS_WEIGHT, CASCADE_SMOOTH_WEIGHT};
use serde::{Deserialize, Serialize};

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
    /// Largest vertical offset (px) drawn for each right view, uniform in [-vshift, vshift]:
    /// robustness to the residual vertical parallax of real pairs (docs/DESIGN.md §4.1).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub vshift: f32,
    /// Weight of a supervised term (smooth L1 of every stage against the ground truth) added to
    /// the unsupervised loss on the crops whose pair carries ground truth; 0 is off. Mixing real
    /// unlabelled pairs with labelled synthetic ones this way keeps what supervision teaches
    /// (small tall objects) while the real pairs teach their textures (docs/DESIGN.md §6.1). The
    /// core's training only: the CBEM-masked fine-tuning keeps its own loss.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub w_gt: f32,
}

fn is_zero(v: &f32) -> bool {
    *v == 0.0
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
            vshift: 0.0,
            w_gt: 0.0,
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
                return Err(cbem_nn::Error::UnknownPreset {
                    family: "training",
                    name: other.into(),
                    known: cbem_nn::config::PRESETS,
                }
                .into())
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
    fn presets_exist_and_unknown_is_an_error() {
        for p in ["tiny", "small", "paper", "tiny3", "small1", "paper1"] {
            TrainConfig::preset(p).unwrap();
        }
        assert!(TrainConfig::preset("huge").is_err());
    }

    #[test]
    fn lr_schedule_warms_up_and_decays() {
        let t = TrainConfig::preset("tiny").unwrap();
        assert!(t.lr_at(0) < t.lr_at(t.warmup));
        assert!((t.lr_at(t.warmup) - t.lr).abs() < 1e-12);
        assert!((t.lr_at(t.steps) - t.lr / 10.0).abs() < 1e-9);
    }
}
