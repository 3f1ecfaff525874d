//! Step 1 of the routine (docs/DESIGN.md §6): the core trained without ground truth (or, for
//! pretraining, supervised), on random crops with a warm-up + cosine schedule, validated and
//! checkpointed every epoch.

use crate::batch::{make_batch_gt, GroundTruth, TrainData};
use crate::core_training::loss::forward_loss;
use crate::core_training::run::{build_model, load_init, RunConfig};
use crate::core_training::validate::validate;
use crate::error::{Error, Result};
use crate::run::{self, files, save_tensors, var_tensors, RunFolder, Session, Start};
use crate::trainer::{self, EpochEnd, Schedule, StepLoss, Task};
use candle_core::{Device, Var};
use candle_nn::VarMap;
use cbem_core::dataset::Format;
use cbem_nn::config::ModelConfig;
use cbem_nn::init::{named_vars, seeded_init};
use cbem_nn::loss;
use cbem_nn::model::CoreModel;
use indicatif::ProgressBar;
use std::collections::HashMap;
use std::path::PathBuf;

/// Options of [`train`] that are not part of the reproducible configuration.
pub struct TrainOptions {
    /// Run folder.
    pub out: PathBuf,
    /// Continue from the newest checkpoint in `out`.
    pub resume: bool,
    /// Show a progress bar.
    pub progress: bool,
    /// Stop at the first checkpoint at or after this many steps (train in sessions; continue with
    /// `resume`). `None` trains to the end.
    pub stop_at: Option<usize>,
}

/// What a call of [`train`] achieved.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    /// Steps completed in the run so far.
    pub steps_done: usize,
    /// Whether the schedule is complete (final weights written).
    pub finished: bool,
    /// The final weights, or the newest checkpoint's when stopped early.
    pub weights: PathBuf,
    /// Training seconds over all sessions of the run.
    pub train_secs: f64,
}

/// Refuses a schedule or data set the run cannot train on, before anything is written.
fn check(rc: &RunConfig, data: &TrainData) -> Result<()> {
    let tc = &rc.train;
    if !tc.crop.is_multiple_of(ModelConfig::SIZE_MULTIPLE) {
        return Err(Error::Schedule {
            reason: format!(
                "crop {} must be a multiple of {}",
                tc.crop,
                ModelConfig::SIZE_MULTIPLE
            ),
        });
    }
    if data.train.is_empty() {
        return Err(Error::Data {
            path: rc.data.clone(),
            reason: "no training pairs".into(),
        });
    }
    if let Some(small) = data
        .train
        .iter()
        .find(|s| s.left.width < tc.crop || s.left.height < tc.crop)
    {
        return Err(Error::Data {
            path: rc.data.clone(),
            reason: format!(
                "pair {} is {}x{}, smaller than the crop {}",
                small.name, small.left.width, small.left.height, tc.crop
            ),
        });
    }
    if tc.w_gt > 0.0 {
        if tc.supervised {
            return Err(Error::Schedule {
                reason: "a supervised term weight applies to the unsupervised loss only".into(),
            });
        }
        if data.train.iter().all(|s| s.disp.is_none()) {
            return Err(Error::Data {
                path: rc.data.clone(),
                reason: "a supervised term was asked for, but no training pair has ground truth"
                    .into(),
            });
        }
    }
    Ok(())
}

/// The starting weights of a fresh run: a seeded initialisation, overwritten by the weights of
/// the `init_from` run where it has them.
fn init_weights(rc: &RunConfig, vm: &VarMap) -> Result<()> {
    seeded_init(vm, rc.train.seed)?;
    let Some(init) = &rc.train.init_from else {
        return Ok(());
    };
    let (imodel, ivm) = load_init(init)?;
    // A core trained without the full-resolution refinement may seed one with it: the shared
    // weights are copied and the refinement starts as the identity.
    let mut base = rc.model.clone();
    if imodel.full_refine.is_none() {
        base.full_refine = None;
    }
    // The range pooling has no weights: a core may be trained further with another one.
    for (b, i) in base.refine.iter_mut().zip(&imodel.refine) {
        b.range_pool = i.range_pool;
    }
    if imodel != base {
        return Err(Error::InitMismatch { run: init.clone() });
    }
    let src: HashMap<String, Var> = named_vars(&ivm).into_iter().collect();
    for (name, dst) in named_vars(vm) {
        if let Some(s) = src.get(&name) {
            dst.set(s.as_tensor())?;
        }
    }
    Ok(())
}

/// The core's training as a [`Task`]: unsupervised (or supervised) loss on each step's batch,
/// validation at the end of each epoch.
struct CoreTask<'a> {
    rc: &'a RunConfig,
    model: &'a CoreModel,
    data: &'a TrainData,
    dev: Device,
}

