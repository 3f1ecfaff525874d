//! `cbem bench`: timings that guide presets and kernels. Medians over repeated runs, measured in
//! one process so the figures can be compared side by side.

use crate::config::{ModelConfig, TrainConfig};
use crate::error::Result;
use crate::loss;
use crate::train::{build_model, named_vars, seeded_init, Adam};
use candle_core::{Device, Tensor};
use std::time::Instant;

/// Median of a list of seconds.
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        return f64::NAN;
    }
    v[v.len() / 2]
}

/// Peak resident memory of this process so far, in MiB (VmHWM), if the OS reports it.
pub fn peak_rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Timings of one training step of a preset.
#[derive(Debug, Clone, serde::Serialize)]
pub struct StepTiming {
    /// Preset name.
    pub preset: String,
    /// Crop side.
    pub crop: usize,
    /// Batch size.
    pub batch: usize,
    /// Median forward (model + loss) seconds.
    pub forward: f64,
    /// Median backward seconds.
    pub backward: f64,
    /// Median optimizer seconds.
    pub optim: f64,
    /// Median whole step seconds.
    pub step: f64,
}

/// Times `iters` training steps (after one warm-up) of a preset on random textured crops.
pub fn train_step(preset: &str, crop: usize, batch: usize, iters: usize) -> Result<StepTiming> {
    let mc = ModelConfig::preset(preset)?;
    let tc = TrainConfig::preset(preset)?;
    let (vm, model) = build_model(&mc)?;
    seeded_init(&vm, 0)?;
    let mut adam = Adam::new(named_vars(&vm))?;
    let dev = Device::Cpu;
    let l = Tensor::rand(0f32, 1., (batch, 1, crop, crop), &dev)?;
    let r = Tensor::rand(0f32, 1., (batch, 1, crop, crop), &dev)?;
    let (mut f, mut b, mut o, mut s) = (vec![], vec![], vec![], vec![]);
    for i in 0..=iters {
        let t0 = Instant::now();
        let out = model.forward(&l, &r)?;
        let parts = loss::unsupervised(&l, &r, &out.disp, &tc.loss, mc.dmax)?;
        let t1 = Instant::now();
        let grads = parts.total.backward()?;
        let t2 = Instant::now();
        adam.step(&grads, 1e-4)?;
        let t3 = Instant::now();
        if i > 0 {
            f.push((t1 - t0).as_secs_f64());
            b.push((t2 - t1).as_secs_f64());
            o.push((t3 - t2).as_secs_f64());
            s.push((t3 - t0).as_secs_f64());
        }
    }
    Ok(StepTiming {
        preset: preset.into(),
        crop,
        batch,
        forward: median(f),
        backward: median(b),
        optim: median(o),
        step: median(s),
    })
}

/// Median seconds and peak memory of candle inference of a preset on one `side`x`side` pair.
pub fn inference(preset: &str, side: usize, iters: usize) -> Result<(f64, Option<f64>)> {
    let mc = ModelConfig::preset(preset)?;
    let (vm, model) = build_model(&mc)?;
    seeded_init(&vm, 0)?;
    let dev = Device::Cpu;
    let l = Tensor::rand(0f32, 1., (1, 1, side, side), &dev)?;
    let r = Tensor::rand(0f32, 1., (1, 1, side, side), &dev)?;
    let mut t = vec![];
    for _ in 0..iters.max(1) {
        let t0 = Instant::now();
        let out = model.forward(&l, &r)?;
        let _ = out.disp.flatten_all()?.to_vec1::<f32>()?;
        t.push(t0.elapsed().as_secs_f64());
    }
    Ok((median(t), peak_rss_mib()))
}
