//! `cbem render`: labelled pairs with real textures, from the left views of a dataset
//! (`cbem_core::synth::retexture`, docs/DESIGN.md §6.2).

use crate::values::FormatArg;
use anyhow::{bail, Context, Result};
use cbem_core::contract::INVALID_DISP;
use cbem_core::dataset::list_pairs;
use cbem_core::io::png::write_png_rgb;
use cbem_core::io::read_raster;
use cbem_core::io::tiff::write::write_disparity_tiff;
use cbem_core::plane::Plane;
use cbem_core::synth::{retexture, RetextureConfig};
use cbem_core::viz::colorize;
use clap::Args;
use std::path::{Path, PathBuf};

/// Arguments of `cbem render`.
#[derive(Debug, Args)]
pub struct RenderArgs {
    /// Dataset whose left views give the textures (no ground truth needed).
    #[arg(long)]
    data: PathBuf,
    /// Layout of the dataset.
    #[arg(long, value_enum, default_value_t = FormatArg::Us3d)]
    format: FormatArg,
    /// Output folder (US3D layout: REN_*_LEFT_RGB.tif, _RIGHT_RGB.tif, _LEFT_DSP.tif).
    #[arg(long)]
    out: PathBuf,
    /// Side of the crop taken from each left view (the view's own size when smaller).
    #[arg(long, default_value_t = 512)]
    crop: usize,
    /// Pairs rendered from each left view (different crops and disparity fields).
    #[arg(long, default_value_t = 1)]
    per_view: usize,
    /// Only the pairs whose name contains this text.
    #[arg(long)]
    only: Option<String>,
    /// Seed; the same seed and data give the same pairs.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

/// The k-th crop of a view: a deterministic spread over the view (centre first).
fn crop_of(p: &Plane, side: usize, k: usize) -> Plane {
    let (cw, ch) = (side.min(p.width), side.min(p.height));
    let spots = [
        (0.5, 0.5),
        (0.2, 0.25),
        (0.8, 0.75),
        (0.25, 0.8),
        (0.75, 0.2),
    ];
    let (fx, fy) = spots[k % spots.len()];
    let x0 = ((p.width - cw) as f32 * fx) as usize;
    let y0 = ((p.height - ch) as f32 * fy) as usize;
    p.crop(x0, y0, cw, ch)
}

fn preview(path: &Path, l: &Plane, r: &Plane, d: &Plane) -> Result<()> {
    let top = l.data.iter().copied().fold(1e-6f32, f32::max);
    let grey = |p: &Plane| -> Vec<u8> {
        p.data
            .iter()
            .flat_map(|v| [((v / top).clamp(0.0, 1.0) * 255.0) as u8; 3])
            .collect()
    };
    let valid: Vec<f32> = d
        .data
        .iter()
        .copied()
        .filter(|&v| v != INVALID_DISP)
        .collect();
    let lo = valid.iter().copied().fold(f32::INFINITY, f32::min);
    let hi = valid.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let parts = [grey(l), grey(r), colorize(d, lo, hi.max(lo + 1.0))];
    let w = l.width;
    let mut rgb = Vec::with_capacity(parts.len() * parts[0].len());
    for y in 0..l.height {
        for part in &parts {
            rgb.extend_from_slice(&part[y * w * 3..(y + 1) * w * 3]);
        }
    }
    Ok(write_png_rgb(path, w * 3, l.height, &rgb)?)
}

/// Runs `cbem render`.
pub fn run(a: RenderArgs) -> Result<()> {
    if a.crop < 32 || a.per_view == 0 {
        bail!("need --crop >= 32 and --per-view >= 1");
    }
    let mut pairs = list_pairs(&a.data, a.format.format())?;
    if let Some(only) = &a.only {
        pairs.retain(|p| p.name.contains(only.as_str()));
        if pairs.is_empty() {
            bail!("no pair of {} has {only:?} in its name", a.data.display());
        }
    }
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    let cfg = RetextureConfig::default();
    let mut info = Vec::new();
    for (i, pair) in pairs.iter().enumerate() {
        let view = read_raster(&pair.left)?.intensity(&pair.left)?;
        for k in 0..a.per_view {
            let seed = a
                .seed
                .wrapping_mul(1_000_003)
                .wrapping_add((i * 97 + k) as u64);
            let p = retexture(&crop_of(&view, a.crop, k), &cfg, seed);
            let name = format!("REN_{}_{k}", pair.name.replace('_', "-"));
            let path = |s: &str| a.out.join(format!("{name}_{s}.tif"));
            write_disparity_tiff(&path("LEFT_RGB"), &p.left, None)?;
            write_disparity_tiff(&path("RIGHT_RGB"), &p.right, None)?;
            write_disparity_tiff(&path("LEFT_DSP"), &p.disp, None)?;
            if info.is_empty() {
                preview(&a.out.join("REN_preview.png"), &p.left, &p.right, &p.disp)?;
            }
            let n = p.disp.data.len() as f64;
            let valid = p.disp.data.iter().filter(|&&d| d != INVALID_DISP).count() as f64;
            info.push(serde_json::json!({
                "name": name, "source": pair.left, "seed": seed, "vshift": p.vshift,
                "valid_fraction": valid / n,
                "tall_fraction": p.height.data.iter().filter(|&&z| z > 15.0).count() as f64 / n,
            }));
        }
    }
    let doc = serde_json::json!({
        "generator": "cbem render (cbem_core::synth::retexture)",
        "data": a.data, "crop": a.crop, "seed": a.seed, "config": cfg, "pairs": info,
    });
    cbem_core::fsutil::write_atomic(&a.out.join("render.json"), doc.to_string().as_bytes())?;
    println!(
        "rendered {} pairs from {} views into {}",
        info.len(),
        pairs.len(),
        a.out.display()
    );
    Ok(())
}
