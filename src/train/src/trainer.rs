//! The one training loop (docs/DESIGN.md §6): per step a loss from the task, a finiteness check,
//! the backward pass and an Adam update, a log line and the progress bar; per epoch the task's
//! own end-of-epoch work (validation, early stop), an atomic checkpoint and the curves.

use crate::error::{Error, Result};
use crate::plot;
use crate::run::{files, Session};
use candle_core::Tensor;
use candle_nn::{Optimizer, VarMap};
use indicatif::ProgressBar;
use std::time::Instant;

/// The loss of one step and what the log line adds to it.
pub struct StepLoss {
    /// The differentiable total.
    pub loss: Tensor,
    /// The step's learning rate.
    pub lr: f64,
    /// Extra fields of the step's log line (a JSON object; `kind`, `step`, `loss`, `lr` and
    /// `step_secs` are added by the loop).
    pub fields: serde_json::Value,
}

/// What a task decides at the end of an epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EpochEnd {
    /// Checkpoint this epoch and go on.
    Continue,
    /// Stop without checkpointing this epoch (the previous checkpoint is the result).
    Stop,
}

/// One kind of training (core, CBEM, fine-tuning) as the loop sees it.
pub trait Task {
    /// What diverges when the loss stops being finite ("loss", "CBEM loss", ...).
    fn what(&self) -> &'static str;
    /// The loss of step `step` (0-based).
    fn step(&mut self, step: usize) -> Result<StepLoss>;
    /// Called after the last step of each epoch (`done` steps completed), before its
    /// checkpoint; may log, print through `bar`, and stop.
    fn end_epoch(
        &mut self,
        done: usize,
        session: &mut Session,
        bar: &ProgressBar,
    ) -> Result<EpochEnd>;
}

/// The loop's schedule.
#[derive(Debug, Clone, Copy)]
pub struct Schedule {
    /// Total steps of the run.
    pub total: usize,
    /// Steps per epoch (validation and checkpoint interval).
    pub steps_per_epoch: usize,
    /// Stop at the first checkpoint at or after this many steps (continue by resuming).
    pub stop_at: Option<usize>,
}

/// Where the loop ended.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// Steps completed (those of an epoch discarded by a stop included).
    pub steps_done: usize,
    /// Whether the schedule ran to its end or the task stopped it.
    pub finished: bool,
    /// Whether the task stopped it.
    pub stopped: bool,
    /// Training seconds over all sessions, as of the last checkpoint.
    pub train_secs: f64,
    /// Mean loss of the last (up to) 20 steps of this session.
    pub recent_loss: f32,
}

/// Runs `task` from the session's start to the end of the schedule (or to `stop_at`, or to the
/// task's stop), updating the variables of `vm`.
pub fn train<T: Task>(
    task: &mut T,
    session: &mut Session,
    vm: &VarMap,
    sched: Schedule,
    bar: &ProgressBar,
) -> Result<Outcome> {
    let t0 = Instant::now();
    let secs_before = session.train_secs;
    let mut secs = secs_before;
    let mut recent = Vec::new();
    let mut done = session.start;
    let outcome = |done, finished, stopped, secs, recent: &[f32]| Outcome {
        steps_done: done,
        finished,
        stopped,
        train_secs: secs,
        recent_loss: mean_tail(recent),
    };
    for step in session.start..sched.total {
        let ts = Instant::now();
        let s = task.step(step)?;
        let v = s.loss.to_scalar::<f32>()?;
        if !v.is_finite() {
            return Err(Error::Diverged {
                what: task.what(),
                step,
                value: v,
            });
        }
        let grads = s.loss.backward()?;
        session.adam.set_learning_rate(s.lr);
        session.adam.step(&grads)?;
        recent.push(v);
        done = step + 1;
        let mut line = s.fields;
        line["kind"] = "train".into();
        line["step"] = done.into();
        line["loss"] = v.into();
        line["lr"] = s.lr.into();
        line["step_secs"] = ts.elapsed().as_secs_f64().into();
        session.log.line(&line)?;
        bar.set_message(format!("loss {v:.4}"));
        bar.inc(1);
        if !done.is_multiple_of(sched.steps_per_epoch) && done != sched.total {
            continue;
        }
        let end = task.end_epoch(done, session, bar)?;
        let _ = plot::plot_log(
            &session.folder.path(files::LOG),
            &session.folder.path(files::CURVES),
        );
        if end == EpochEnd::Stop {
            return Ok(outcome(done, true, true, secs, &recent));
        }
        secs = secs_before + t0.elapsed().as_secs_f64();
        session.folder.checkpoint(vm, &session.adam, done, secs)?;
        if done < sched.total && sched.stop_at.is_some_and(|s| done >= s) {
            return Ok(outcome(done, false, false, secs, &recent));
        }
    }
    Ok(outcome(done.max(sched.total), true, false, secs, &recent))
}

fn mean_tail(v: &[f32]) -> f32 {
    let t = &v[v.len().saturating_sub(20)..];
    t.iter().sum::<f32>() / t.len().max(1) as f32
}
