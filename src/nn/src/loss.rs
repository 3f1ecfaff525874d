//! Unsupervised losses (SPEC §4): appearance (SSIM + L1), census and edge-aware smoothness,
//! the forward-backward occlusion mask and the sum over the cascade's stages.
//! Images are [B, 1, H, W] intensities in [0, 1]; disparities [B, 1, H, W] in pixels.

use crate::config::LossConfig;
use crate::model::StageOutput;
use crate::ops;
use candle_core::{DType, Result, Tensor};

/// Half side of the census window (7x7).
pub const CENSUS_RADIUS: usize = 3;

/// UnFlow's soft ternary census transform of a grey image [B, 1, H, W] in [0, 255]:
/// t = (p - c) / sqrt(0.81 + (p - c)^2) for the 49 pixels p of the 7x7 window around c (zero
/// padding outside the image), [B, 49, H, W].
pub fn census_transform(grey: &Tensor) -> Result<Tensor> {
    let r = CENSUS_RADIUS;
    let k = 2 * r + 1;
    // all 49 differences p - c as one fixed convolution (+1 at the tap, -1 at the centre), which
    // runs on the fast conv kernels forward and backward instead of 49 shifted copies
    let mut w = vec![0f32; k * k * k * k];
    for t in 0..k * k {
        w[t * k * k + t] += 1.0;
        w[t * k * k + r * k + r] -= 1.0;
    }
    let w = Tensor::from_vec(w, (k * k, 1, k, k), grey.device())?.to_dtype(grey.dtype())?;
    let diff = ops::conv2d(grey, &w, None, 1, r)?;
    // conv zero padding gives p = 0 outside the image, as the shifted-copy definition
    diff.broadcast_div(&(diff.sqr()? + 0.81)?.sqrt()?)
}

/// Per-pixel census penalty between two grey images [B, 1, H, W] in [0, 255]: the soft Hamming
/// distance sum dt^2 / (0.1 + dt^2) over the window, through the Charbonnier
/// (x^2 + 0.001^2)^0.45. [B, 1, H, W].
pub fn census_penalty(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let dt = (census_transform(a)? - census_transform(b)?)?.sqr()?;
    let ham = (&dt / (&dt + 0.1)?)?.sum_keepdim(1)?;
    (ham.sqr()? + 1e-6)?.powf(0.45)
}

/// Pixels at least [`CENSUS_RADIUS`] from the image border and whose whole census window is
/// valid in `mask` (0/1, [B, 1, H, W], no gradient): min-pooling the mask over 7x7.
pub fn census_mask(mask: &Tensor) -> Result<Tensor> {
    let r = CENSUS_RADIUS;
    let k = 2 * r + 1;
    // the padding counts as valid here; the explicit border factor below removes the 3 px border
    let inv = (1.0 - mask.detach())?
        .pad_with_zeros(2, r, r)?
        .pad_with_zeros(3, r, r)?;
    let (_, _, h, w) = mask.dims4()?;
    let border = Tensor::ones((1, 1, h, w), mask.dtype(), mask.device())?
        .narrow(2, r, h - 2 * r)?
        .narrow(3, r, w - 2 * r)?
        .pad_with_zeros(2, r, r)?
        .pad_with_zeros(3, r, r)?;
    let eroded = (1.0 - inv.max_pool2d_with_stride((k, k), (1, 1))?)?;
    eroded.broadcast_mul(&border)
}

/// Census term of a left disparity: census of the left view against the right view warped by
/// the disparity, Charbonnier of the soft Hamming distance, averaged over `valid` pixels after
/// the census mask. Both views are standardised first (as the appearance term), which makes the
/// term invariant to a gain and offset of either view.
pub fn census_term(
    left: &Tensor,
    right: &Tensor,
    disp: &Tensor,
    valid: Option<&Tensor>,
) -> Result<Tensor> {
    let l = ((ops::standardize(left)? * (0.2 * 255.0))? + 0.5 * 255.0)?;
    let r = ((ops::standardize(right)? * (0.2 * 255.0))? + 0.5 * 255.0)?;
    let (warped, inside) = ops::warp_x(&r, disp)?;
    let inside = inside.to_dtype(left.dtype())?;
    // Only the in-image part is eroded to whole windows: eroding the occlusion mask as well
    // left almost no pixels early in training (a noisy mask has a hole in nearly every 7x7).
    let m = census_mask(&inside)?;
    let m = match valid {
        Some(v) => (m * v.detach())?,
        None => m,
    };
    masked_mean(&census_penalty(&l, &warped)?, &m)
}

