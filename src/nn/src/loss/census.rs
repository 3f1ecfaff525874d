//! The census term (docs/DESIGN.md §4): UnFlow's soft ternary census over a 7x7 window, a soft
//! Hamming distance and a Charbonnier penalty, masked by non-occlusion and a 3 px border.

use crate::loss::appearance::masked_mean;
use crate::ops;
use candle_core::{Result, Tensor};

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
