//! The fine-tuning's schedule and run configuration. A fine-tuning run folder is also a core run
//! folder: its `config.json` holds the core's [`RunConfig`] fields (so loading, export and the
//! other steps take it) plus the schedule and the two runs it came from.

use crate::core_training::RunConfig;
use crate::error::Result;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Schedule and loss of the fine-tuning.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct FinetuneConfig {
    /// Most epochs (the paper ran 6 and stopped after 5).
    pub max_epochs: usize,
    /// Optimizer steps per epoch (validation and checkpoint after each).
    pub steps_per_epoch: usize,
    /// Crop side (multiple of 32).
    pub crop: usize,
    /// Pairs per step.
    pub batch: usize,
    /// Adam learning rate, constant: a tenth of the core schedule's final rate, as the paper's
    /// 1e-5 was a tenth of its unsupervised 1e-4.
    pub lr: f64,
    /// Pixels whose CBEM score is below this take part in the self-supervised loss.
    pub threshold: f32,
    /// Weight of the core's own unsupervised loss kept alongside (0: the self-supervised term
    /// alone, as docs/DESIGN.md §5 writes it). It anchors the final stage, which the self-supervised term
    /// gives no gradient (its output is the constant target).
    pub w_unsup: f32,
    /// Seed of the crops and augmentation.
    pub seed: u64,
}

impl Default for FinetuneConfig {
    fn default() -> Self {
        FinetuneConfig {
            max_epochs: 6,
            steps_per_epoch: 50,
            crop: 128,
            batch: 4,
            lr: 1e-4,
            threshold: 0.5,
            w_unsup: 1.0,
            seed: 0,
        }
    }
}

/// Everything a fine-tuning run needs; saved as its `config.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FinetuneRunConfig {
    /// The core's configuration with `data` / `format` set to the fine-tuning pairs: what makes
    /// the folder loadable as a core run.
    #[serde(flatten)]
    pub base: RunConfig,
    /// The fine-tuning schedule.
    pub finetune: FinetuneConfig,
    /// The core run fine-tuned.
    pub core_run: PathBuf,
    /// The CBEM run whose score masks the loss.
    pub cbem_run: PathBuf,
}

impl FinetuneRunConfig {
    /// A fine-tuning run of `core_run` under `cbem_run` on the pairs in `data`.
    pub fn new(
        core_run: &Path,
        cbem_run: &Path,
        data: &Path,
        format: &str,
        ft: FinetuneConfig,
    ) -> Result<Self> {
        let mut base = RunConfig::load(core_run)?;
        base.data = data.to_path_buf();
        base.format = format.to_string();
        Ok(FinetuneRunConfig {
            base,
            finetune: ft,
            core_run: core_run.to_path_buf(),
            cbem_run: cbem_run.to_path_buf(),
        })
    }
}
