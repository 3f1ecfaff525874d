//! Step 3 of the paper's routine (SPEC §5): fine-tune a cascaded core on unlabelled pairs with a
//! self-supervised loss masked by the frozen CBEM's score. Where CBEM trusts the final disparity
//! (score < t), the coarser stages are pulled towards it (smooth L1, the final output a constant);
//! training stops as soon as that loss rises on the validation pairs, and the weights of the
//! epoch before are kept.
//!
//! A fine-tuning run folder is also a core run folder: its `config.json` holds the core's
//! [`RunConfig`] fields (so `load_run`, `cbem export` and `--core` of the other commands take it)
//! plus the fine-tuning schedule and the two runs it came from.

use crate::cbem::{load_cbem_run, CbemModel};
use crate::error::{Error, Result};
use crate::plot;
use crate::train::{
    checkpoint, files, forward_loss, load_run, make_batch, named_vars, plane_tensor, read_json,
    save_tensors, step_bar, tensor_plane, truncate_log, var_tensors, write_json, Adam, Latest,
    RunConfig, TrainData,
};
use candle_core::{DType, Device, Tensor};
use cbem_core::data::augment::center_crop;
use cbem_core::data::dataset::Format;
use cbem_core::metrics::DispStats;
use cbem_nn::config::TrainConfig;
use cbem_nn::loss;
use cbem_nn::model::{CoreModel, CoreOutput};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Schedule and loss of the fine-tuning.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct FinetuneConfig {
    /// Most epochs (the paper ran 6 and stopped after 5).
    pub max_epochs: usize,
    /// Optimizer steps per epoch (validation and checkpoint after each).
    pub steps_per_epoch: usize,
    /// Crop side (multiple of 32).
    pub crop: usize,
    /// Pairs per step.
    pub batch: usize,
    /// Adam learning rate, constant: a tenth of the core schedule's final rate, as the paper's
    /// 1e-5 was a tenth of its unsupervised 1e-4.
    pub lr: f64,
    /// Pixels whose CBEM score is below this take part in the self-supervised loss.
    pub threshold: f32,
    /// Weight of the core's own unsupervised loss kept alongside (0: the self-supervised term
    /// alone, as SPEC §5 writes it). It anchors the final stage, which the self-supervised term
    /// gives no gradient (its output is the constant target).
    pub w_unsup: f32,
    /// Seed of the crops and augmentation.
    pub seed: u64,
}

impl Default for FinetuneConfig {
    fn default() -> Self {
        FinetuneConfig {
            max_epochs: 6,
            steps_per_epoch: 50,
            crop: 128,
            batch: 4,
            lr: 1e-4,
            threshold: 0.5,
            w_unsup: 1.0,
            seed: 0,
        }
    }
}

/// Everything a fine-tuning run needs; saved as its `config.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FinetuneRunConfig {
    /// The core's configuration with `data` / `format` set to the fine-tuning pairs: what makes
    /// the folder loadable as a core run.
    #[serde(flatten)]
    pub base: RunConfig,
    /// The fine-tuning schedule.
    pub finetune: FinetuneConfig,
    /// The core run fine-tuned.
    pub core_run: PathBuf,
    /// The CBEM run whose score masks the loss.
    pub cbem_run: PathBuf,
}

impl FinetuneRunConfig {
    /// A fine-tuning run of `core_run` under `cbem_run` on the pairs in `data`.
    pub fn new(
        core_run: &Path,
        cbem_run: &Path,
        data: &Path,
        format: &str,
        ft: FinetuneConfig,
    ) -> Result<Self> {
        let mut base = RunConfig::load(core_run)?;
        base.data = data.to_path_buf();
        base.format = format.to_string();
        Ok(FinetuneRunConfig {
            base,
            finetune: ft,
            core_run: core_run.to_path_buf(),
            cbem_run: cbem_run.to_path_buf(),
        })
    }
}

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

/// CBEM's trust mask [B, 1, H, W] (1 where score < `threshold`) for the core's final output.
pub fn trust_mask(
    cbem: &CbemModel,
    left: &Tensor,
    right: &Tensor,
    out: &CoreOutput,
    threshold: f32,
) -> Result<Tensor> {
    let score = cbem.score(left, right, &out.disp.detach(), &out.sigma.detach())?;
    Ok(score.detach().lt(threshold as f64)?.to_dtype(DType::F32)?)
}

/// The self-supervised loss of SPEC §5: the mean over the coarser stages of the masked mean of
/// smoothL1(d_final - d_i), with d_final a constant.
pub fn selfsup_loss(out: &CoreOutput, mask: &Tensor) -> Result<Tensor> {
    let n = out.stages.len();
    if n < 2 {
        return Err(Error::Invalid(
            "fine-tuning needs a cascaded core (stages = 3): a single stage has no coarser output"
                .into(),
        ));
    }
    let target = out.disp.detach();
    let mut acc: Option<Tensor> = None;
    for st in &out.stages[..n - 1] {
        let t = loss::masked_mean(&loss::smooth_l1(&(&st.disp - &target)?)?, mask)?;
        acc = Some(match acc {
            None => t,
            Some(a) => (a + t)?,
        });
    }
    Ok((acc.expect("n >= 2") / (n - 1) as f64)?)
}