/// Forward-backward consistency (SPEC §4): 1 where |d_l(x) - d_r(x - d_l(x))|^2 < tau and the
/// match lies inside the right image, else 0; no gradient. `d_r` is the right view's disparity
/// (from the network on the flipped, swapped pair, flipped back), both [B, 1, H, W].
pub fn occlusion_mask(d_l: &Tensor, d_r: &Tensor, tau: f32) -> Result<Tensor> {
    let d_l = d_l.detach();
    let (dr_at, inside) = ops::warp_x(&d_r.detach(), &d_l)?;
    let diff2 = (d_l - dr_at)?.sqr()?;
    diff2.lt(tau as f64)?.to_dtype(inside.dtype())?.mul(&inside)
}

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
    /// Census term value (0 when its weight is 0).
    pub census: f32,
    /// Fraction of pixels the occlusion mask keeps (1 without the mask).
    pub kept: f32,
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
    unsupervised_masked(left, right, disp, None, cfg, dmax)
}

/// [`unsupervised`] with an optional non-occlusion mask [B, 1, H, W] (0/1) restricting the
/// photometric terms, and the census term when `cfg.w_census` > 0. Without a mask and with no
/// census weight it computes exactly what [`unsupervised`] always did.
pub fn unsupervised_masked(
    left: &Tensor,
    right: &Tensor,
    disp: &Tensor,
    valid: Option<&Tensor>,
    cfg: &LossConfig,
    dmax: f32,
) -> Result<LossParts> {
    let raw_left = left;
    let raw_right = right;
    // Compare radiometrically matched views: the two satellite images differ in gain and offset,
    // which plain L1 would count as error at the true disparity.
    let left = &((ops::standardize(left)? * 0.2)? + 0.5)?;
    let right = &((ops::standardize(right)? * 0.2)? + 0.5)?;
    let mut ap_total: Option<Tensor> = None;
    let (_, _, h, w) = disp.dims4()?;
    let mut n = 0usize;
    for &f in &cfg.levels {
        if f == 0 || h % f != 0 || w % f != 0 || h / f < 4 || w / f < 4 {
            continue;
        }
        let (l, r) = (area_down(left, f)?, area_down(right, f)?);
        let d = (area_down(disp, f)? / f as f64)?;
        let (warped, inside) = ops::warp_x(&r, &d)?;
        let ap = appearance(&l, &warped, cfg.alpha)?.mean_keepdim(1)?;
        let mask = match valid {
            Some(v) => (inside * area_down(&v.detach(), f)?)?,
            None => inside,
        };
        let ap = masked_mean(&ap, &mask)?;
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
    let mut total = ((&ap * cfg.w_ap as f64)? + (&sm * cfg.w_sm as f64)?)?;
    let mut census = 0f32;
    if cfg.w_census > 0.0 {
        let c = census_term(raw_left, raw_right, disp, valid)?;
        census = c.to_scalar::<f32>()?;
        total = (total + (c * cfg.w_census as f64)?)?;
    }
    let kept = match valid {
        Some(v) => mask_fraction(v)?,
        None => 1.0,
    };
    Ok(LossParts {
        appearance: ap.to_scalar::<f32>()?,
        smoothness: sm.to_scalar::<f32>()?,
        census,
        kept,
        total,
    })
}

/// Weight of stage `i` of `n` (coarse to fine): the last `n` entries of `cfg.stage_weights`, 1
/// for a single stage or a missing entry.
fn stage_weight(cfg: &LossConfig, n: usize, i: usize) -> f32 {
    if n == 1 {
        return 1.0;
    }
    let wi = cfg.stage_weights.len().saturating_sub(n) + i;
    *cfg.stage_weights.get(wi).unwrap_or(&1.0)
}

/// The loss of every stage of the cascade, weighted by `cfg.stage_weights` (coarse to fine, the
/// last `stages.len()` entries; a single stage has weight 1 and is exactly [`unsupervised`]).
/// With `right_stages` (the right view's per-stage disparities, flipped back) each stage is
/// masked by forward-backward consistency with its `occ_tau`. Logged parts are those of the
/// finest stage.
pub fn cascade(
    left: &Tensor,
    right: &Tensor,
    stages: &[StageOutput],
    right_stages: Option<&[Tensor]>,
    cfg: &LossConfig,
    dmax: f32,
) -> Result<LossParts> {
    let n = stages.len();
    let mut total: Option<Tensor> = None;
    let mut last = None;
    for (i, st) in stages.iter().enumerate() {
        let tau_i = cfg.occ_tau.len().saturating_sub(n) + i;
        let mask = match right_stages {
            Some(r) => {
                let tau = *cfg.occ_tau.get(tau_i).unwrap_or(&1.0);
                Some(occlusion_mask(&st.disp, &r[i], tau)?)
            }
            None => None,
        };
        let parts = unsupervised_masked(left, right, &st.disp, mask.as_ref(), cfg, dmax)?;
        let term = if n == 1 {
            parts.total.clone()
        } else {
            (&parts.total * stage_weight(cfg, n, i) as f64)?
        };
        total = Some(match total {
            None => term,
            Some(t) => (t + term)?,
        });
        last = Some(parts);
    }
    let last = last.ok_or_else(|| candle_core::Error::Msg("no stage outputs".into()))?;
    Ok(LossParts {
        total: total.expect("at least one stage"),
        ..last
    })
}

/// Smooth L1 (Huber with delta 1) of `x`, elementwise: 0.5 x^2 below 1, |x| - 0.5 above.
pub fn smooth_l1(x: &Tensor) -> Result<Tensor> {
    let a = x.abs()?;
    let q = a.clamp(0f32, 1f32)?;
    // q (a - q/2) is 0.5 a^2 for a < 1 and a - 0.5 beyond: one expression, differentiable
    &q * (a - (&q * 0.5)?)?
}

/// The supervised loss of pretraining (the paper pretrains on SceneFlow): smooth L1 of every
/// stage's disparity against the ground truth over `valid` pixels (0/1), weighted per stage as
/// the unsupervised loss is.
pub fn supervised(
    stages: &[StageOutput],
    gt: &Tensor,
    valid: &Tensor,
    cfg: &LossConfig,
) -> Result<Tensor> {
    let n = stages.len();
    let mut total: Option<Tensor> = None;
    for (i, st) in stages.iter().enumerate() {
        let t = masked_mean(&smooth_l1(&(&st.disp - gt)?)?, valid)?;
        let t = (t * stage_weight(cfg, n, i) as f64)?;
        total = Some(match total {
            None => t,
            Some(a) => (a + t)?,
        });
    }
    total.ok_or_else(|| candle_core::Error::Msg("no stage outputs".into()))
}

/// Fraction of pixels a mask keeps (for logging).
pub fn mask_fraction(mask: &Tensor) -> Result<f32> {
    mask.to_dtype(DType::F32)?.mean_all()?.to_scalar::<f32>()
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
    fn smooth_l1_is_quadratic_then_linear_with_matching_gradient() {
        let dev = Device::Cpu;
        let x = candle_core::Var::new(&[-3f32, -0.5, 0.0, 0.4, 1.0, 2.5], &dev).unwrap();
        let y = smooth_l1(x.as_tensor()).unwrap();
        let v: Vec<f32> = y.to_vec1().unwrap();
        let want = [2.5f32, 0.125, 0.0, 0.08, 0.5, 2.0];
        for (a, b) in v.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{v:?}");
        }
        let g = y.sum_all().unwrap().backward().unwrap();
        let g: Vec<f32> = g.get(&x).unwrap().to_vec1().unwrap();
        // d/dx: sign(x) beyond 1, x inside
        let want = [-1f32, -0.5, 0.0, 0.4, 1.0, 1.0];
        for (a, b) in g.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{g:?}");
        }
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
        // 8 px: an integer shift at every pyramid level (1, 1/2, 1/4, 1/8), so the true
        // disparity reconstructs exactly away from the borders
        let (w, h) = (96, 32);
        // right(x) = f(x + 8), left(x) = f(x) = right(x - 8): true disparity +8
        let left = Tensor::from_vec(textured(w, h, 0.0), (1, 1, h, w), &dev).unwrap();
        let right = Tensor::from_vec(textured(w, h, 8.0), (1, 1, h, w), &dev).unwrap();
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
        let best = at(8.0);
        // only the SSIM windows touching the masked border see clamped samples
        assert!(best < 0.01, "{best}");
        for d in [0.0, 4.0, 6.0, 10.0, 12.0, -8.0] {
            assert!(at(d) > best + 0.02, "d={d}: {} vs {best}", at(d));
        }
        assert!(at(6.0) < at(2.0), "misalignment must grow the loss");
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

    fn shifted_pair(w: usize, h: usize, shift: f32) -> (Tensor, Tensor) {
        let dev = Device::Cpu;
        // right(x) = f(x + shift), left(x) = f(x) = right(x - shift)
        let l = Tensor::from_vec(textured(w, h, 0.0), (1, 1, h, w), &dev).unwrap();
        let r = Tensor::from_vec(textured(w, h, shift), (1, 1, h, w), &dev).unwrap();
        (l, r)
    }

    fn census_at(l: &Tensor, r: &Tensor, d: f32) -> f32 {
        let disp = Tensor::full(d, l.dims4().unwrap(), l.device()).unwrap();
        census_term(l, r, &disp, None)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    #[test]
    fn census_is_zero_at_the_true_disparity_and_grows_with_misalignment() {
        let (l, r) = shifted_pair(48, 24, 3.0);
        let best = census_at(&l, &r, 3.0);
        // the Charbonnier's floor (0 + 0.001^2)^0.45 = 0.002 is the "zero" of this penalty
        assert!(best < 2.1e-3, "{best}");
        let mut prev = best;
        for d in [2.5f32, 2.0, 1.0, 0.0] {
            let v = census_at(&l, &r, d);
            assert!(v > prev, "d={d}: {v} vs {prev}");
            prev = v;
        }
        assert!(census_at(&l, &r, 5.0) > best + 0.5);
    }

    #[test]
    fn census_ignores_gain_and_offset_of_one_view() {
        let (l, r) = shifted_pair(48, 24, 3.0);
        let r2 = ((&r * 0.55).unwrap() + 0.3).unwrap();
        for d in [3.0f32, 1.0, -2.0] {
            let a = census_at(&l, &r, d);
            let b = census_at(&l, &r2, d);
            // standardisation divides by (std + 1e-3): exact up to that regulariser
            assert!((a - b).abs() <= 1e-2 * a.max(1e-2), "d={d}: {a} vs {b}");
        }
    }

    #[test]
    fn occlusion_mask_keeps_consistent_pixels_only() {
        let dev = Device::Cpu;
        let dl = Tensor::full(2f32, (1, 1, 4, 16), &dev).unwrap();
        let dr = Tensor::full(2f32, (1, 1, 4, 16), &dev).unwrap();
        let m: Vec<f32> = occlusion_mask(&dl, &dr, 1.0)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        // x - 2 < 0 falls outside the right image for x = 0, 1
        assert_eq!(&m[..4], &[0., 0., 1., 1.]);
        assert!(m[2..16].iter().all(|&v| v == 1.0));
        let dr_bad = Tensor::full(4f32, (1, 1, 4, 16), &dev).unwrap();
        let s = occlusion_mask(&dl, &dr_bad, 1.0)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(s, 0.0);
        // the same gap passes a looser threshold (4 < 5)
        let s = occlusion_mask(&dl, &dr_bad, 5.0)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(s > 0.0);
    }

    #[test]
    fn census_gradient_matches_finite_difference() {
        let dev = Device::Cpu;
        let (w, h) = (10, 9);
        let a = Tensor::from_vec(textured(w, h, 0.0), (1, 1, h, w), &dev)
            .unwrap()
            .to_dtype(candle_core::DType::F64)
            .unwrap();
        let a = (a * 255.0).unwrap();
        let base: Vec<f64> = textured(w, h, 0.9)
            .iter()
            .map(|&v| v as f64 * 255.0)
            .collect();
        let bv =
            Var::from_tensor(&Tensor::from_vec(base.clone(), (1, 1, h, w), &dev).unwrap()).unwrap();
        let eval = |t: &Tensor| census_penalty(&a, t).unwrap().sum_all().unwrap();
        let g = eval(bv.as_tensor()).backward().unwrap();
        let grad: Vec<f64> = g
            .get(&bv)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for i in [0usize, 13, 44, 89] {
            let e = 1e-5;
            let at = |delta: f64| {
                let mut v = base.clone();
                v[i] += delta;
                let t = Tensor::from_vec(v, (1, 1, h, w), &dev).unwrap();
                eval(&t).to_scalar::<f64>().unwrap()
            };
            let fd = (at(e) - at(-e)) / (2.0 * e);
            assert!(
                (fd - grad[i]).abs() < 1e-5 * (1.0 + fd.abs()),
                "i={i}: fd {fd} vs {}",
                grad[i]
            );
        }
    }
}
