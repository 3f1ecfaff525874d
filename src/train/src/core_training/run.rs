//! A core run's configuration and loading a trained core from its run folder.

use crate::config::TrainConfig;
use crate::error::Result;
use crate::run::{files, load_weights, RunFolder};
use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use cbem_nn::config::ModelConfig;
use cbem_nn::model::CoreModel;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Everything a run needs to be reproduced; saved as `config.json` in the run folder.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunConfig {
    /// Model architecture.
    pub model: ModelConfig,
    /// Training schedule.
    pub train: TrainConfig,
    /// Training data folder.
    pub data: PathBuf,
    /// Its layout.
    pub format: String,
}

impl RunConfig {
    /// Reads `config.json` of a run folder.
    pub fn load(run: &Path) -> Result<Self> {
        RunFolder::new(run).config()
    }
}

/// Builds the model and its variables from a configuration.
pub fn build_model(cfg: &ModelConfig) -> Result<(VarMap, CoreModel)> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let model = CoreModel::new(vb, cfg)?;
    Ok((vm, model))
}

/// Loads a trained model from a run folder (final weights, else the newest checkpoint).
pub fn load_run(run: &Path) -> Result<(RunConfig, VarMap, CoreModel)> {
    let folder = RunFolder::new(run);
    let rc: RunConfig = folder.config()?;
    let (mut vm, model) = build_model(&rc.model)?;
    load_weights(&mut vm, &folder.final_or_latest(files::WEIGHTS)?)?;
    Ok((rc, vm, model))
}

/// Steps recorded by the newest complete checkpoint of a run folder (None without one).
pub fn steps_done(run: &Path) -> Option<usize> {
    RunFolder::new(run).latest().ok().map(|l| l.step)
}
