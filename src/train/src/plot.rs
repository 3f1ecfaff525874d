//! A dependency-free PNG plot of the training curves (no text rendering: the legend is fixed and
//! documented). Left panel: training loss (grey, raw; blue, moving average) and validation loss
//! (red dots), on a log scale. Right panel: validation EPE (green) when ground truth exists.

use crate::error::{Error, Result};
use cbem_core::io::write_png_rgb;
use std::path::Path;

const W: usize = 900;
const H: usize = 360;

struct Canvas {
    px: Vec<u8>,
}

impl Canvas {
    fn new() -> Self {
        Canvas {
            px: vec![255; W * H * 3],
        }
    }
    fn set(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < W && (y as usize) < H {
            let i = (y as usize * W + x as usize) * 3;
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }
    fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: [u8; 3]) {
        let n = ((x1 - x0).abs().max((y1 - y0).abs()) as usize).max(1);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            self.set((x0 + t * (x1 - x0)) as i64, (y0 + t * (y1 - y0)) as i64, c);
        }
    }
    fn dot(&mut self, (x, y): (f64, f64), c: [u8; 3]) {
        for dy in -2..=2 {
            for dx in -2..=2 {
                self.set(x as i64 + dx, y as i64 + dy, c);
            }
        }
    }
}

/// A panel: pixel box and data ranges.
struct Panel {
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
    xmax: f64,
    vmin: f64,
    vmax: f64,
    log: bool,
}

impl Panel {
    fn map(&self, x: f64, v: f64) -> (f64, f64) {
        let (a, b, v) = if self.log {
            (
                self.vmin.max(1e-9).ln(),
                self.vmax.max(1e-9).ln(),
                v.max(1e-9).ln(),
            )
        } else {
            (self.vmin, self.vmax, v)
        };
        let t = if b > a { (v - a) / (b - a) } else { 0.5 };
        (
            self.x0 + (x / self.xmax.max(1.0)) * (self.x1 - self.x0),
            self.y1 - t * (self.y1 - self.y0),
        )
    }
    fn frame(&self, c: &mut Canvas) {
        let k = [0, 0, 0];
        c.line((self.x0, self.y0), (self.x0, self.y1), k);
        c.line((self.x0, self.y1), (self.x1, self.y1), k);
        for i in 1..5 {
            let y = self.y0 + (self.y1 - self.y0) * i as f64 / 5.0;
            let mut x = self.x0;
            while x < self.x1 {
                c.set(x as i64, y as i64, [210, 210, 210]);
                x += 4.0;
            }
        }
    }
}

fn range(v: &[f64]) -> (f64, f64) {
    let lo = v.iter().cloned().fold(f64::INFINITY, f64::min);
    let hi = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    (lo, hi)
}

/// Reads a training log (JSONL) and writes the curves to a PNG, atomically.
pub fn plot_log(log: &Path, png: &Path) -> Result<()> {
    let text = std::fs::read_to_string(log).map_err(|e| Error::io(log, e))?;
    let mut train = Vec::new();
    let mut val = Vec::new();
    let mut epe = Vec::new();
    for line in text.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        let step = v["step"].as_f64().unwrap_or(0.0);
        match v["kind"].as_str() {
            Some("train") => train.push((step, v["loss"].as_f64().unwrap_or(f64::NAN))),
            Some("val") => {
                val.push((step, v["loss"].as_f64().unwrap_or(f64::NAN)));
                if let Some(e) = v["epe"].as_f64() {
                    epe.push((step, e));
                }
            }
            _ => {}
        }
    }
    let mut c = Canvas::new();
    let xmax = train.iter().chain(&val).map(|p| p.0).fold(1.0, f64::max);
    let losses: Vec<f64> = train
        .iter()
        .chain(&val)
        .map(|p| p.1)
        .filter(|v| v.is_finite())
        .collect();
    if !losses.is_empty() {
        let (lo, hi) = range(&losses);
        let p = Panel {
            x0: 40.0,
            x1: 440.0,
            y0: 20.0,
            y1: 330.0,
            xmax,
            vmin: lo,
            vmax: hi,
            log: true,
        };
        p.frame(&mut c);
        for w in train.windows(2) {
            c.line(
                p.map(w[0].0, w[0].1),
                p.map(w[1].0, w[1].1),
                [190, 190, 190],
            );
        }
        let k = 20usize;
        let avg: Vec<(f64, f64)> = (0..train.len())
            .map(|i| {
                let a = i.saturating_sub(k - 1);
                let s: f64 = train[a..=i].iter().map(|p| p.1).sum();
                (train[i].0, s / (i - a + 1) as f64)
            })
            .collect();
        for w in avg.windows(2) {
            c.line(p.map(w[0].0, w[0].1), p.map(w[1].0, w[1].1), [30, 80, 200]);
        }
        for &(s, v) in &val {
            c.dot(p.map(s, v), [210, 30, 30]);
        }
    }
    if !epe.is_empty() {
        let vals: Vec<f64> = epe.iter().map(|p| p.1).collect();
        let (_, hi) = range(&vals);
        let p = Panel {
            x0: 480.0,
            x1: 880.0,
            y0: 20.0,
            y1: 330.0,
            xmax,
            vmin: 0.0,
            vmax: hi * 1.1,
            log: false,
        };
        p.frame(&mut c);
        for w in epe.windows(2) {
            c.line(p.map(w[0].0, w[0].1), p.map(w[1].0, w[1].1), [20, 150, 60]);
        }
        for &(s, v) in &epe {
            c.dot(p.map(s, v), [20, 150, 60]);
        }
    }
    Ok(write_png_rgb(png, W, H, &c.px)?)
}
