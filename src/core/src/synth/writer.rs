//! Writing generated pairs to disk in the US3D track-2 layout, with their manifest and a preview.

use super::config::SynthConfig;
use super::render::{generate_pair, SynthPair};
use crate::contract::INVALID_DISP;
use crate::dataset::pairs::PairPaths;
use crate::error::{Error, Result};
use crate::fsutil::write_atomic;
use crate::io::png::write_png_rgb;
use crate::io::tiff::write::{write_disparity_tiff, write_raster_tiff};
use crate::viz::colorize;
use serde::Serialize;
use std::path::Path;

/// One pair's entry in `synth.json`.
#[derive(Serialize)]
struct PairInfo {
    name: String,
    index: usize,
    disp_min: f32,
    disp_max: f32,
    valid_fraction: f64,
    occluded_fraction: f64,
}

/// `synth.json`: how the set was generated.
#[derive(Serialize)]
struct SynthManifest<'a> {
    generator: &'static str,
    seed: u64,
    pairs: Vec<PairInfo>,
    config: &'a SynthConfig,
}

/// Writes `pairs` generated pairs in the US3D track-2 layout: `<prefix>_<seed>_<idx>_LEFT_RGB.tif`,
/// `_RIGHT_RGB.tif` (u8 RGB), `_LEFT_DSP.tif` (float32, -999 invalid), plus `synth.json` (config,
/// seed, per-pair disparity range) and `<prefix>_<seed>_preview.png` of the first pair (left,
/// right, disparity). Returns the pairs as `list_pairs(out, Format::Us3d)` would list them.
pub fn write_us3d(
    out: &Path,
    cfg: &SynthConfig,
    seed: u64,
    pairs: usize,
    prefix: &str,
) -> Result<Vec<PairPaths>> {
    if pairs == 0 {
        return Err(Error::Argument {
            function: "write_us3d",
            reason: "zero pairs requested".into(),
        });
    }
    if prefix.is_empty() || prefix.contains(['/', '\\']) {
        return Err(Error::Argument {
            function: "write_us3d",
            reason: format!("bad prefix '{prefix}'"),
        });
    }
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let mut listed = Vec::with_capacity(pairs);
    let mut infos = Vec::with_capacity(pairs);
    for idx in 0..pairs {
        let p = generate_pair(cfg, seed, idx);
        let name = format!("{prefix}_{seed}_{idx:03}");
        let left = out.join(format!("{name}_LEFT_RGB.tif"));
        let right = out.join(format!("{name}_RIGHT_RGB.tif"));
        let dsp = out.join(format!("{name}_LEFT_DSP.tif"));
        write_raster_tiff(&left, &p.left)?;
        write_raster_tiff(&right, &p.right)?;
        write_disparity_tiff(&dsp, &p.disp, None)?;
        let valid: Vec<f32> = p
            .disp
            .data
            .iter()
            .copied()
            .filter(|&d| d != INVALID_DISP)
            .collect();
        let n = p.disp.data.len() as f64;
        infos.push(PairInfo {
            name: name.clone(),
            index: idx,
            disp_min: valid.iter().copied().fold(f32::INFINITY, f32::min),
            disp_max: valid.iter().copied().fold(f32::NEG_INFINITY, f32::max),
            valid_fraction: valid.len() as f64 / n,
            occluded_fraction: p.occluded.iter().filter(|&&o| o).count() as f64 / n,
        });
        if idx == 0 {
            write_preview(
                &out.join(format!("{prefix}_{seed}_preview.png")),
                &p,
                cfg.max_abs_disp,
            )?;
        }
        listed.push(PairPaths {
            name,
            left,
            right,
            disp: Some(dsp),
        });
    }
    let manifest = SynthManifest {
        generator: "cbem synth v1",
        seed,
        pairs: infos,
        config: cfg,
    };
    let json_path = out.join("synth.json");
    let bytes = serde_json::to_vec_pretty(&manifest).map_err(|e| Error::Json {
        path: json_path.clone(),
        source: e,
    })?;
    write_atomic(&json_path, &bytes)?;
    Ok(listed)
}

fn write_preview(path: &Path, p: &SynthPair, max_d: f32) -> Result<()> {
    let (w, h) = (p.disp.width, p.disp.height);
    let colours = colorize(&p.disp, -max_d.abs(), max_d.abs());
    let mut rgb = Vec::with_capacity(w * 3 * h * 3);
    for y in 0..h {
        for src in [&p.left.data, &p.right.data] {
            rgb.extend(src[y * w * 3..(y + 1) * w * 3].iter().map(|&v| v as u8));
        }
        rgb.extend_from_slice(&colours[y * w * 3..(y + 1) * w * 3]);
    }
    write_png_rgb(path, w * 3, h, &rgb)
}
