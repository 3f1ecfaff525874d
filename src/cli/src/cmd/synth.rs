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
    /// Tree heights in metres, MIN,MAX (default: the domain's). Tall, narrow crowns are what a
    /// coarse-to-fine cascade loses (docs/DESIGN.md §6.3).
    #[arg(long, value_parser = parse_span, value_name = "MIN,MAX")]
    tree_height: Option<(f32, f32)>,
    /// Tree crown radii in metres, MIN,MAX (default: the domain's).
    #[arg(long, value_parser = parse_span, value_name = "MIN,MAX")]
    tree_radius: Option<(f32, f32)>,
    /// Expected fraction of the ground covered by crowns (default: the domain's).
    #[arg(long)]
    tree_density: Option<f32>,
}

/// Parses "MIN,MAX" into a non-empty span of finite, non-negative numbers.
fn parse_span(s: &str) -> std::result::Result<(f32, f32), String> {
    let (a, b) = s
        .split_once(',')
        .ok_or_else(|| format!("expected MIN,MAX, got {s:?}"))?;
    let a: f32 = a
        .trim()
        .parse()
        .map_err(|_| format!("not a number: {a:?}"))?;
    let b: f32 = b
        .trim()
        .parse()
        .map_err(|_| format!("not a number: {b:?}"))?;
    if !(a.is_finite() && b.is_finite() && 0.0 <= a && a <= b) {
        return Err(format!("need 0 <= MIN <= MAX, got {s:?}"));
    }
    Ok((a, b))
}

/// Runs `cbem synth`.
pub fn run(a: SynthArgs) -> Result<()> {
    let name = a.domain.name();
    let mut cfg = domain(name).with_context(|| format!("no synthetic domain {name:?}"))?;
    cfg.size = a.size;
    if let Some(m) = a.max_disp {
        cfg.max_abs_disp = m;
    }
    if let Some(h) = a.tree_height {
        cfg.tree_height = h;
    }
    if let Some(r) = a.tree_radius {
        cfg.tree_radius = r;
    }
    if let Some(d) = a.tree_density {
        if !(0.0..=1.0).contains(&d) {
            bail!("tree density must lie in [0, 1], got {d}");
        }
        cfg.tree_density = d;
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
