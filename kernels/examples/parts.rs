//! Per-op timings at the benchmark shapes (ours only), to see where fwd+bwd time goes.
use candle_core::{Device, Result, Tensor};
use cbem_kernels::{conv2d, conv_transpose2d, Conv2dParams, ConvTranspose2dParams};
use std::time::Instant;

fn t(name: &str, mut f: impl FnMut() -> Result<()>) -> Result<()> {
    f()?;
    let mut v = Vec::new();
    for _ in 0..5 {
        let a = Instant::now();
        f()?;
        v.push(a.elapsed().as_secs_f64() * 1e3);
    }
    v.sort_by(|a, b| a.total_cmp(b));
    println!("{name:30} min {:7.1} ms  median {:7.1} ms", v[0], v[2]);
    Ok(())
}

fn main() -> Result<()> {
    let dev = Device::Cpu;
    let x = Tensor::randn(0f32, 1., (2, 32, 256, 256), &dev)?;
    let w = Tensor::randn(0f32, 1., (32, 32, 3, 3), &dev)?;
    let p = Conv2dParams::new(1, 1);
    t("fwd", || conv2d(&x, &w, None, p).map(|_| ()))?;
    t("data (conv_transpose2d)", || {
        conv_transpose2d(&x, &w, None, ConvTranspose2dParams::new(1, 1, 0)).map(|_| ())
    })?;
    let wv = candle_core::Var::from_tensor(&w)?;
    t("weight grad (via backward)", || {
        let y = conv2d(&x, wv.as_tensor(), None, p)?;
        let g = y.sum_all()?.backward()?;
        g.get(&wv)
            .map(|_| ())
            .ok_or_else(|| candle_core::Error::Msg("no grad".into()))
    })?;
    t("fwd only (same)", || {
        conv2d(&x, wv.as_tensor(), None, p).map(|_| ())
    })?;
    t("sqr+mean", || x.sqr()?.mean_all().map(|_| ()))?;
    t("relu", || x.relu().map(|_| ()))?;
    let tgt = (&x * 0.5)?;
    t("sub sqr mean", || {
        (&x - &tgt)?.sqr()?.mean_all().map(|_| ())
    })?;
    t("zeros_like+add", || x.zeros_like()?.add(&x).map(|_| ()))?;
    Ok(())
}
