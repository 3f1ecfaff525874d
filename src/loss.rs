//! Unsupervised losses (SPEC §4): appearance (SSIM + L1), census and edge-aware smoothness.
//! Images are [B, 1, H, W] intensities in [0, 1]; disparities [B, 1, H, W] in pixels.

use crate::config::LossConfig;
use crate::ops;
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

/// Edge-aware smoothness |dx d| exp(-a |dx I|) + |dy d| exp(-a |dy I|), with d divided by
/// `scale` (dmax) instead of its mean, which would break on signed disparity.
pub fn smoothness(disp: &Tensor, img: &Tensor, scale: f32, edge_alpha: f32) -> Result<Tensor> {
    let d = (disp / scale as f64)?;
    let (_, _, h, w) = d.dims4()?;
    let ddx = (d.narrow(3, 1, w - 1)? - d.narrow(3, 0, w - 1)?)?.abs()?;
    let ddy = (d.narrow(2, 1, h - 1)? - d.narrow(2, 0, h - 1)?)?.abs()?;
    let idx = (img.narrow(3, 1, w - 1)? - img.narrow(3, 0, w - 1)?)?
        .abs()?
        .mean_keepdim(1)?;
    let idy = (img.narrow(2, 1, h - 1)? - img.narrow(2, 0, h - 1)?)?
        .abs()?
        .mean_keepdim(1)?;
    let wx = (idx * (-edge_alpha as f64))?.exp()?;
    let wy = (idy * (-edge_alpha as f64))?.exp()?;
    (ddx * wx)?.mean_all()? + (ddy * wy)?.mean_all()?
}

/// The parts of the unsupervised loss for one output, for logging.
#[derive(Debug, Clone)]
pub struct LossParts {
    /// Weighted total (differentiable).
    pub total: Tensor,
    /// Appearance term value (mean over pyramid levels).
    pub appearance: f32,
    /// Smoothness term value.
    pub smoothness: f32,
}

/// Area downsampling of [B, C, H, W] by an integer factor (H, W multiples of it).
pub fn area_down(x: &Tensor, f: usize) -> Result<Tensor> {
    if f == 1 {
        return Ok(x.clone());
    }
    x.avg_pool2d(f)
}

