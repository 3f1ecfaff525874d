//! `cbem bench`: timings that guide presets and kernels. Medians over repeated runs, measured in
//! one process so the figures can be compared side by side.

use crate::config::TrainConfig;
use crate::core_training::{build_model, forward_loss};
use crate::error::Result;
use crate::optim::{Adam, AdamConfig};
use candle_core::{Device, Tensor};
use candle_nn::Optimizer;
use cbem_nn::config::ModelConfig;
use cbem_nn::init::{named_vars, seeded_init};
use std::time::Instant;

pub use cbem_core::metrics::median;
pub use cbem_core::sys::peak_rss_mib;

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
    let mut adam = Adam::named(
        named_vars(&vm),
        AdamConfig {
            lr: 1e-4,
            ..AdamConfig::default()
        },
    )?;
    let dev = Device::Cpu;
    let l = Tensor::rand(0f32, 1., (batch, 1, crop, crop), &dev)?;
    let r = Tensor::rand(0f32, 1., (batch, 1, crop, crop), &dev)?;
    let (mut f, mut b, mut o, mut s) = (vec![], vec![], vec![], vec![]);
    for i in 0..=iters {
        let t0 = Instant::now();
        let (_, parts) = forward_loss(&model, &l, &r, &tc.loss)?;
        let t1 = Instant::now();
        let grads = parts.total.backward()?;
        let t2 = Instant::now();
        adam.step(&grads)?;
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

/// One row of the per-layer table: a convolution of the model at its real shape.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LayerTiming {
    /// Layer path in the model.
    pub layer: String,
    /// Input shape.
    pub input: Vec<usize>,
    /// Weight shape.
    pub weight: Vec<usize>,
    /// Stride.
    pub stride: usize,
    /// GFLOP of the forward pass.
    pub gflop: f64,
    /// Median forward ms, project kernels.
    pub fwd_ms: f64,
    /// Median forward + backward ms, project kernels.
    pub fwd_bwd_ms: f64,
    /// Median forward ms, candle's built-in path.
    pub candle_fwd_ms: f64,
    /// Median forward + backward ms, candle's built-in path.
    pub candle_fwd_bwd_ms: f64,
}

fn time_ms(iters: usize, mut f: impl FnMut() -> candle_core::Result<()>) -> Result<f64> {
    f()?;
    let mut t = Vec::new();
    for _ in 0..iters.max(1) {
        let a = Instant::now();
        f()?;
        t.push(a.elapsed().as_secs_f64() * 1e3);
    }
    Ok(median(t))
}

/// Times every distinct convolution shape of a preset's stage-1 network at a training crop and
/// batch, with the project's kernels and with candle's built-in path side by side.
pub fn layer_table(
    preset: &str,
    crop: usize,
    batch: usize,
    iters: usize,
) -> Result<Vec<LayerTiming>> {
    use candle_core::Var;
    use cbem_nn::ops;
    let mc = ModelConfig::preset(preset)?;
    let c = mc.feat_channels;
    let mut shapes: Vec<(String, Vec<usize>, Vec<usize>, usize)> = Vec::new();
    let mut cin = 1;
    for (i, &co) in c.iter().enumerate() {
        let s_in = crop >> i;
        shapes.push((
            format!("feat.enc{i}.down"),
            vec![batch, cin, s_in, s_in],
            vec![co, cin, 3, 3],
            2,
        ));
        shapes.push((
            format!("feat.enc{i}.conv"),
            vec![batch, co, s_in / 2, s_in / 2],
            vec![co, co, 3, 3],
            1,
        ));
        cin = co;
    }
    let s8 = crop / 8;
    let d = mc.stage1_hypotheses();
    let vol = mc.groups + 2 * mc.concat_channels;
    let a = mc.agg_channels;
    shapes.push((
        "agg1.stem0".into(),
        vec![batch, vol, d, s8, s8],
        vec![a, vol, 3, 3, 3],
        1,
    ));
    shapes.push((
        "agg1.stem1 (and res, head0)".into(),
        vec![batch, a, d, s8, s8],
        vec![a, a, 3, 3, 3],
        1,
    ));
    let dev = Device::Cpu;
    let mut rows = Vec::new();
    for (layer, xs, ws, stride) in shapes {
        let x = Var::from_tensor(&Tensor::randn(0f32, 1., xs.clone(), &dev)?)?;
        let w = Var::from_tensor(&Tensor::randn(0f32, 0.1, ws.clone(), &dev)?)?;
        let three_d = xs.len() == 5;
        let ours = |x: &Tensor, w: &Tensor| -> candle_core::Result<Tensor> {
            if three_d {
                ops::conv3d(x, w, None, stride, 1)
            } else {
                cbem_kernels::conv2d(x, w, None, cbem_kernels::Conv2dParams::new(stride, 1))
            }
        };
        let theirs = |x: &Tensor, w: &Tensor| -> candle_core::Result<Tensor> {
            if three_d {
                ops::conv3d_stacked(x, w, 1)
            } else {
                x.conv2d(w, 1, stride, 1, 1)
            }
        };
        let y = ours(x.as_tensor(), w.as_tensor())?;
        let macs: usize = y.elem_count() * ws[1..].iter().product::<usize>();
        let fwd_ms = time_ms(iters, || ours(x.as_tensor(), w.as_tensor()).map(|_| ()))?;
        let fwd_bwd_ms = time_ms(iters, || {
            ours(x.as_tensor(), w.as_tensor())?
                .sum_all()?
                .backward()
                .map(|_| ())
        })?;
        let candle_fwd_ms = time_ms(iters, || theirs(x.as_tensor(), w.as_tensor()).map(|_| ()))?;
        let candle_fwd_bwd_ms = time_ms(iters, || {
            theirs(x.as_tensor(), w.as_tensor())?
                .sum_all()?
                .backward()
                .map(|_| ())
        })?;
        rows.push(LayerTiming {
            layer,
            input: xs,
            weight: ws,
            stride,
            gflop: 2.0 * macs as f64 / 1e9,
            fwd_ms,
            fwd_bwd_ms,
            candle_fwd_ms,
            candle_fwd_bwd_ms,
        });
    }
    Ok(rows)
}
