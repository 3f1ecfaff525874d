//! Hidden developer commands (`cbem-run dev ...`) that produce the figures the runner's design
//! rests on: large synthetic scenes for memory and speed, tiled-vs-whole agreement, and the
//! model's empirical receptive field that the default margin is derived from.

use crate::error::{Error, Result};
use crate::ort::{self, Conv3dKernel, Engine};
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
    /// onnxruntime's profile of the core graph on one window: time per operator type in the
    /// last of several runs (docs/DESIGN.md §8).
    Profile(ProfileArgs),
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

/// A model and the top-left square window of a pair, for the commands that run one window.
#[derive(Debug, Args)]
pub struct WindowArgs {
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

impl WindowArgs {
    /// The two views' top-left squares (smaller if a view is).
    fn views(&self) -> Result<(Plane, Plane)> {
        Ok((
            square(&self.left, self.size)?,
            square(&self.right, self.size)?,
        ))
    }
}

/// Arguments of `dev receptive`.
#[derive(Debug, Args)]
pub struct ReceptiveArgs {
    /// The model and window.
    #[command(flatten)]
    pub window: WindowArgs,
}

/// Arguments of `dev profile`.
#[derive(Debug, Args)]
pub struct ProfileArgs {
    /// The model and window.
    #[command(flatten)]
    pub window: WindowArgs,
    /// Runs of the core graph; the profile is that of the last (the first ones warm up).
    #[arg(long, default_value_t = 2)]
    pub runs: usize,
    /// Keep onnxruntime's trace (Chrome trace JSON) at this path; otherwise it is deleted.
    #[arg(long)]
    pub trace: Option<PathBuf>,
}

/// Runs a developer subcommand and prints one JSON document.
pub fn run(cmd: &Dev, ort_lib: Option<&Path>, threads: usize, conv: Conv3dKernel) -> Result<()> {
    let v = match cmd {
        Dev::Mosaic(a) => mosaic(a)?,
        Dev::Diff(a) => diff(a)?,
        Dev::Receptive(a) => receptive(a, ort_lib, threads)?,
        Dev::Profile(a) => profile(a, ort_lib, threads, conv)?,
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
    let mut engine = Engine::load(&env, &a.window.model, threads)?;
    let (l, r) = a.window.views()?;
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

/// The top-left `size` square of a view (smaller if the view is).
fn square(p: &Path, size: usize) -> Result<Plane> {
    let mut s = Source::open(p)?;
    let n = size.min(s.width).min(s.height);
    Ok(s.rows(0, n)?.crop(0, 0, n, n))
}

fn profile(
    a: &ProfileArgs,
    ort_lib: Option<&Path>,
    threads: usize,
    conv: Conv3dKernel,
) -> Result<serde_json::Value> {
    if a.runs == 0 {
        return Err(Error::Mismatch("profile needs at least one run".into()));
    }
    let (l, r) = a.window.views()?;
    let lib = ort::locate(ort_lib)?;
    let env = ort::init(&lib)?;
    // onnxruntime appends a timestamp and .json to the prefix; the guard, dropped after the
    // engine (which may write the trace when dropped after a failed run), removes it
    let stem = format!("cbem-profile-{}-", std::process::id());
    let _guard = TraceCleanup(stem.clone());
    let prefix = std::env::temp_dir().join(format!("{stem}core"));
    let mut engine = Engine::load_profiled(&env, &a.window.model, threads, conv, &prefix)?;
    let mut walls = Vec::new();
    for _ in 0..a.runs {
        let t = std::time::Instant::now();
        engine.core(&l, &r, None)?;
        walls.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let file = engine.end_profiling()?;
    let text = std::fs::read_to_string(&file).map_err(|source| Error::Io { path: file, source })?;
    let events: Vec<serde_json::Value> = serde_json::from_str(&text)?;
    let mut v = last_run_by_op(&events);
    if let Some(keep) = &a.trace {
        cbem_core::fsutil::write_atomic(keep, text.as_bytes())?;
        v["trace"] = json!(keep);
    }
    v["size"] = json!(l.width);
    v["wall_ms"] = json!(walls);
    v["conv3d_nodes"] = json!(engine.conv3d_nodes());
    Ok(v)
}

/// Removes the temp directory's files whose names start with its stem.
struct TraceCleanup(String);

impl Drop for TraceCleanup {
    fn drop(&mut self) {
        let Ok(dir) = std::fs::read_dir(std::env::temp_dir()) else {
            return;
        };
        for e in dir.flatten() {
            if e.file_name().to_string_lossy().starts_with(&self.0) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

/// Sums the node kernel times of a trace's last `model_run`, per operator type, largest first.
fn last_run_by_op(events: &[serde_json::Value]) -> serde_json::Value {
    let num = |e: &serde_json::Value, k: &str| e[k].as_f64().unwrap_or(0.0);
    let run = events
        .iter()
        .filter(|e| e["cat"] == "Session" && e["name"] == "model_run")
        .max_by(|x, y| num(x, "ts").total_cmp(&num(y, "ts")));
    let (t0, t1) = run.map_or((0.0, f64::INFINITY), |e| {
        (num(e, "ts"), num(e, "ts") + num(e, "dur"))
    });
    let mut by: std::collections::BTreeMap<String, (f64, usize)> = Default::default();
    for e in events.iter().filter(|e| {
        e["cat"] == "Node"
            && e["name"]
                .as_str()
                .is_some_and(|n| n.ends_with("_kernel_time"))
            && (t0..=t1).contains(&num(e, "ts"))
    }) {
        let op = e["args"]["op_name"].as_str().unwrap_or("?").to_string();
        let s = by.entry(op).or_default();
        *s = (s.0 + num(e, "dur") / 1e3, s.1 + 1);
    }
    let total: f64 = by.values().map(|s| s.0).sum();
    let mut ops: Vec<_> = by.into_iter().collect();
    ops.sort_by(|x, y| y.1 .0.total_cmp(&x.1 .0));
    let ops: Vec<_> = ops
        .into_iter()
        .map(|(op, (ms, n))| json!({ "op": op, "ms": ms, "nodes": n, "share": ms / total.max(1e-9) }))
        .collect();
    json!({ "run_ms": run.map(|e| num(e, "dur") / 1e3), "nodes_ms": total, "by_op": ops })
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

    /// Only the last run's node kernel times count, grouped by operator type, largest first;
    /// fence events and the earlier (warm-up) run are left out.
    #[test]
    fn a_profile_sums_the_last_runs_kernel_times_per_operator() {
        let ev = |cat: &str, name: &str, ts: f64, dur: f64, op: &str| json!({ "cat": cat, "name": name, "ts": ts, "dur": dur, "args": { "op_name": op } });
        let events = vec![
            ev("Session", "model_run", 0.0, 100.0, ""),
            ev("Node", "a_kernel_time", 10.0, 9000.0, "Conv"),
            ev("Session", "model_run", 200.0, 100.0, ""),
            ev("Node", "a_kernel_time", 210.0, 3000.0, "Conv"),
            ev("Node", "b_kernel_time", 220.0, 2000.0, "Conv"),
            ev("Node", "b_fence_before", 221.0, 500.0, "Conv"),
            ev("Node", "c_kernel_time", 230.0, 4000.0, "Mul"),
        ];
        let v = last_run_by_op(&events);
        assert_eq!(v["run_ms"], 0.1);
        assert_eq!(v["nodes_ms"], 9.0);
        let ops = v["by_op"].as_array().unwrap();
        assert_eq!(ops[0]["op"], "Conv");
        assert_eq!(ops[0]["ms"], 5.0);
        assert_eq!(ops[0]["nodes"], 2);
        assert_eq!(ops[1]["op"], "Mul");
        assert_eq!(ops.len(), 2);
    }

    const INVALID: f32 = cbem_core::contract::INVALID_DISP;
}
