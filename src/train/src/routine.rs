//! The paper's three-step routine as one command (docs/DESIGN.md §5-6): the core trained without ground
//! truth, CBEM trained on labelled pairs of another domain with the core frozen, and the core
//! fine-tuned under CBEM's mask. Each step is a run folder of its own under the routine's folder
//! (`core/`, `cbem/`, `finetune/`), so every step resumes where it stopped and a finished step is
//! skipped: running the same command again after a kill continues the routine.

use crate::cbem_training::{train_cbem, CbemRunConfig, CbemTrainOptions};
use crate::core_training::{train, RunConfig, TrainOptions};
use crate::error::{Error, Result};
use crate::export::{export_cbem, export_run};
use crate::finetune::{finetune, FinetuneConfig, FinetuneOptions, FinetuneRunConfig};
use crate::run::{files, read_json};
use cbem_core::contract::files::CBEM_WEIGHTS;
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

impl std::str::FromStr for Stage {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "core" => Ok(Stage::Core),
            "cbem" => Ok(Stage::Cbem),
            "finetune" => Ok(Stage::Finetune),
            other => Err(Error::UnknownStage { name: other.into() }),
        }
    }
}

/// Checks a list of steps: non-empty, in the order core, cbem, finetune, without repeats (any
/// in-order subset; a later step needs the earlier ones done).
pub fn check_stages(stages: &[Stage]) -> Result<()> {
    if stages.is_empty() {
        return Err(Error::Stages {
            reason: "no stages given".into(),
        });
    }
    if stages.windows(2).any(|w| w[0] >= w[1]) {
        return Err(Error::Stages {
            reason: "they must be in the order core,cbem,finetune without repeats".into(),
        });
    }
    Ok(())
}

/// Parses `core,cbem,finetune` (see [`check_stages`]).
pub fn parse_stages(s: &str) -> Result<Vec<Stage>> {
    let v = s
        .split(',')
        .map(str::trim)
        .filter(|p| !p.is_empty())
        .map(str::parse)
        .collect::<Result<Vec<Stage>>>()?;
    check_stages(&v)?;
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
        return Err(Error::NeedsLabelled);
    }
    if r.stages.contains(&Stage::Finetune) && r.core.model.stages < 2 {
        return Err(Error::NeedsCascade {
            what: "the finetune stage",
        });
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
                let mut fresh = r.cbem.clone().ok_or(Error::NeedsLabelled)?;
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
    let mut m = export_run(core_run, dir, &r.name)?;
    if cbem_dir.join(CBEM_WEIGHTS).is_file() {
        m = export_cbem(&cbem_dir, dir)?;
    }
    Ok(Some(m))
}

fn need_finished(dir: &Path, weights: &str, step: &'static str) -> Result<()> {
    if dir.join(weights).is_file() {
        Ok(())
    } else {
        Err(Error::NotFinished {
            step,
            missing: dir.join(weights),
        })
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
