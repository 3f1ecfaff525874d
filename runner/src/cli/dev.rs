//! Hidden developer commands (`cbem-run dev ...`) that produce the figures the runner's design
//! rests on: large synthetic scenes for memory and speed, tiled-vs-whole agreement, and the
//! model's empirical receptive field that the default margin is derived from.

use crate::error::{Error, Result};
use crate::ort::{self, Engine};
use crate::post::median::usable;
use cbem_core::io::tiff::{SampleType, Source, StripWriter, TileWriter};
use cbem_core::plane::Plane;
use clap::{Args, Subcommand};
use serde_json::json;
use std::path::{Path, PathBuf};

/// Developer subcommands.
#[derive(Debug, Subcommand)]
pub enum Dev {
    /// Mirror-tile a pair into a large 8-bit grey TIFF pair (tiled, or striped), streaming.
    Mosaic(MosaicArgs),
    /// Max and mean absolute difference of two disparity TIFFs, and how many pixels differ in
    /// any bit (-999 included), streaming.
    Diff(DiffArgs),
    /// Distance over which a one-pixel change of the left view changes the model's output.
    Receptive(ReceptiveArgs),
}

/// Arguments of `dev mosaic`.
#[derive(Debug, Args)]
pub struct MosaicArgs {
    /// Source left view.
    #[arg(long)]
    pub left: PathBuf,
    /// Source right view.
    #[arg(long)]
    pub right: PathBuf,
    /// Side of the square output scene.
    #[arg(long)]
    pub size: usize,
    /// Output prefix: writes PREFIX_LEFT_RGB.tif and PREFIX_RIGHT_RGB.tif.
    #[arg(long)]
    pub out: PathBuf,
    /// TIFF tile side of the outputs (a multiple of 16), as satellite products are usually tiled.
    #[arg(long, default_value_t = 256)]
    pub tile: usize,
    /// Write striped TIFFs instead of tiled ones.
    #[arg(long)]
    pub striped: bool,
}

/// Arguments of `dev diff`.
#[derive(Debug, Args)]
pub struct DiffArgs {
    /// First disparity TIFF.
    pub a: PathBuf,
    /// Second disparity TIFF.
    pub b: PathBuf,
    /// Ignore this many pixels along every edge.
    #[arg(long, default_value_t = 0)]
    pub border: usize,
}

/// Arguments of `dev receptive`.
#[derive(Debug, Args)]
pub struct ReceptiveArgs {
    /// Model folder.
    #[arg(long)]
    pub model: PathBuf,
    /// Left view (its top-left `size` square is used).
    #[arg(long)]
    pub left: PathBuf,
    /// Right view.
    #[arg(long)]
    pub right: PathBuf,
    /// Side of the square crop.
    #[arg(long, default_value_t = 512)]
    pub size: usize,
}

/// Runs a developer subcommand and prints one JSON document.
pub fn run(cmd: &Dev, ort_lib: Option<&Path>, threads: usize) -> Result<()> {
    let v = match cmd {
        Dev::Mosaic(a) => mosaic(a)?,
        Dev::Diff(a) => diff(a)?,
        Dev::Receptive(a) => receptive(a, ort_lib, threads)?,
    };
    println!("{}", serde_json::to_string_pretty(&v).unwrap_or_default());
    Ok(())
}

fn mirror(i: usize, n: usize) -> usize {
    let p = i % (2 * n);
    if p < n {
        p
    } else {
        2 * n - 1 - p
    }
}

fn mosaic(a: &MosaicArgs) -> Result<serde_json::Value> {
    let mut outs = Vec::new();
    for (src, tag) in [(&a.left, "LEFT"), (&a.right, "RIGHT")] {
        let mut s = Source::open(src)?;
        let p = s.rows(0, s.height)?;
        let name = format!(
            "{}_{tag}_RGB.tif",
            a.out
                .file_name()
                .map(|n| n.to_string_lossy())
                .unwrap_or_default()
        );
        let path = a.out.with_file_name(name);
        let px = |x: usize, y: usize| -> u8 {
            let (sx, sy) = (mirror(x, p.width), mirror(y, p.height));
            (p.data[sy * p.width + sx].clamp(0.0, 1.0) * 255.0).round() as u8
        };
        if a.striped {
            let mut w = StripWriter::create(&path, a.size, a.size, SampleType::U8, None, None)?;
            let mut row = vec![0u8; a.size];
            for y in 0..a.size {
                for (x, v) in row.iter_mut().enumerate() {
                    *v = px(x, y);
                }
                w.push_u8(&row)?;
            }
            w.finish()?;
        } else {
            let t = a.tile;
            let mut w =
                TileWriter::create(&path, a.size, a.size, (t, t), SampleType::U8, None, None)?;
            let mut piece = Vec::with_capacity(t * t);
            for y0 in (0..a.size).step_by(t) {
                for x0 in (0..a.size).step_by(t) {
                    let (tw, th) = (t.min(a.size - x0), t.min(a.size - y0));
                    piece.clear();
                    for y in y0..y0 + th {
                        piece.extend((x0..x0 + tw).map(|x| px(x, y)));
                    }
                    w.put_u8(x0, y0, tw, th, &piece)?;
                }
            }
            w.finish()?;
        }
        outs.push(path);
    }
    Ok(json!({ "left": outs[0], "right": outs[1], "size": a.size }))
}

