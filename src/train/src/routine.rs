//! The paper's three-step routine as one command (SPEC §5-6): the core trained without ground
//! truth, CBEM trained on labelled pairs of another domain with the core frozen, and the core
//! fine-tuned under CBEM's mask. Each step is a run folder of its own under the routine's folder
//! (`core/`, `cbem/`, `finetune/`), so every step resumes where it stopped and a finished step is
//! skipped: running the same command again after a kill continues the routine.

use crate::cbem::{train_cbem, CbemRunConfig, CbemTrainOptions, CBEM_WEIGHTS};
use crate::error::{Error, Result};
use crate::finetune::{finetune, FinetuneConfig, FinetuneOptions, FinetuneRunConfig};
use crate::train::{files, read_json, train, RunConfig, TrainOptions};
use cbem_core::manifest::Manifest;
use std::path::{Path, PathBuf};

/// One step of the routine.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Stage {
    /// Unsupervised training of the core.
    Core,
    /// CBEM on labelled pairs, core frozen.
    Cbem,
    /// CBEM-masked fine-tuning of the core.
    Finetune,
}

impl Stage {
    /// Folder of the step inside the routine's folder.
    pub fn dir(self) -> &'static str {
        match self {
            Stage::Core => "core",
            Stage::Cbem => "cbem",
            Stage::Finetune => "finetune",
        }
    }
}

/// Parses `core,cbem,finetune` (any in-order subset; a later step needs the earlier ones done).
pub fn parse_stages(s: &str) -> Result<Vec<Stage>> {
    let mut v = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let st = match part {
            "core" => Stage::Core,
            "cbem" => Stage::Cbem,
            "finetune" => Stage::Finetune,
            other => {
                return Err(Error::Invalid(format!(
                    "unknown stage {other:?} (expected core, cbem or finetune)"
                )))
            }
        };
        if v.last().is_some_and(|&l| l >= st) {
            return Err(Error::Invalid(format!(
                "stages must be in the order core,cbem,finetune without repeats: {s:?}"
            )));
        }
        v.push(st);
    }
    if v.is_empty() {
        return Err(Error::Invalid("no stages given".into()));
    }
    Ok(v)
}

/// What the routine runs with.
pub struct Routine {
    /// The routine's folder.
    pub out: PathBuf,
    /// Steps to run.
    pub stages: Vec<Stage>,
    /// The core's configuration (ignored when `out/core` already holds one: that one resumes).
    pub core: RunConfig,
    /// CBEM's configuration; its `core` is set to `out/core` here.
    pub cbem: Option<CbemRunConfig>,
    /// The fine-tuning schedule (on the core's unlabelled data).
    pub finetune: FinetuneConfig,
    /// Export the result (core or fine-tuned core, plus CBEM when trained) to this model folder.
    pub export: Option<PathBuf>,
    /// Model name for the export.
    pub name: String,
    /// Show progress bars.
    pub progress: bool,
}

fn saved_or<T: serde::de::DeserializeOwned>(dir: &Path, fresh: T) -> Result<T> {
    let p = dir.join(files::CONFIG);
    if p.is_file() {
        read_json(&p)
    } else {
        Ok(fresh)
    }
}

/// Runs the routine's steps in order; returns the model folder when exporting.
pub fn run(r: &Routine) -> Result<Option<Manifest>> {
    let core_dir = r.out.join(Stage::Core.dir());
    let cbem_dir = r.out.join(Stage::Cbem.dir());
    let ft_dir = r.out.join(Stage::Finetune.dir());
    // refuse up front what a later step would refuse after hours of training
    if r.stages.contains(&Stage::Cbem) && r.cbem.is_none() && !cbem_dir.join(CBEM_WEIGHTS).is_file()
    {
        return Err(Error::Invalid(
            "the cbem stage needs labelled pairs (--labelled)".into(),
        ));
    }
    if r.stages.contains(&Stage::Finetune) && r.core.model.stages < 2 {
        return Err(Error::Invalid(
            "the finetune stage needs a cascaded core (preset tiny3, small or paper)".into(),
        ));
    }
    for &st in &r.stages {
        match st {
            Stage::Core => {
                if core_dir.join(files::WEIGHTS).is_file() {
                    eprintln!("core: done ({})", core_dir.display());
                    continue;
                }
                let rc: RunConfig = saved_or(&core_dir, r.core.clone())?;
                eprintln!("core: training in {}", core_dir.display());
                let opts = TrainOptions {
                    out: core_dir.clone(),
                    resume: true,
                    progress: r.progress,
                    stop_at: None,
                };
                std::fs::create_dir_all(&core_dir).map_err(|e| Error::io(&core_dir, e))?;
                train(&rc, &opts)?;
            }
            Stage::Cbem => {
                if cbem_dir.join(CBEM_WEIGHTS).is_file() {
                    eprintln!("cbem: done ({})", cbem_dir.display());
                    continue;
                }
                let mut fresh = r.cbem.clone().ok_or_else(|| {
                    Error::Invalid("the cbem stage needs labelled pairs (--labelled)".into())
                })?;
                fresh.core = core_dir.clone();
                let rc: CbemRunConfig = saved_or(&cbem_dir, fresh)?;
                need_finished(&core_dir, files::WEIGHTS, "core")?;
                eprintln!("cbem: training in {}", cbem_dir.display());
                let opts = CbemTrainOptions {
                    out: cbem_dir.clone(),
                    resume: true,
                    stop_at: None,
                };
                train_cbem(&rc, &opts)?;
            }
            Stage::Finetune => {
                need_finished(&core_dir, files::WEIGHTS, "core")?;
                need_finished(&cbem_dir, CBEM_WEIGHTS, "cbem")?;
                let fresh = FinetuneRunConfig::new(
                    &core_dir,
                    &cbem_dir,
                    &r.core.data,
                    &r.core.format,
                    r.finetune.clone(),
                )?;
                let rc: FinetuneRunConfig = saved_or(&ft_dir, fresh)?;
                eprintln!("finetune: {}", ft_dir.display());
                let opts = FinetuneOptions {
                    out: ft_dir.clone(),
                    resume: true,
                    progress: r.progress,
                    stop_at: None,
                };
                let s = finetune(&rc, &opts)?;
                eprintln!(
                    "finetune: kept epoch {} (validation self-supervised loss by epoch: {:?})",
                    s.best_epoch, s.val_history
                );
            }
        }
    }
    let Some(dir) = &r.export else {
        return Ok(None);
    };
    let core_run = if ft_dir.join(files::WEIGHTS).is_file() {
        &ft_dir
    } else {
        &core_dir
    };
    let mut m = crate::exporter::export_run(core_run, dir, &r.name)?;
    if cbem_dir.join(CBEM_WEIGHTS).is_file() {
        m = crate::cbem::export_cbem(&cbem_dir, dir)?;
    }
    Ok(Some(m))
}

fn need_finished(dir: &Path, weights: &str, what: &str) -> Result<()> {
    if dir.join(weights).is_file() {
        Ok(())
    } else {
        Err(Error::Invalid(format!(
            "the {what} step has not finished ({} is missing); run it first",
            dir.join(weights).display()
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stages_parse_in_order_only() {
        assert_eq!(
            parse_stages("core,cbem,finetune").unwrap(),
            vec![Stage::Core, Stage::Cbem, Stage::Finetune]
        );
        assert_eq!(parse_stages("finetune").unwrap(), vec![Stage::Finetune]);
        assert!(parse_stages("cbem,core").is_err());
        assert!(parse_stages("core,core").is_err());
        assert!(parse_stages("core,lidar").is_err());
        assert!(parse_stages("").is_err());
    }
}
