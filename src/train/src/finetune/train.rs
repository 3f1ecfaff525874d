//! Step 3 of the routine (docs/DESIGN.md §6): the core fine-tuned under the frozen CBEM's mask.
//! Epoch 0 is the validation of the unchanged core; each epoch then trains, validates and either
//! checkpoints or, when the validation loss rose, stops and keeps the previous epoch's weights.

use crate::batch::{make_batch, TrainData};
use crate::cbem_training::load_cbem_run;
use crate::config::TrainConfig;
use crate::core_training::{forward_loss, load_run};
use crate::error::{Error, Result};
use crate::finetune::config::FinetuneRunConfig;
use crate::finetune::selfsup::{selfsup_loss, trust_mask, validate};
use crate::run::{self, files, save_tensors, var_tensors, RunFolder, Session, Start};
use crate::trainer::{self, EpochEnd, Outcome, Schedule, StepLoss, Task};
use candle_core::Device;
use candle_nn::VarMap;
use cbem_core::dataset::Format;
use cbem_core::metrics::DispStats;
use cbem_nn::cbem::CbemModel;
use cbem_nn::config::ModelConfig;
use cbem_nn::loss::{self, LossConfig};
use cbem_nn::model::CoreModel;
use indicatif::ProgressBar;
use std::path::PathBuf;

/// Where fine-tuning ended.
#[derive(Debug, Clone)]
pub struct FinetuneSummary {
    /// Steps trained (including those of an epoch discarded by the early stop).
    pub steps_done: usize,
    /// Whether the run is complete (early stop or the last epoch): final weights written.
    pub finished: bool,
    /// The epoch whose weights are kept (0: the core unchanged).
    pub best_epoch: usize,
    /// Validation self-supervised loss of each epoch, from epoch 0 (before fine-tuning).
    pub val_history: Vec<f32>,
}

/// Options of [`finetune`] outside the reproducible configuration.
pub struct FinetuneOptions {
    /// Run folder.
    pub out: PathBuf,
    /// Continue the run in `out`.
    pub resume: bool,
    /// Show a progress bar.
    pub progress: bool,
    /// Stop after the first epoch that ends at or after this many steps (continue with
    /// `resume`).
    pub stop_at: Option<usize>,
}

/// The validation losses logged so far, by epoch.
fn val_history(folder: &RunFolder) -> Vec<f32> {
    folder
        .val_lines()
        .iter()
        .filter_map(|v| v["selfsup"].as_f64().map(|x| x as f32))
        .collect()
}

/// The epoch the early stop keeps: the last one before the first rise.
fn best_epoch(hist: &[f32]) -> usize {
    hist.windows(2)
        .position(|w| w[1] > w[0])
        .unwrap_or(hist.len().saturating_sub(1))
}

fn val_line(
    step: usize,
    epoch: usize,
    selfsup: f32,
    trusted: f32,
    st: Option<&DispStats>,
) -> serde_json::Value {
    let mut v = serde_json::json!({"kind": "val", "step": step, "epoch": epoch, "loss": selfsup,
        "selfsup": selfsup, "trusted": trusted});
    if let Some(s) = st {
        v["epe"] = s.epe().into();
        v["d1"] = s.d1().into();
        v["bad1"] = s.bad1().into();
    }
    v
}

/// Refuses a schedule or core the fine-tuning cannot run with.
fn check(rc: &FinetuneRunConfig) -> Result<()> {
    let ft = &rc.finetune;
    if ft.steps_per_epoch == 0 || ft.batch == 0 || ft.max_epochs == 0 {
        return Err(Error::Schedule {
            reason: "need steps per epoch, batch and epochs >= 1".into(),
        });
    }
    if !ft.crop.is_multiple_of(ModelConfig::SIZE_MULTIPLE) {
        return Err(Error::Schedule {
            reason: format!(
                "crop {} must be a multiple of {}",
                ft.crop,
                ModelConfig::SIZE_MULTIPLE
            ),
        });
    }
    if rc.base.model.stages < 2 {
        return Err(Error::NeedsCascade {
            what: "fine-tuning",
        });
    }
    Ok(())
}

/// The fine-tuning as a [`Task`].
struct FinetuneTask<'a> {
    rc: &'a FinetuneRunConfig,
    core: &'a CoreModel,
    cbem: &'a CbemModel,
    data: &'a TrainData,
    /// The core trainer's crops and augmentation with this schedule's crop, batch and seed.
    tc: TrainConfig,
    /// The core's loss as at the end of its schedule.
    lc: LossConfig,
    hist: Vec<f32>,
}

impl Task for FinetuneTask<'_> {
    fn what(&self) -> &'static str {
        "fine-tuning loss"
    }

    fn step(&mut self, step: usize) -> Result<StepLoss> {
        let ft = &self.rc.finetune;
        let (l, r) = make_batch(self.data, &self.tc, step, &Device::Cpu)?;
        let (out, parts) = if ft.w_unsup > 0.0 {
            let (o, p) = forward_loss(self.core, &l, &r, &self.lc)?;
            (o, Some(p))
        } else {
            (self.core.forward(&l, &r)?, None)
        };
        let mask = trust_mask(self.cbem, self.core, &l, &r, &out, ft.threshold)?;
        let ss = selfsup_loss(&out, &mask)?;
        let mut total = ss.clone();
        if let Some(p) = &parts {
            total = (total + (&p.total * ft.w_unsup as f64)?)?;
        }
        let fields = serde_json::json!({
            "selfsup": ss.to_scalar::<f32>()?,
            "unsup": parts.as_ref().map(|p| p.total.to_scalar::<f32>()).transpose()?,
            "trusted": loss::mask_fraction(&mask)?,
        });
        Ok(StepLoss {
            loss: total,
            lr: ft.lr,
            fields,
        })
    }

    fn end_epoch(
        &mut self,
        done: usize,
        session: &mut Session,
        _: &ProgressBar,
    ) -> Result<EpochEnd> {
        let ft = &self.rc.finetune;
        let (v, kept, st) = validate(self.core, self.cbem, &self.data.val, ft.threshold)?;
        let epoch = done / ft.steps_per_epoch;
        session
            .log
            .line(&val_line(done, epoch, v, kept, st.as_ref()))?;
        let prev = *self.hist.last().expect("epoch 0 is validated first");
        self.hist.push(v);
        // on a rise the previous epoch's checkpoint stays the newest: it becomes the result
        Ok(if v > prev {
            EpochEnd::Stop
        } else {
            EpochEnd::Continue
        })
    }
}