/// Mean validation self-supervised loss over whole (centre-cropped to 256) validation pairs, and
/// EPE statistics where they have ground truth (logged, never used for stopping).
fn validate(
    core: &CoreModel,
    cbem: &CbemModel,
    val: &[cbem_core::data::dataset::StereoSample],
    threshold: f32,
) -> Result<(f32, f32, Option<DispStats>)> {
    let dev = Device::Cpu;
    let dmax = core.config().dmax;
    let (mut sum, mut kept) = (0f32, 0f32);
    let mut stats: Option<DispStats> = None;
    for s in val {
        let s = center_crop(s, 256);
        let l = plane_tensor(&s.left, &dev)?;
        let r = plane_tensor(&s.right, &dev)?;
        let out = core.forward(&l, &r)?;
        let m = trust_mask(cbem, &l, &r, &out, threshold)?;
        sum += selfsup_loss(&out, &m)?.to_scalar::<f32>()?;
        kept += loss::mask_fraction(&m)?;
        if let Some(gt) = &s.disp {
            let pred = tensor_plane(&out.disp)?;
            stats
                .get_or_insert_with(DispStats::default)
                .accumulate(&pred.data, &gt.data, -dmax, dmax);
        }
    }
    let n = val.len().max(1) as f32;
    Ok((sum / n, kept / n, stats))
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

/// The validation losses logged so far, by epoch (from the `val` lines of the log).
fn val_history(log: &Path) -> Vec<f32> {
    let Ok(text) = std::fs::read_to_string(log) else {
        return vec![];
    };
    text.lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["kind"] == "val")
        .filter_map(|v| v["selfsup"].as_f64().map(|x| x as f32))
        .collect()
}