/// Unsupervised loss of a left disparity given the pair. The appearance of the right view warped
/// by the disparity is compared with the left over pixels whose match lies inside the right
/// image, on an image pyramid (full resolution and each factor in `levels`, with the disparity
/// area-downsampled and divided by the factor): a coarse level keeps the loss informative when
/// the disparity is several pixels off, where full-resolution photometry is flat. Plus
/// edge-aware smoothness at full resolution. H and W must be multiples of the largest level.
pub fn unsupervised(
    left: &Tensor,
    right: &Tensor,
    disp: &Tensor,
    cfg: &LossConfig,
    dmax: f32,
) -> Result<LossParts> {
    // Compare radiometrically matched views: the two satellite images differ in gain and offset,
    // which plain L1 would count as error at the true disparity.
    let left = &((ops::standardize(left)? * 0.2)? + 0.5)?;
    let right = &((ops::standardize(right)? * 0.2)? + 0.5)?;
    let mut ap_total: Option<Tensor> = None;
    let (_, _, h, w) = disp.dims4()?;
    let mut n = 0usize;
    for &f in &[1usize, 2, 4, 8] {
        if h % f != 0 || w % f != 0 || h / f < 4 || w / f < 4 {
            continue;
        }
        let (l, r) = (area_down(left, f)?, area_down(right, f)?);
        let d = (area_down(disp, f)? / f as f64)?;
        let (warped, inside) = ops::warp_x(&r, &d)?;
        let ap = appearance(&l, &warped, cfg.alpha)?.mean_keepdim(1)?;
        let ap = masked_mean(&ap, &inside)?;
        ap_total = Some(match ap_total {
            None => ap,
            Some(t) => (t + ap)?,
        });
        n += 1;
    }
    let ap = (ap_total
        .ok_or_else(|| candle_core::Error::Msg("image too small for the loss".into()))?
        / n as f64)?;
    let sm = smoothness(disp, left, dmax, cfg.edge_alpha)?;
    let total = ((&ap * cfg.w_ap as f64)? + (&sm * cfg.w_sm as f64)?)?;
    Ok(LossParts {
        appearance: ap.to_scalar::<f32>()?,
        smoothness: sm.to_scalar::<f32>()?,
        total,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn textured(w: usize, h: usize, phase: f32) -> Vec<f32> {
        (0..h * w)
            .map(|i| {
                let (x, y) = ((i % w) as f32 + phase, (i / w) as f32);
                0.5 + 0.25 * (0.9 * x).sin() * (0.4 * y).cos() + 0.2 * (0.23 * x + 0.61 * y).sin()
            })
            .collect()
    }

    #[test]
    fn dssim_is_zero_for_identical_images_and_grows_with_misalignment() {
        let dev = Device::Cpu;
        let a = Tensor::from_vec(textured(32, 16, 0.0), (1, 1, 16, 32), &dev).unwrap();
        let b = Tensor::from_vec(textured(32, 16, 1.5), (1, 1, 16, 32), &dev).unwrap();
        let same = dssim(&a, &a)
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(same < 1e-5, "{same}");
        let diff = dssim(&a, &b)
            .unwrap()
            .mean_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(diff > 0.05, "{diff}");
    }

    #[test]
    fn appearance_loss_is_lowest_at_the_true_disparity() {
        let dev = Device::Cpu;
        let (w, h) = (48, 16);
        // right(x) = f(x + 3), left(x) = f(x) = right(x - 3): true disparity +3
        let left = Tensor::from_vec(textured(w, h, 0.0), (1, 1, h, w), &dev).unwrap();
        let right = Tensor::from_vec(textured(w, h, 3.0), (1, 1, h, w), &dev).unwrap();
        let cfg = LossConfig {
            w_sm: 0.0,
            ..Default::default()
        };
        let at = |d: f32| {
            let disp = Tensor::full(d, (1, 1, h, w), &dev).unwrap();
            unsupervised(&left, &right, &disp, &cfg, 32.0)
                .unwrap()
                .appearance
        };
        let best = at(3.0);
        assert!(best < 1e-3, "{best}");
        for d in [0.0, 1.0, 2.0, 4.0, 6.0, -3.0] {
            assert!(at(d) > best + 0.01, "d={d}: {} vs {best}", at(d));
        }
        assert!(at(2.0) < at(0.0), "misalignment must grow the loss");
    }

    #[test]
    fn smoothness_is_zero_for_constant_disparity_of_either_sign() {
        let dev = Device::Cpu;
        let img = Tensor::from_vec(textured(16, 8, 0.0), (1, 1, 8, 16), &dev).unwrap();
        for d in [-5.0f32, 7.0] {
            let disp = Tensor::full(d, (1, 1, 8, 16), &dev).unwrap();
            let s = smoothness(&disp, &img, 32.0, 10.0)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(s.abs() < 1e-7);
        }
    }

    #[test]
    fn dssim_gradient_matches_finite_difference() {
        let dev = Device::Cpu;
        let a: Vec<f32> = textured(8, 6, 0.0);
        let b: Vec<f32> = textured(8, 6, 0.7);
        let at = Tensor::from_vec(a.clone(), (1, 1, 6, 8), &dev)
            .unwrap()
            .to_dtype(candle_core::DType::F64)
            .unwrap();
        let bv = Var::from_tensor(
            &Tensor::from_vec(b.clone(), (1, 1, 6, 8), &dev)
                .unwrap()
                .to_dtype(candle_core::DType::F64)
                .unwrap(),
        )
        .unwrap();
        let loss = dssim(&at, bv.as_tensor()).unwrap().sum_all().unwrap();
        let g = loss.backward().unwrap();
        let grad: Vec<f64> = g
            .get(&bv)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let eval = |v: &[f64]| {
            let t = Tensor::from_vec(v.to_vec(), (1, 1, 6, 8), &dev).unwrap();
            dssim(&at, &t)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        let base: Vec<f64> = b.iter().map(|&v| v as f64).collect();
        for i in [0usize, 9, 20, 47] {
            let eps = 1e-6;
            let mut p = base.clone();
            p[i] += eps;
            let mut m = base.clone();
            m[i] -= eps;
            let fd = (eval(&p) - eval(&m)) / (2.0 * eps);
            assert!(
                (fd - grad[i]).abs() < 1e-6 * (1.0 + fd.abs()),
                "i={i}: fd {fd} vs {}",
                grad[i]
            );
        }
    }
}
