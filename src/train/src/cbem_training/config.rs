//! A CBEM run's schedule and configuration.

pub use cbem_nn::cbem::CbemConfig;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Schedule of CBEM training.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CbemTrainConfig {
    /// Optimizer steps.
    pub steps: usize,
    /// Steps between checkpoints.
    pub steps_per_epoch: usize,
    /// Random crop side (any size: CBEM pads internally; pairs smaller than it shrink the crop of
    /// every batch to the smallest pair).
    pub crop: usize,
    /// Crops per step.
    pub batch: usize,
    /// Adam learning rate (constant; the paper's 1e-3).
    pub lr: f64,
    /// Seed of the initial weights and of the crops.
    pub seed: u64,
    /// The positive-class weight of the BCE is negatives / positives of each batch, clamped to
    /// [1 / max_pos_weight, max_pos_weight]: wrong pixels are a minority whose share varies
    /// a lot between crops, and an unclamped ratio from a crop with a handful of them would
    /// give those few pixels the weight of the whole batch.
    pub max_pos_weight: f32,
}

impl CbemTrainConfig {
    /// The schedule of a preset (the same for tiny and small).
    pub fn preset(_name: &str) -> Self {
        CbemTrainConfig {
            steps: 300,
            steps_per_epoch: 100,
            crop: 128,
            batch: 4,
            lr: 1e-3,
            seed: 0,
            max_pos_weight: 20.0,
        }
    }
}

/// Everything a CBEM run needs to be reproduced; saved as `config.json` in its folder.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CbemRunConfig {
    /// CBEM's architecture.
    pub cbem: CbemConfig,
    /// Its schedule.
    pub train: CbemTrainConfig,
    /// The frozen core's run folder (as given, relative to the working directory).
    pub core: PathBuf,
    /// The labelled training pairs.
    pub labelled: PathBuf,
    /// Their layout.
    pub format: String,
}
