//! `cbem train-cbem`, `eval-cbem` and `export-cbem`: step 2 of the routine, the error score's
//! quality, and adding `cbem.onnx` to a model folder.

use crate::cmd::schedule::{Fields, ScheduleArgs};
use crate::values::{CbemPresetArg, FormatArg};
use anyhow::Result;
use cbem_nn::cbem::CbemConfig;
use cbem_train::cbem_training::{
    self, load_cbem_run, CbemRunConfig, CbemTrainConfig, CbemTrainOptions,
};
use cbem_train::core_training::load_core;
use cbem_train::export::export_cbem;
use cbem_train::run::{files, RunFolder};
use clap::Args;
use std::path::PathBuf;
use std::time::Instant;

/// Arguments of `cbem train-cbem`.
#[derive(Debug, Args)]
pub struct TrainCbemArgs {
    /// The core: its run folder (written by `cbem train`) or an exported model folder.
    #[arg(long)]
    core: PathBuf,
    /// Labelled pairs (with ground truth), ideally of another domain.
    #[arg(long)]
    labelled: PathBuf,
    /// Layout of the labelled folder.
    #[arg(long, value_enum, default_value_t = FormatArg::Us3d)]
    format: FormatArg,
    /// CBEM run folder (config, checkpoints, log, cbem.safetensors).
    #[arg(long)]
    out: PathBuf,
    /// CBEM preset.
    #[arg(long, value_enum, default_value_t = CbemPresetArg::Tiny)]
    preset: CbemPresetArg,
    /// Also feed CBEM the left-right distance of the core's disparity (docs/DESIGN.md §5): one
    /// more core run per pair here and per tile in the runner.
    #[arg(long)]
    lr_input: bool,
    /// Continue the run in --out from its newest checkpoint.
    #[arg(long)]
    resume: bool,
    #[command(flatten)]
    schedule: ScheduleArgs,
}

/// Runs `cbem train-cbem`.
pub fn train(a: TrainCbemArgs) -> Result<()> {
    let folder = RunFolder::new(&a.out);
    let mut rc: CbemRunConfig = if a.resume && folder.path(files::CONFIG).is_file() {
        folder.config()?
    } else {
        CbemRunConfig {
            cbem: CbemConfig {
                lr_input: a.lr_input,
                ..CbemConfig::preset(a.preset.name())?
            },
            train: CbemTrainConfig::preset(a.preset.name()),
            core: a.core.clone(),
            labelled: a.labelled.clone(),
            format: a.format.name(),
        }
    };
    let tc = &mut rc.train;
    a.schedule.apply(Fields {
        steps: &mut tc.steps,
        steps_per_epoch: &mut tc.steps_per_epoch,
        crop: &mut tc.crop,
        batch: &mut tc.batch,
        lr: &mut tc.lr,
        seed: &mut tc.seed,
    });
    let t = Instant::now();
    let opts = CbemTrainOptions {
        out: a.out.clone(),
        resume: a.resume,
        stop_at: a.schedule.stop_after,
    };
    let sum = cbem_training::train_cbem(&rc, &opts)?;
    println!(
        "{}: {}/{} steps in {:.1}s, recent loss {:.4}; weights {}",
        if sum.finished {
            "finished"
        } else {
            "stopped (continue with --resume)"
        },
        sum.steps_done,
        rc.train.steps,
        t.elapsed().as_secs_f64(),
        sum.last_loss,
        sum.weights.display()
    );
    Ok(())
}

/// Arguments of `cbem eval-cbem`.
#[derive(Debug, Args)]
pub struct EvalCbemArgs {
    /// The CBEM run folder (its config names the core run).
    #[arg(long)]
    cbem: PathBuf,
    /// Another core run than the one CBEM was trained with.
    #[arg(long)]
    core: Option<PathBuf>,
    /// Labelled pairs to evaluate on.
    #[arg(long)]
    data: PathBuf,
    /// Their layout.
    #[arg(long, value_enum, default_value_t = FormatArg::Us3d)]
    format: FormatArg,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// Runs `cbem eval-cbem`.
pub fn eval(a: EvalCbemArgs) -> Result<()> {
    let (rc, _, model) = load_cbem_run(&a.cbem)?;
    let core_run = a.core.unwrap_or(rc.core.clone());
    let (_, _, core_model) = load_core(&core_run)?;
    let samples = cbem_training::load_labelled(&a.data, a.format.format())?;
    let ev = cbem_training::evaluate(&core_model, &model, &samples)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&ev)?);
        return Ok(());
    }
    let f = |v: Option<f64>| v.map_or("n/a".to_string(), |v| format!("{v:.4}"));
    println!(
        "{} pairs of {}: core bad1 {:.2}%, AUROC CBEM {}, AUROC sigma {}",
        ev.pairs,
        a.data.display(),
        100.0 * ev.bad1,
        f(ev.auroc_cbem),
        f(ev.auroc_sigma)
    );
    Ok(())
}

/// Arguments of `cbem export-cbem`.
#[derive(Debug, Args)]
pub struct ExportCbemArgs {
    /// The CBEM run folder.
    #[arg(long)]
    run: PathBuf,
    /// The existing model folder (holding core.onnx and model.json).
    #[arg(long)]
    core_model: PathBuf,
}

/// Runs `cbem export-cbem`.
pub fn export(a: ExportCbemArgs) -> Result<()> {
    let m = export_cbem(&a.run, &a.core_model)?;
    let e = m.cbem.as_ref().expect("set by export_cbem");
    println!(
        "added {} to {} (sha256 {})",
        e.file,
        a.core_model.display(),
        &e.sha256[..16]
    );
    Ok(())
}