fn diff(a: &DiffArgs) -> Result<serde_json::Value> {
    let mut x = Source::open(&a.a)?;
    let mut y = Source::open(&a.b)?;
    if (x.width, x.height) != (y.width, y.height) {
        return Err(Error::Mismatch(
            "the two disparity maps differ in size".into(),
        ));
    }
    let (w, h, b) = (x.width, x.height, a.border);
    let (mut max, mut sum, mut n, mut over1) = (0.0f64, 0.0f64, 0u64, 0u64);
    let (mut bitwise, mut skipped) = (0u64, 0u64);
    let mut yy = b;
    while yy.saturating_add(b) < h {
        let y1 = (yy + 256).min(h - b);
        let (p, q) = (x.rows(yy, y1)?, y.rows(yy, y1)?);
        for r in 0..y1 - yy {
            for c in b..w.saturating_sub(b) {
                let (u, v) = (p.data[r * w + c], q.data[r * w + c]);
                bitwise += u64::from(u.to_bits() != v.to_bits());
                // a ground-truth map marks holes with NaN as well as the -999 marker
                if !(usable(u) && usable(v)) {
                    skipped += 1;
                    continue;
                }
                let d = f64::from((u - v).abs());
                max = max.max(d);
                sum += d;
                n += 1;
                over1 += u64::from(d > 1.0);
            }
        }
        yy = y1;
    }
    Ok(json!({
        "pixels": n,
        "skipped_invalid": skipped,
        "bitwise_differences": bitwise,
        "max_abs_diff": max,
        "mean_abs_diff": if n > 0 { sum / n as f64 } else { f64::NAN },
        "fraction_over_1px": if n > 0 { over1 as f64 / n as f64 } else { f64::NAN },
    }))
}

fn receptive(
    a: &ReceptiveArgs,
    ort_lib: Option<&Path>,
    threads: usize,
) -> Result<serde_json::Value> {
    let lib = ort::locate(ort_lib)?;
    let env = ort::init(&lib)?;
    let mut engine = Engine::load(&env, &a.model, threads)?;
    let crop = |p: &Path| -> Result<Plane> {
        let mut s = Source::open(p)?;
        let n = a.size.min(s.width).min(s.height);
        Ok(s.rows(0, n)?.crop(0, 0, n, n))
    };
    let (l, r) = (crop(&a.left)?, crop(&a.right)?);
    let n = l.width;
    let (d0, _) = engine.run(&l, &r)?;
    let c = n / 2;
    let mut l2 = l.clone();
    l2.data[c * n + c] = 1.0 - l2.data[c * n + c];
    let (d1, _) = engine.run(&l2, &r)?;
    let mut out = serde_json::Map::new();
    for thr in [1e-1f32, 1e-2, 1e-3, 1e-4] {
        let mut reach = 0usize;
        for (i, (u, v)) in d0.data.iter().zip(&d1.data).enumerate() {
            if (u - v).abs() > thr {
                let (x, y) = (i % n, i / n);
                reach = reach.max(x.abs_diff(c)).max(y.abs_diff(c));
            }
        }
        out.insert(format!("reach_px_over_{thr:e}"), json!(reach));
    }
    out.insert("size".into(), json!(n));
    Ok(serde_json::Value::Object(out))
}

#[cfg(test)]
mod tests {
    use super::*;
    use cbem_core::io::tiff::write_disparity_tiff;

    /// A ground-truth map with NaN holes and -999 markers: both are skipped, not averaged.
    #[test]
    fn diff_skips_nan_and_marker_pixels() {
        let dir = tempfile::tempdir().expect("temp dir");
        let (w, h) = (16, 8);
        let a = Plane::new(w, h, vec![1.0; w * h]);
        let mut d = vec![1.0; w * h];
        d[..w].fill(f32::NAN);
        d[w..2 * w].fill(INVALID);
        d[3 * w..4 * w].fill(3.0);
        let b = Plane::new(w, h, d);
        let (pa, pb) = (dir.path().join("a.tif"), dir.path().join("b.tif"));
        write_disparity_tiff(&pa, &a, None).expect("write a");
        write_disparity_tiff(&pb, &b, None).expect("write b");
        let args = DiffArgs {
            a: pa,
            b: pb,
            border: 0,
        };
        let r = diff(&args).expect("diff");
        assert_eq!(r["pixels"], 6 * w as u64);
        assert_eq!(r["skipped_invalid"], 2 * w as u64);
        assert_eq!(r["mean_abs_diff"], 2.0 / 6.0);
        assert_eq!(r["max_abs_diff"], 2.0);
    }

    const INVALID: f32 = cbem_core::contract::INVALID_DISP;
}
