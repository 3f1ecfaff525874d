//! The appearance term (docs/DESIGN.md §4): SSIM as in monodepth2 plus L1, and masked means.

use candle_core::{Result, Tensor};

/// Reflection padding by one pixel on H and W (monodepth2's SSIM padding).
fn reflect_pad1(x: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let x = Tensor::cat(&[&x.narrow(3, 1, 1)?, x, &x.narrow(3, w - 2, 1)?], 3)?;
    Tensor::cat(&[&x.narrow(2, 1, 1)?, &x, &x.narrow(2, h - 2, 1)?], 2)
}

/// 3x3 mean filter, stride 1, reflection padding (sum of shifted views keeps it differentiable;
/// candle's avg_pool2d has no backward for stride 1).
fn mean3(x: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let p = reflect_pad1(x)?;
    let mut acc: Option<Tensor> = None;
    for dy in 0..3 {
        let row = p.narrow(2, dy, h)?;
        for dx in 0..3 {
            let v = row.narrow(3, dx, w)?;
            acc = Some(match acc {
                None => v,
                Some(a) => (a + v)?,
            });
        }
    }
    acc.expect("nine taps") / 9.0
}

/// Per-pixel (1 - SSIM) / 2, clamped to [0, 1], with C1 = 0.01^2, C2 = 0.03^2.
pub fn dssim(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    const C1: f64 = 0.01 * 0.01;
    const C2: f64 = 0.03 * 0.03;
    let mx = mean3(x)?;
    let my = mean3(y)?;
    let sx = (mean3(&x.sqr()?)? - mx.sqr()?)?;
    let sy = (mean3(&y.sqr()?)? - my.sqr()?)?;
    let sxy = (mean3(&(x * y)?)? - (&mx * &my)?)?;
    let num = ((((&mx * &my)? * 2.0)? + C1)? * ((sxy * 2.0)? + C2)?)?;
    let den = (((mx.sqr()? + my.sqr()?)? + C1)? * ((sx + sy)? + C2)?)?;
    ((1.0 - (num / den)?)? / 2.0)?.clamp(0f32, 1f32)
}

/// Per-pixel appearance error alpha (1 - SSIM)/2 + (1 - alpha) |x - y|.
pub fn appearance(x: &Tensor, y: &Tensor, alpha: f32) -> Result<Tensor> {
    let s = dssim(x, y)?;
    let l1 = (x - y)?.abs()?;
    (s * alpha as f64)? + (l1 * (1.0 - alpha) as f64)?
}

/// Mean of `v` over pixels where `mask` is 1 (both [B, 1, H, W]); 0 when the mask is empty.
pub fn masked_mean(v: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let num = (v * mask)?.sum_all()?;
    let den = (mask.sum_all()? + 1e-6)?;
    num / den
}
