//! A run folder on disk (docs/DESIGN.md §6, "Run folders"): `config.json`, `log.jsonl`,
//! `checkpoints/` with `latest.json` pointing at the newest complete one, the final weights and
//! `curves.png`. Core, CBEM and fine-tuning runs all use this one layout.

use crate::error::{Error, Result};
use crate::optim::Adam;
use candle_core::Tensor;
use candle_nn::VarMap;
use cbem_core::fsutil;
use cbem_nn::init::named_vars;
use serde::{de::DeserializeOwned, Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// File names inside a run folder.
pub mod files {
    /// The resolved configuration of the run.
    pub const CONFIG: &str = "config.json";
    /// Pointer to the newest complete checkpoint, written last.
    pub const LATEST: &str = "latest.json";
    /// Final weights of a core (or fine-tuning) run.
    pub const WEIGHTS: &str = "model.safetensors";
    /// Training log, one JSON object per line.
    pub const LOG: &str = "log.jsonl";
    /// Plot of the curves.
    pub const CURVES: &str = "curves.png";
    /// The checkpoints' folder.
    pub const CHECKPOINTS: &str = "checkpoints";
    /// Commands that started and resumed the run (written by the CLI).
    pub const PROVENANCE: &str = "provenance.json";
}

/// The checkpoint pointer: which files hold the newest complete state.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Latest {
    /// Steps completed.
    pub step: usize,
    /// Weights file (relative to the run folder).
    pub weights: String,
    /// Optimizer state file.
    pub optim: String,
    /// Seconds of training so far (over all resumes).
    pub train_secs: f64,
}

/// Reads a JSON document.
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|source| Error::Json {
        path: path.to_path_buf(),
        source,
    })
}

/// Writes a JSON document atomically (temp + rename).
pub fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(v).map_err(|source| Error::Json {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(fsutil::write_atomic(path, text.as_bytes())?)
}

/// Saves named tensors as safetensors atomically.
pub fn save_tensors(path: &Path, tensors: &HashMap<String, Tensor>) -> Result<()> {
    let tmp = fsutil::begin(path)?;
    if let Err(source) = candle_core::safetensors::save(tensors, &tmp) {
        fsutil::abandon(&tmp);
        return Err(Error::Weights {
            path: path.to_path_buf(),
            source,
        });
    }
    fsutil::finish(&tmp, path).map_err(|e| {
        fsutil::abandon(&tmp);
        Error::io(path, e)
    })
}

/// The variables of a VarMap as named tensors (for saving).
pub fn var_tensors(vm: &VarMap) -> HashMap<String, Tensor> {
    named_vars(vm)
        .into_iter()
        .map(|(k, v)| (k, v.as_tensor().clone()))
        .collect()
}

/// Loads weights into the variables of `vm` in place (the models built on it see them).
pub fn load_weights(vm: &mut VarMap, path: &Path) -> Result<()> {
    vm.load(path).map_err(|source| Error::Weights {
        path: path.to_path_buf(),
        source,
    })
}

/// A run folder.
#[derive(Debug, Clone)]
pub struct RunFolder {
    dir: PathBuf,
}

impl RunFolder {
    /// The run folder at `dir` (nothing is created yet).
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        RunFolder { dir: dir.into() }
    }

    /// The folder itself.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// A file of the run.
    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// Creates the folder and its `checkpoints/`.
    pub fn create(&self) -> Result<()> {
        let c = self.path(files::CHECKPOINTS);
        std::fs::create_dir_all(&c).map_err(|e| Error::io(&c, e))
    }

    /// The run's saved configuration.
    pub fn config<T: DeserializeOwned>(&self) -> Result<T> {
        read_json(&self.path(files::CONFIG))
    }

    /// Saves the run's configuration.
    pub fn save_config<T: Serialize>(&self, cfg: &T) -> Result<()> {
        write_json(&self.path(files::CONFIG), cfg)
    }

    /// Whether a complete checkpoint exists.
    pub fn has_checkpoint(&self) -> bool {
        self.path(files::LATEST).is_file()
    }

    /// The newest complete checkpoint.
    pub fn latest(&self) -> Result<Latest> {
        read_json(&self.path(files::LATEST))
    }

    /// The final weights `final_name` when the run has finished, else the newest checkpoint's.
    pub fn final_or_latest(&self, final_name: &str) -> Result<PathBuf> {
        let final_w = self.path(final_name);
        if final_w.is_file() {
            return Ok(final_w);
        }
        Ok(self.path(&self.latest()?.weights))
    }

    /// Writes weights and optimizer state for `step`, then the `latest.json` pointer, then
    /// removes older checkpoints. A kill at any point leaves the previous pointer and its files
    /// intact.
    pub fn checkpoint(&self, vm: &VarMap, adam: &Adam, step: usize, train_secs: f64) -> Result<()> {
        let w = format!("{}/weights-{step:07}.safetensors", files::CHECKPOINTS);
        let o = format!("{}/optim-{step:07}.safetensors", files::CHECKPOINTS);
        save_tensors(&self.path(&w), &var_tensors(vm))?;
        save_tensors(&self.path(&o), &adam.state()?)?;
        write_json(
            &self.path(files::LATEST),
            &Latest {
                step,
                weights: w.clone(),
                optim: o.clone(),
                train_secs,
            },
        )?;
        if let Ok(rd) = std::fs::read_dir(self.path(files::CHECKPOINTS)) {
            for e in rd.flatten() {
                let name = format!("{}/{}", files::CHECKPOINTS, e.file_name().to_string_lossy());
                if name != w && name != o {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
        Ok(())
    }

    /// Keeps the log lines of steps up to `step`: a run killed after its last checkpoint logged
    /// steps that the resumed run repeats.
    pub fn truncate_log(&self, step: usize) -> Result<()> {
        let path = self.path(files::LOG);
        let Ok(text) = std::fs::read_to_string(&path) else {
            return Ok(());
        };
        let kept: Vec<&str> = text
            .lines()
            .filter(|l| {
                serde_json::from_str::<serde_json::Value>(l)
                    .ok()
                    .and_then(|v| v["step"].as_u64())
                    .is_some_and(|s| s as usize <= step)
            })
            .collect();
        let mut out = kept.join("\n");
        if !out.is_empty() {
            out.push('\n');
        }
        Ok(fsutil::write_atomic(&path, out.as_bytes())?)
    }

    /// The `kind == "val"` lines of the log, in order.
    pub fn val_lines(&self) -> Vec<serde_json::Value> {
        let Ok(text) = std::fs::read_to_string(self.path(files::LOG)) else {
            return vec![];
        };
        text.lines()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .filter(|v| v["kind"] == "val")
            .collect()
    }
}
