//! `cbem export`: a trained run folder -> a model folder.

use anyhow::{bail, Result};
use cbem_train::cbem_training::CbemRunConfig;
use cbem_train::core_training::RunConfig;
use cbem_train::export::export_run;
use cbem_train::run::RunFolder;
use clap::Args;
use std::path::PathBuf;

/// Arguments of `cbem export`.
#[derive(Debug, Args)]
pub struct ExportArgs {
    /// Run folder written by `cbem train`.
    #[arg(long)]
    run: PathBuf,
    /// Model folder to write.
    #[arg(long)]
    out: PathBuf,
    /// Model name recorded in model.json (default: the preset).
    #[arg(long)]
    name: Option<String>,
}

/// Runs `cbem export`.
pub fn run(a: ExportArgs) -> Result<()> {
    let rc = match RunConfig::load(&a.run) {
        Ok(rc) => rc,
        // a CBEM run joins the model folder of its core instead of making one
        Err(_) if RunFolder::new(&a.run).config::<CbemRunConfig>().is_ok() => bail!(
            "{} is a CBEM run: add it to its core's model folder with `cbem export-cbem --run {} --core-model DIR`",
            a.run.display(),
            a.run.display()
        ),
        Err(e) => return Err(e.into()),
    };
    let name = a.name.unwrap_or(rc.model.preset.clone());
    let m = export_run(&a.run, &a.out, &name)?;
    println!(
        "exported {} to {} (core.onnx sha256 {})",
        m.name,
        a.out.display(),
        &m.core.sha256[..16]
    );
    Ok(())
}

/// Arguments of `cbem reemit`.
#[derive(Debug, Args)]
pub struct ReemitArgs {
    /// Model folder whose core.onnx is rebuilt from its core.safetensors and model.json.
    #[arg(long)]
    model: PathBuf,
}

/// Runs `cbem reemit`.
pub fn reemit(a: ReemitArgs) -> Result<()> {
    let m = cbem_train::export::reemit_core(&a.model)?;
    println!(
        "re-emitted {} in {} (core.onnx sha256 {})",
        m.name,
        a.model.display(),
        &m.core.sha256[..16]
    );
    Ok(())
}
