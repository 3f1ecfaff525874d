//! The forward-backward occlusion mask (docs/DESIGN.md §4).

use crate::ops;
use candle_core::{Result, Tensor};

/// Forward-backward consistency (docs/DESIGN.md §4): 1 where |d_l(x) - d_r(x - d_l(x))|^2 < tau and the
/// match lies inside the right image, else 0; no gradient. `d_r` is the right view's disparity
/// (from the network on the flipped, swapped pair, flipped back), both [B, 1, H, W].
pub fn occlusion_mask(d_l: &Tensor, d_r: &Tensor, tau: f32) -> Result<Tensor> {
    let d_l = d_l.detach();
    let (dr_at, inside) = ops::warp_x(&d_r.detach(), &d_l)?;
    let diff2 = (d_l - dr_at)?.sqr()?;
    diff2.lt(tau as f64)?.to_dtype(inside.dtype())?.mul(&inside)
}
