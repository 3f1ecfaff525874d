//! Edge-aware smoothness of the disparity, divided by dmax so that the signed range does not
//! break it (docs/DESIGN.md §4).

use candle_core::{Result, Tensor};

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
