//! The paper's routine as one command (docs/DESIGN.md §5-6): optionally a supervised pretraining
//! on synthetic pairs with ground truth (the paper's SceneFlow step), the core trained without
//! ground truth, CBEM trained on labelled pairs of another domain with the core frozen, and the
//! core fine-tuned under CBEM's mask. Each step is a run folder of its own under the routine's
//! folder (`pretrain/`, `core/`, `cbem/`, `finetune/`), so every step resumes where it stopped and
//! a finished step is skipped: running the same command again after a kill continues the
//! routine. `routine.json` records each step's training seconds over all sessions.

use crate::cbem_training::{train_cbem, CbemRunConfig, CbemTrainOptions};
use crate::core_training::{train, RunConfig, TrainOptions};
use crate::error::{Error, Result};
use crate::export::{export_cbem, export_run};
use crate::finetune::{finetune, FinetuneConfig, FinetuneOptions, FinetuneRunConfig};
use crate::run::{files, read_json, write_json, RunFolder};
use cbem_core::contract::files::CBEM_WEIGHTS;
use cbem_core::manifest::Manifest;
use std::path::{Path, PathBuf};

/// One step of the routine.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Stage {
    /// Supervised pretraining of the core on labelled (synthetic) pairs; the core step then
    /// starts from its weights.
    Pretrain,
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
            Stage::Pretrain => "pretrain",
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
            "pretrain" => Ok(Stage::Pretrain),
            "core" => Ok(Stage::Core),
            "cbem" => Ok(Stage::Cbem),
            "finetune" => Ok(Stage::Finetune),
            other => Err(Error::UnknownStage { name: other.into() }),
        }
    }
}

/// Checks a list of steps: non-empty, in the order pretrain, core, cbem, finetune, without repeats (any
/// in-order subset; a later step needs the earlier ones done).
pub fn check_stages(stages: &[Stage]) -> Result<()> {
    if stages.is_empty() {
        return Err(Error::Stages {
            reason: "no stages given".into(),
        });
    }
    if stages.windows(2).any(|w| w[0] >= w[1]) {
        return Err(Error::Stages {
            reason: "they must be in the order pretrain,core,cbem,finetune without repeats".into(),
        });
    }
    Ok(())
}

/// Parses `pretrain,core,cbem,finetune` (see [`check_stages`]).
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
    /// The pretraining's configuration (supervised; ignored when `out/pretrain` already holds
    /// one: that one resumes).
    pub pretrain: Option<RunConfig>,
    /// The core's configuration (ignored when `out/core` already holds one: that one resumes);
    /// with the pretrain step in the list its `init_from` is set to `out/pretrain`.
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
    let dir = |st: Stage| r.out.join(st.dir());
    let (pre_dir, core_dir) = (dir(Stage::Pretrain), dir(Stage::Core));
    let (cbem_dir, ft_dir) = (dir(Stage::Cbem), dir(Stage::Finetune));
    // refuse up front what a later step would refuse after hours of training
    if r.stages.contains(&Stage::Pretrain)
        && r.pretrain.is_none()
        && !pre_dir.join(files::WEIGHTS).is_file()
    {
        return Err(Error::NeedsPretrainData);
    }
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
            Stage::Pretrain => {
                let fresh = r.pretrain.clone().ok_or(Error::NeedsPretrainData);
                train_core_step(st, &pre_dir, fresh, r.progress)?;
            }
            Stage::Core => {
                let mut fresh = r.core.clone();
                if r.stages.contains(&Stage::Pretrain) {
                    need_finished(&pre_dir, files::WEIGHTS, "pretrain")?;
                    fresh.train.init_from = Some(pre_dir.clone());
                }
                train_core_step(st, &core_dir, Ok(fresh), r.progress)?;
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
            Stage::Finetune => run_finetune(r, &core_dir, &cbem_dir, &ft_dir)?,
        }
        write_times(&r.out)?;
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

