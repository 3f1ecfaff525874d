//! The whole unsupervised loss of one output and of the cascade's stages, the supervised
//! pretraining loss, and the pieces they share (docs/DESIGN.md §4).

use crate::loss::appearance::appearance;
use crate::loss::appearance::masked_mean;
use crate::loss::census::census_term;
use crate::loss::config::LossConfig;
use crate::loss::occlusion::occlusion_mask;
use crate::loss::smoothness::smoothness;
use crate::model::StageOutput;
use crate::ops;
use candle_core::{DType, Result, Tensor};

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