/// Fine-tunes (or continues with `opts.resume`) the core of `rc.core_run` under the CBEM of
/// `rc.cbem_run`.
pub fn finetune(rc: &FinetuneRunConfig, opts: &FinetuneOptions) -> Result<FinetuneSummary> {
    check(rc)?;
    let ft = &rc.finetune;
    let folder = RunFolder::new(&opts.out);
    let final_w = folder.path(files::WEIGHTS);
    if final_w.is_file() && opts.resume {
        let hist = val_history(&folder);
        return Ok(FinetuneSummary {
            steps_done: folder.latest()?.step,
            finished: true,
            best_epoch: best_epoch(&hist),
            val_history: hist,
        });
    }
    let (_, _, cbem) = load_cbem_run(&rc.cbem_run)?;
    let format: Format = rc.base.format.parse()?;
    let data = TrainData::load(&rc.base.data, format, rc.base.train.val_fraction)?;
    if data.train.is_empty() || data.val.is_empty() {
        return Err(Error::Data {
            path: rc.base.data.clone(),
            reason: "fine-tuning needs training and validation pairs (at least 2)".into(),
        });
    }
    let (_, mut vm, core) = load_run(&rc.core_run)?;
    if core.config() != &rc.base.model {
        return Err(Error::InitMismatch {
            run: rc.core_run.clone(),
        });
    }
    // only now, with every input checked, does the run folder appear
    folder.create()?;
    let same = |saved: &FinetuneRunConfig| {
        if saved.base.model == rc.base.model && saved.finetune == rc.finetune {
            Ok(())
        } else {
            Err("fine-tuning")
        }
    };
    let start = Start {
        config: rc,
        resume: opts.resume,
        same: &same,
    };
    // fresh: the weights are the core run's, already loaded
    let mut session = run::open(&folder, start, &mut vm, |_| Ok(()))?;
    let mut hist = if session.resumed {
        val_history(&folder)
    } else {
        vec![]
    };
    if hist.is_empty() {
        // epoch 0: the core as it came, and a checkpoint of it in case epoch 1 is already worse
        let (v, kept, st) = validate(&core, &cbem, &data.val, ft.threshold)?;
        session.log.line(&val_line(0, 0, v, kept, st.as_ref()))?;
        hist.push(v);
        folder.checkpoint(&vm, &session.adam, 0, 0.0)?;
    }
    let total = ft.max_epochs * ft.steps_per_epoch;
    let bar = cbem_core::progress::bar("finetune", "steps", total, session.start, opts.progress);
    let mut task = FinetuneTask {
        rc,
        core: &core,
        cbem: &cbem,
        data: &data,
        tc: TrainConfig {
            crop: ft.crop,
            batch: ft.batch,
            seed: ft.seed,
            ..rc.base.train.clone()
        },
        lc: rc.base.train.loss.at_step(usize::MAX),
        hist,
    };
    let sched = Schedule {
        total,
        steps_per_epoch: ft.steps_per_epoch,
        stop_at: opts.stop_at,
    };
    let out = trainer::train(&mut task, &mut session, &vm, sched, &bar)?;
    bar.finish_and_clear();
    finish(&folder, &vm, &out, task.hist)
}

/// The summary of a session; for a finished run also the final weights: the previous epoch's
/// checkpoint after an early stop, else the current weights.
fn finish(
    folder: &RunFolder,
    vm: &VarMap,
    out: &Outcome,
    hist: Vec<f32>,
) -> Result<FinetuneSummary> {
    if !out.finished {
        return Ok(FinetuneSummary {
            steps_done: out.steps_done,
            finished: false,
            best_epoch: best_epoch(&hist),
            val_history: hist,
        });
    }
    let latest = folder.latest()?;
    let final_w = folder.path(files::WEIGHTS);
    if out.stopped {
        let w = candle_core::safetensors::load(folder.path(&latest.weights), &Device::Cpu)?;
        save_tensors(&final_w, &w)?;
    } else {
        save_tensors(&final_w, &var_tensors(vm))?;
    }
    Ok(FinetuneSummary {
        steps_done: out.steps_done.max(latest.step),
        finished: true,
        best_epoch: best_epoch(&hist),
        val_history: hist,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn early_stop_keeps_the_epoch_before_the_first_rise() {
        assert_eq!(best_epoch(&[1.0, 0.9, 0.8, 0.85, 0.7]), 2);
        assert_eq!(best_epoch(&[1.0, 0.9, 0.8]), 2);
        assert_eq!(best_epoch(&[1.0, 1.1]), 0);
        assert_eq!(best_epoch(&[1.0]), 0);
    }
}
