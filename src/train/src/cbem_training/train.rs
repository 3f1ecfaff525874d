//! Step 2 of the routine (docs/DESIGN.md §6): CBEM trained with the core frozen, weighted BCE on
//! random crops of a few labelled pairs, Adam at a constant rate, checkpointed like every run.

use crate::cbem_training::bce::bce_loss;
use crate::cbem_training::config::CbemRunConfig;
use crate::cbem_training::data::{cbem_batch, load_labelled, prepare, Prepared};
use crate::core_training::load_core;
use crate::error::{Error, Result};
use crate::run::{self, load_weights, save_tensors, var_tensors, RunFolder, Session, Start};
use crate::trainer::{self, EpochEnd, Schedule, StepLoss, Task};
use candle_nn::VarMap;
use cbem_core::contract::files::CBEM_WEIGHTS;
use cbem_nn::cbem::{build_cbem, CbemModel};
use cbem_nn::init::seeded_init;
use indicatif::ProgressBar;
use std::path::{Path, PathBuf};

/// Options of [`train_cbem`] outside the reproducible configuration.
pub struct CbemTrainOptions {
    /// Run folder.
    pub out: PathBuf,
    /// Continue from the newest checkpoint in `out`.
    pub resume: bool,
    /// Stop at the first checkpoint at or after this many steps.
    pub stop_at: Option<usize>,
}

/// What a call of [`train_cbem`] achieved.
#[derive(Debug, Clone)]
pub struct CbemTrainSummary {
    /// Steps completed so far.
    pub steps_done: usize,
    /// Whether the schedule is complete (final weights written).
    pub finished: bool,
    /// Final weights, or the newest checkpoint's.
    pub weights: PathBuf,
    /// Mean loss of the last (up to) 20 steps of this session.
    pub last_loss: f32,
}

/// Loads a CBEM run (final weights, else the newest checkpoint).
pub fn load_cbem_run(run: &Path) -> Result<(CbemRunConfig, VarMap, CbemModel)> {
    let folder = RunFolder::new(run);
    let rc: CbemRunConfig = folder.config()?;
    let (mut vm, m) = build_cbem(&rc.cbem)?;
    load_weights(&mut vm, &folder.final_or_latest(CBEM_WEIGHTS)?)?;
    Ok((rc, vm, m))
}

/// CBEM's training as a [`Task`].
struct CbemTask<'a> {
    rc: &'a CbemRunConfig,
    model: &'a CbemModel,
    data: &'a [Prepared],
    dmax: f32,
}

impl Task for CbemTask<'_> {
    fn what(&self) -> &'static str {
        "CBEM loss"
    }

    fn step(&mut self, step: usize) -> Result<StepLoss> {
        let tc = &self.rc.train;
        let b = cbem_batch(self.data, tc, step)?;
        let z = self.model.forward(&b.e_lr, &b.sigma, b.lr.as_ref())?;
        let (loss, pw, pos) = bce_loss(&z, &b.disp, &b.gt, self.dmax, tc.max_pos_weight)?;
        Ok(StepLoss {
            loss,
            lr: tc.lr,
            fields: serde_json::json!({"pos_weight": pw, "wrong_fraction": pos}),
        })
    }

    fn end_epoch(&mut self, _: usize, _: &mut Session, _: &ProgressBar) -> Result<EpochEnd> {
        Ok(EpochEnd::Continue)
    }
}

/// Trains CBEM with the core of `rc.core` frozen (or continues with `opts.resume`).
pub fn train_cbem(rc: &CbemRunConfig, opts: &CbemTrainOptions) -> Result<CbemTrainSummary> {
    let tc = &rc.train;
    if tc.crop < cbem_core::contract::CBEM_SIZE_MULTIPLE || tc.batch == 0 || tc.steps_per_epoch == 0
    {
        return Err(Error::Schedule {
            reason: "need crop >= 8, batch >= 1, steps per epoch >= 1".into(),
        });
    }
    let folder = RunFolder::new(&opts.out);
    folder.create()?;
    let (_, _, core) = load_core(&rc.core)?;
    let dmax = core.config().dmax;
    let samples = load_labelled(&rc.labelled, rc.format.parse()?)?;
    if samples.is_empty() {
        return Err(Error::Data {
            path: rc.labelled.clone(),
            reason: "no labelled pairs".into(),
        });
    }
    let data = prepare(&core, &samples, rc.cbem.lr_input)?;
    drop(core);
    // `load` and `seeded_init` set the variables in place, which the model reads
    let (mut vm, model) = build_cbem(&rc.cbem)?;
    let same = |saved: &CbemRunConfig| {
        if saved.cbem == rc.cbem {
            Ok(())
        } else {
            Err("CBEM")
        }
    };
    let start = Start {
        config: rc,
        resume: opts.resume,
        same: &same,
    };
    let mut session = run::open(&folder, start, &mut vm, |vm| Ok(seeded_init(vm, tc.seed)?))?;
    let sched = Schedule {
        total: tc.steps,
        steps_per_epoch: tc.steps_per_epoch,
        stop_at: opts.stop_at,
    };
    let mut task = CbemTask {
        rc,
        model: &model,
        data: &data,
        dmax,
    };
    let out = trainer::train(&mut task, &mut session, &vm, sched, &ProgressBar::hidden())?;
    if !out.finished {
        return Ok(CbemTrainSummary {
            steps_done: out.steps_done,
            finished: false,
            weights: folder.path(&folder.latest()?.weights),
            last_loss: out.recent_loss,
        });
    }
    let w = folder.path(CBEM_WEIGHTS);
    save_tensors(&w, &var_tensors(&vm))?;
    Ok(CbemTrainSummary {
        steps_done: tc.steps,
        finished: true,
        weights: w,
        last_loss: out.recent_loss,
    })
}