/// Fine-tunes (or continues with `opts.resume`): epoch 0 is the validation of the unchanged
/// core, then each epoch trains, validates and either checkpoints or, when the validation loss
/// rose, stops and keeps the previous epoch's weights as `model.safetensors`.
pub fn finetune(rc: &FinetuneRunConfig, opts: &FinetuneOptions) -> Result<FinetuneSummary> {
    let ft = &rc.finetune;
    if ft.steps_per_epoch == 0 || ft.batch == 0 || ft.max_epochs == 0 {
        return Err(Error::Invalid(
            "need steps per epoch, batch and epochs >= 1".into(),
        ));
    }
    if !ft
        .crop
        .is_multiple_of(cbem_nn::config::ModelConfig::SIZE_MULTIPLE)
    {
        return Err(Error::Invalid(format!(
            "crop {} must be a multiple of 32",
            ft.crop
        )));
    }
    if rc.base.model.stages < 2 {
        return Err(Error::Invalid(
            "fine-tuning needs a cascaded core (preset tiny3, small or paper)".into(),
        ));
    }
    let out = &opts.out;
    let final_w = out.join(files::WEIGHTS);
    let log_path = out.join(files::LOG);
    let latest_path = out.join(files::LATEST);
    if final_w.is_file() && opts.resume {
        let hist = val_history(&log_path);
        let best = best_epoch(&hist);
        let latest: Latest = read_json(&latest_path)?;
        return Ok(FinetuneSummary {
            steps_done: latest.step,
            finished: true,
            best_epoch: best,
            val_history: hist,
        });
    }
    let (_, _, cbem) = load_cbem_run(&rc.cbem_run)?;
    let format: Format = rc.base.format.parse()?;
    let data = TrainData::load(&rc.base.data, format, rc.base.train.val_fraction)?;
    if data.train.is_empty() || data.val.is_empty() {
        return Err(Error::Invalid(format!(
            "{}: fine-tuning needs training and validation pairs (at least 2)",
            rc.base.data.display()
        )));
    }
    let (_, mut vm, core) = load_run(&rc.core_run)?;
    // only now, with every input checked, does the run folder appear
    std::fs::create_dir_all(out.join("checkpoints")).map_err(|e| Error::io(out, e))?;
    if core.config() != &rc.base.model {
        return Err(Error::Invalid(format!(
            "{}: its model configuration differs from the fine-tuning run's",
            rc.core_run.display()
        )));
    }
    let mut adam;
    let mut step;
    let mut secs;
    let mut hist;
    if opts.resume && latest_path.is_file() {
        let saved: FinetuneRunConfig = read_json(&out.join(files::CONFIG))?;
        if saved.base.model != rc.base.model || saved.finetune != rc.finetune {
            return Err(Error::Invalid(
                "--resume: the configuration differs from the run's".into(),
            ));
        }
        let latest: Latest = read_json(&latest_path)?;
        vm.load(out.join(&latest.weights))?;
        adam = Adam::new(named_vars(&vm))?;
        adam.load_state(&out.join(&latest.optim))?;
        step = latest.step;
        secs = latest.train_secs;
        truncate_log(&log_path, step)?;
        hist = val_history(&log_path);
    } else {
        if latest_path.is_file() {
            return Err(Error::Invalid(format!(
                "{} already holds a run; pass --resume to continue it or choose another --out",
                out.display()
            )));
        }
        let _ = std::fs::remove_file(&log_path);
        adam = Adam::new(named_vars(&vm))?;
        step = 0;
        secs = 0.0;
        hist = vec![];
    }
    write_json(&out.join(files::CONFIG), rc)?;
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(|e| Error::io(&log_path, e))?;
    let mut log_line = |v: serde_json::Value| -> Result<()> {
        writeln!(log, "{v}").map_err(|e| Error::io(&log_path, e))?;
        log.flush().map_err(|e| Error::io(&log_path, e))
    };
    if hist.is_empty() {
        // epoch 0: the core as it came, and a checkpoint of it in case epoch 1 is already worse
        let (v, kept, st) = validate(&core, &cbem, &data.val, ft.threshold)?;
        log_line(val_line(0, 0, v, kept, st.as_ref()))?;
        hist.push(v);
        checkpoint(out, &vm, &adam, 0, 0.0)?;
    }
    // the crops and augmentation of the core trainer, with this schedule's crop, batch and seed
    let tc = TrainConfig {
        crop: ft.crop,
        batch: ft.batch,
        seed: ft.seed,
        ..rc.base.train.clone()
    };
    let total = ft.max_epochs * ft.steps_per_epoch;
    let bar = step_bar("finetune", total, step, opts.progress);
    let dev = Device::Cpu;
    let t0 = Instant::now();
    let secs_before = secs;
    let lc = rc.base.train.loss.at_step(usize::MAX);
    let mut stopped = false;
    while step < total {
        let ts = Instant::now();
        let (l, r) = make_batch(&data, &tc, step, &dev)?;
        let (out_b, parts) = if ft.w_unsup > 0.0 {
            let (o, p) = forward_loss(&core, &l, &r, &lc)?;
            (o, Some(p))
        } else {
            (core.forward(&l, &r)?, None)
        };
        let mask = trust_mask(&cbem, &l, &r, &out_b, ft.threshold)?;
        let ss = selfsup_loss(&out_b, &mask)?;
        let mut total_loss = ss.clone();
        if let Some(p) = &parts {
            total_loss = (total_loss + (&p.total * ft.w_unsup as f64)?)?;
        }
        let lv = total_loss.to_scalar::<f32>()?;
        if !lv.is_finite() {
            return Err(Error::Invalid(format!(
                "fine-tuning loss became {lv} at step {step}; lower the learning rate"
            )));
        }
        let grads = total_loss.backward()?;
        adam.step(&grads, ft.lr)?;
        step += 1;
        log_line(serde_json::json!({
            "kind": "train", "step": step, "loss": lv, "selfsup": ss.to_scalar::<f32>()?,
            "unsup": parts.as_ref().map(|p| p.total.to_scalar::<f32>()).transpose()?,
            "trusted": loss::mask_fraction(&mask)?, "lr": ft.lr,
            "step_secs": ts.elapsed().as_secs_f64(),
        }))?;
        bar.set_message(format!("loss {lv:.4}"));
        bar.inc(1);
        if step.is_multiple_of(ft.steps_per_epoch) {
            let epoch = step / ft.steps_per_epoch;
            let (v, kept, st) = validate(&core, &cbem, &data.val, ft.threshold)?;
            log_line(val_line(step, epoch, v, kept, st.as_ref()))?;
            let prev = *hist.last().expect("epoch 0 is validated first");
            hist.push(v);
            let _ = plot::plot_log(&log_path, &out.join(files::CURVES));
            if v > prev {
                // the previous epoch's checkpoint is still the newest: it becomes the result
                stopped = true;
                break;
            }
            secs = secs_before + t0.elapsed().as_secs_f64();
            checkpoint(out, &vm, &adam, step, secs)?;
            if step < total && opts.stop_at.is_some_and(|s| step >= s) {
                bar.finish_and_clear();
                return Ok(FinetuneSummary {
                    steps_done: step,
                    finished: false,
                    best_epoch: best_epoch(&hist),
                    val_history: hist,
                });
            }
        }
    }
    bar.finish_and_clear();
    let best = best_epoch(&hist);
    let latest: Latest = read_json(&latest_path)?;
    if stopped {
        let w = candle_core::safetensors::load(out.join(&latest.weights), &Device::Cpu)?;
        save_tensors(&final_w, &w)?;
    } else {
        save_tensors(&final_w, &var_tensors(&vm))?;
    }
    Ok(FinetuneSummary {
        steps_done: step.max(latest.step),
        finished: true,
        best_epoch: best,
        val_history: hist,
    })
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
