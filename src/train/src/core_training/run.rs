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

/// The architecture and weights to start a run from: a run folder (its final weights, else its
/// newest checkpoint), or an exported model folder (`model.json` + `core.safetensors`, e.g.
/// `models/default`), so that a shipped model can seed training on a new domain.
pub fn load_init(init: &Path) -> Result<(ModelConfig, VarMap)> {
    let (cfg, vm, _) = load_core(init)?;
    Ok((cfg, vm))
}

/// The core of a run folder or of an exported model folder (as [`load_init`] reads them), built:
/// a shipped model can be the frozen core of a CBEM run too.
pub fn load_core(path: &Path) -> Result<(ModelConfig, VarMap, CoreModel)> {
    use cbem_core::contract::files as model_files;
    if !path.join(files::CONFIG).is_file() && path.join(model_files::MANIFEST).is_file() {
        let m = cbem_core::manifest::Manifest::load(path)?;
        let model: ModelConfig =
            serde_json::from_value(m.config["model"].clone()).map_err(|source| {
                cbem_core::Error::Json {
                    path: path.join(model_files::MANIFEST),
                    source,
                }
            })?;
        let weights = m
            .weights
            .as_ref()
            .map_or(model_files::CORE_WEIGHTS, |w| &w.file);
        let (mut vm, core) = build_model(&model)?;
        load_weights(&mut vm, &path.join(weights))?;
        return Ok((model, vm, core));
    }
    let (rc, vm, core) = load_run(path)?;
    Ok((rc.model, vm, core))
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
