//! `cbem finetune`: step 3 of the routine on its own.

use crate::values::FormatArg;
use anyhow::Result;
use cbem_train::finetune::{self, FinetuneConfig, FinetuneOptions, FinetuneRunConfig};
use cbem_train::run::{files, RunFolder};
use clap::Args;
use std::path::PathBuf;
use std::time::Instant;

/// Arguments of `cbem finetune`.
#[derive(Debug, Args)]
pub struct FinetuneArgs {
    /// The core's run folder.
    #[arg(long)]
    core: PathBuf,
    /// The CBEM run folder (trained on this core).
    #[arg(long)]
    cbem: PathBuf,
    /// Unlabelled pairs of the target domain (the last tenth validates).
    #[arg(long)]
    data: PathBuf,
    /// Their layout.
    #[arg(long, value_enum, default_value_t = FormatArg::Us3d)]
    format: FormatArg,
    /// Fine-tuning run folder (loadable as a core run: `cbem export --run` takes it).
    #[arg(long)]
    out: PathBuf,
    /// Continue the run in --out.
    #[arg(long)]
    resume: bool,
    /// Most epochs (stops earlier when the validation loss rises).
    #[arg(long)]
    epochs: Option<usize>,
    /// Steps per epoch.
    #[arg(long)]
    epoch_steps: Option<usize>,
    /// Pixels with a CBEM score below this take part.
    #[arg(long)]
    threshold: Option<f32>,
    /// Learning rate.
    #[arg(long)]
    lr: Option<f64>,
    /// Weight of the unsupervised loss kept alongside (0: self-supervised term only).
    #[arg(long)]
    w_unsup: Option<f32>,
    /// Seed of the crops and augmentation (the routine uses the core's seed).
    #[arg(long)]
    seed: Option<u64>,
    /// Hide the progress bar.
    #[arg(long)]
    quiet: bool,
}

fn schedule(a: &FinetuneArgs) -> FinetuneConfig {
    let mut ft = FinetuneConfig::default();
    if let Some(v) = a.epochs {
        ft.max_epochs = v;
    }
    if let Some(v) = a.epoch_steps {
        ft.steps_per_epoch = v.max(1);
    }
    if let Some(v) = a.threshold {
        ft.threshold = v;
    }
    if let Some(v) = a.lr {
        ft.lr = v;
    }
    if let Some(v) = a.w_unsup {
        ft.w_unsup = v;
    }
    if let Some(v) = a.seed {
        ft.seed = v;
    }
    ft
}

/// Runs `cbem finetune`.
pub fn run(a: FinetuneArgs) -> Result<()> {
    let folder = RunFolder::new(&a.out);
    let rc: FinetuneRunConfig = if a.resume && folder.path(files::CONFIG).is_file() {
        folder.config()?
    } else {
        FinetuneRunConfig::new(&a.core, &a.cbem, &a.data, &a.format.name(), schedule(&a))?
    };
    let t = Instant::now();
    let opts = FinetuneOptions {
        out: a.out.clone(),
        resume: a.resume,
        progress: !a.quiet,
        stop_at: None,
    };
    let s = finetune::finetune(&rc, &opts)?;
    let hist: Vec<String> = s.val_history.iter().map(|v| format!("{v:.4}")).collect();
    println!(
        "fine-tuned {} steps in {:.1}s; kept epoch {} = step {} (validation self-supervised loss by epoch: {})",
        s.steps_done,
        t.elapsed().as_secs_f64(),
        s.best_epoch,
        s.best_epoch * rc.finetune.steps_per_epoch,
        hist.join(", ")
    );
    Ok(())
}