/// A core training step (pretrain or core) in `dir`: skipped when finished, resumed when
/// started, else begun from `fresh` (whose error only matters then).
fn train_core_step(st: Stage, dir: &Path, fresh: Result<RunConfig>, progress: bool) -> Result<()> {
    let name = st.dir();
    if dir.join(files::WEIGHTS).is_file() {
        eprintln!("{name}: done ({})", dir.display());
        return Ok(());
    }
    let rc: RunConfig = if dir.join(files::CONFIG).is_file() {
        read_json(&dir.join(files::CONFIG))?
    } else {
        fresh?
    };
    eprintln!("{name}: training in {}", dir.display());
    let opts = TrainOptions {
        out: dir.to_path_buf(),
        resume: true,
        progress,
        stop_at: None,
    };
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    train(&rc, &opts)?;
    Ok(())
}

fn run_finetune(r: &Routine, core_dir: &Path, cbem_dir: &Path, ft_dir: &Path) -> Result<()> {
    need_finished(core_dir, files::WEIGHTS, "core")?;
    need_finished(cbem_dir, CBEM_WEIGHTS, "cbem")?;
    let fresh = FinetuneRunConfig::new(
        core_dir,
        cbem_dir,
        &r.core.data,
        &r.core.format,
        r.finetune.clone(),
    )?;
    let rc: FinetuneRunConfig = saved_or(ft_dir, fresh)?;
    eprintln!("finetune: {}", ft_dir.display());
    let opts = FinetuneOptions {
        out: ft_dir.to_path_buf(),
        resume: true,
        progress: r.progress,
        stop_at: None,
    };
    let s = finetune(&rc, &opts)?;
    eprintln!(
        "finetune: kept epoch {} (validation self-supervised loss by epoch: {:?})",
        s.best_epoch, s.val_history
    );
    Ok(())
}

/// One step's entry in `routine.json`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StageTime {
    /// The step's folder name.
    pub stage: String,
    /// Steps its newest checkpoint records (after an early stop, the kept epoch's).
    pub steps: usize,
    /// Wall seconds of training (steps and validation passes) up to the newest checkpoint, over
    /// all sessions: what the kept result cost.
    pub train_secs: f64,
    /// Seconds of every training step its log records: also the steps redone after a kill and
    /// a fine-tuning epoch rejected by the early stop (validation passes excluded).
    pub logged_step_secs: f64,
}

/// Sum of the `step_secs` of a run log's training lines (0 without a log).
fn logged_step_secs(log: &Path) -> f64 {
    let Ok(text) = std::fs::read_to_string(log) else {
        return 0.0;
    };
    text.lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["kind"] == "train")
        .filter_map(|v| v["step_secs"].as_f64())
        .sum()
}

/// The training seconds of every step folder of a routine that has a checkpoint, in the
/// routine's order.
pub fn stage_times(out: &Path) -> Vec<StageTime> {
    [Stage::Pretrain, Stage::Core, Stage::Cbem, Stage::Finetune]
        .iter()
        .filter_map(|st| {
            let dir = out.join(st.dir());
            let l = RunFolder::new(&dir).latest().ok()?;
            Some(StageTime {
                stage: st.dir().into(),
                steps: l.step,
                train_secs: l.train_secs,
                logged_step_secs: logged_step_secs(&dir.join(files::LOG)),
            })
        })
        .collect()
}

/// Writes `routine.json` (the wall times of [`stage_times`]) atomically.
fn write_times(out: &Path) -> Result<()> {
    let times = stage_times(out);
    let total: f64 = times.iter().map(|t| t.logged_step_secs).sum();
    let doc = serde_json::json!({"stages": times, "logged_step_secs": total});
    write_json(&out.join(ROUTINE_TIMES), &doc)
}

/// The routine folder's record of its steps' wall times.
pub const ROUTINE_TIMES: &str = "routine.json";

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
        assert_eq!(
            parse_stages("pretrain,core").unwrap(),
            vec![Stage::Pretrain, Stage::Core]
        );
        assert!(parse_stages("core,pretrain").is_err());
    }
}
