//! The core's unsupervised training loss on a batch, with the forward-backward occlusion mask.

use crate::error::Result;
use candle_core::Tensor;
use cbem_nn::loss::{self, LossConfig, LossParts};
use cbem_nn::model::{CoreModel, CoreOutput};

/// The model's output on a batch and its unsupervised loss (all stages, docs/DESIGN.md §4). With
/// `lc.occlusion` the network also runs on (flip(right), flip(left)) in the same batch, and the
/// flipped-back right disparities mask each stage's photometric terms; that half of the batch
/// gets no loss of its own. Without occlusion and with one stage this is exactly the original
/// single-output loss.
pub fn forward_loss(
    model: &CoreModel,
    l: &Tensor,
    r: &Tensor,
    lc: &LossConfig,
) -> Result<(CoreOutput, LossParts)> {
    let dmax = model.config().dmax;
    if !lc.occlusion {
        let out = model.forward(l, r)?;
        let parts = if out.stages.len() == 1 {
            loss::unsupervised(l, r, &out.disp, lc, dmax)?
        } else {
            loss::cascade(l, r, &out.stages, None, lc, dmax)?
        };
        return Ok((out, parts));
    }
    // The right view's pass only feeds the (gradient-free) mask: a separate forward keeps the
    // backward pass at the cost of the left view alone.
    let back = model.forward(&cbem_nn::ops::flip_x(r)?, &cbem_nn::ops::flip_x(l)?)?;
    let right: Vec<Tensor> = back
        .stages
        .iter()
        .map(|st| cbem_nn::ops::flip_x(&st.disp.detach()))
        .collect::<candle_core::Result<_>>()?;
    let out = model.forward(l, r)?;
    let parts = loss::cascade(l, r, &out.stages, Some(&right), lc, dmax)?;
    Ok((out, parts))
}