impl Task for CoreTask<'_> {
    fn what(&self) -> &'static str {
        "loss"
    }

    fn step(&mut self, step: usize) -> Result<StepLoss> {
        let tc = &self.rc.train;
        let lr = tc.lr_at(step);
        let dmax = self.rc.model.dmax;
        if tc.supervised {
            let (l, r, gt) = make_batch_gt(
                self.data,
                tc,
                step,
                &self.dev,
                GroundTruth::Required { dmax },
            )?;
            let (gt, valid) = gt.expect("requested");
            let out = self.model.forward(&l, &r)?;
            let total = loss::supervised(&out.stages, &gt, &valid, &tc.loss)?;
            let v = total.to_scalar::<f32>()?;
            let fields = serde_json::json!({
                "appearance": 0.0, "smoothness": 0.0, "census": 0.0,
                "kept": loss::mask_fraction(&valid)?, "supervised": v,
            });
            return Ok(StepLoss {
                loss: total,
                lr,
                fields,
            });
        }
        let want = if tc.w_gt > 0.0 {
            GroundTruth::WhereKnown { dmax }
        } else {
            GroundTruth::Skip
        };
        let (l, r, gt) = make_batch_gt(self.data, tc, step, &self.dev, want)?;
        let (out, parts) = forward_loss(self.model, &l, &r, &tc.loss.at_step(step))?;
        let mut fields = serde_json::json!({
            "appearance": parts.appearance, "smoothness": parts.smoothness,
            "census": parts.census, "kept": parts.kept,
        });
        let mut total = parts.total;
        if let Some((gt, valid)) = gt {
            // a batch without labelled crops gives 0 here (the masked mean of nothing)
            let sup = loss::supervised(&out.stages, &gt, &valid, &tc.loss)?;
            fields["supervised"] = sup.to_scalar::<f32>()?.into();
            fields["labelled"] = loss::mask_fraction(&valid)?.into();
            total = (total + (sup * f64::from(tc.w_gt))?)?;
        }
        Ok(StepLoss {
            loss: total,
            lr,
            fields,
        })
    }

    fn end_epoch(
        &mut self,
        done: usize,
        session: &mut Session,
        bar: &ProgressBar,
    ) -> Result<EpochEnd> {
        let tc = &self.rc.train;
        let val = validate(self.model, &self.data.val, tc, 256)?;
        let mut line = serde_json::json!({"kind": "val", "step": done,
            "epoch": done / tc.steps_per_epoch, "loss": val.loss});
        if let Some(s) = &val.stats {
            line["epe"] = s.epe().into();
            line["d1"] = s.d1().into();
            line["bad1"] = s.bad1().into();
            bar.println(format!(
                "step {done}: val loss {:.4}  EPE {:.3}  D1 {:.2}%  bad1 {:.2}%",
                val.loss,
                s.epe(),
                100.0 * s.d1(),
                100.0 * s.bad1()
            ));
        }
        session.log.line(&line)?;
        Ok(EpochEnd::Continue)
    }
}

/// Trains the core model (or continues it with `opts.resume`).
pub fn train(rc: &RunConfig, opts: &TrainOptions) -> Result<TrainSummary> {
    let tc = &rc.train;
    let format: Format = rc.format.parse()?;
    let data = TrainData::load(&rc.data, format, tc.val_fraction)?;
    check(rc, &data)?;
    let folder = RunFolder::new(&opts.out);
    folder.create()?;
    let (mut vm, model) = build_model(&rc.model)?;
    let same = |saved: &RunConfig| {
        if saved.model == rc.model {
            Ok(())
        } else {
            Err("model")
        }
    };
    let start = Start {
        config: rc,
        resume: opts.resume,
        same: &same,
    };
    let mut session = run::open(&folder, start, &mut vm, |vm| init_weights(rc, vm))?;
    let bar = cbem_core::progress::bar("train", "steps", tc.steps, session.start, opts.progress);
    let sched = Schedule {
        total: tc.steps,
        steps_per_epoch: tc.steps_per_epoch,
        stop_at: opts.stop_at,
    };
    let mut task = CoreTask {
        rc,
        model: &model,
        data: &data,
        dev: Device::Cpu,
    };
    let out = trainer::train(&mut task, &mut session, &vm, sched, &bar)?;
    bar.finish_and_clear();
    if !out.finished {
        return Ok(TrainSummary {
            steps_done: out.steps_done,
            finished: false,
            weights: folder.path(&folder.latest()?.weights),
            train_secs: out.train_secs,
        });
    }
    let final_w = folder.path(files::WEIGHTS);
    save_tensors(&final_w, &var_tensors(&vm))?;
    Ok(TrainSummary {
        steps_done: tc.steps,
        finished: true,
        weights: final_w,
        train_secs: out.train_secs,
    })
}
