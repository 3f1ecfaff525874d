//! `cbem baseline`: the metrics of a constant-disparity prediction, the reference a model's
//! figures are read against.

use crate::values::FormatArg;
use anyhow::{Context, Result};
use cbem_core::dataset::{list_pairs, load_sample};
use cbem_core::metrics::{DispStats, EvalReport};
use clap::Args;
use std::path::PathBuf;

/// Arguments of `cbem baseline`.
#[derive(Debug, Args)]
pub struct BaselineArgs {
    /// Data folder with ground truth.
    #[arg(long)]
    data: PathBuf,
    /// Its layout.
    #[arg(long, value_enum, default_value_t = FormatArg::Us3d)]
    format: FormatArg,
    /// The constant disparity predicted everywhere.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    value: f32,
    /// Evaluated range [-dmax, dmax).
    #[arg(long, default_value_t = 1e9)]
    dmax: f32,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// Runs `cbem baseline`.
pub fn run(a: BaselineArgs) -> Result<()> {
    let mut report = EvalReport::default();
    for p in list_pairs(&a.data, a.format.format())? {
        let s = load_sample(&p)?;
        let gt = s
            .disp
            .with_context(|| format!("{}: no ground truth", p.name))?;
        let pred = vec![a.value; gt.data.len()];
        let mut st = DispStats::default();
        st.accumulate(&pred, &gt.data, -a.dmax, a.dmax);
        report.pooled.merge(&st);
        report.per_image.push((p.name.clone(), st));
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!("constant disparity {} on {}:", a.value, a.data.display());
        print!("{}", report.table());
    }
    Ok(())
}
