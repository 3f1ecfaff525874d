//! `cbem synth`: VHR-like rectified pairs with exact ground truth, in US3D layout.

use crate::values::DomainArg;
use anyhow::{bail, Context, Result};
use cbem_core::synth::{domain, write_us3d};
use clap::Args;
use std::path::PathBuf;
use std::time::Instant;

/// Arguments of `cbem synth`.
#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
    /// Number of pairs.
    #[arg(long, default_value_t = 16)]
    pairs: usize,
    /// Width and height of each pair.
    #[arg(long, default_value_t = 256)]
    size: usize,
    /// Seed; the same seed gives the same pairs.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Scene domain.
    #[arg(long, value_enum, default_value_t = DomainArg::CityA)]
    domain: DomainArg,
    /// Largest |disparity| in pixels.
    #[arg(long)]
    max_disp: Option<f32>,
}

/// Runs `cbem synth`.
pub fn run(a: SynthArgs) -> Result<()> {
    let name = a.domain.name();
    let mut cfg = domain(name).with_context(|| format!("no synthetic domain {name:?}"))?;
    cfg.size = a.size;
    if let Some(m) = a.max_disp {
        cfg.max_abs_disp = m;
    }
    if a.pairs == 0 || a.size < 32 {
        bail!("need --pairs >= 1 and --size >= 32");
    }
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    let t = Instant::now();
    let written = write_us3d(&a.out, &cfg, a.seed, a.pairs, "SYN")?;
    println!(
        "wrote {} pairs of {}x{} ({name}) to {} in {:.1}s",
        written.len(),
        a.size,
        a.size,
        a.out.display(),
        t.elapsed().as_secs_f64()
    );
    Ok(())
}
