//! The core run on views upsampled by an integer scale, its answers brought back to the input's
//! pixels (see [`super::resample`] for why bicubic up and block means down).

use super::resample::{downsample_mean, upsample_cubic};
use crate::error::{Error, Param, ParamProblem, Result};
use crate::ort::{Engine, ViewStats};
use cbem_core::plane::Plane;
use std::borrow::Cow;

/// The core graph's (disparity, sigma) for the pair with the core run on the views upsampled by
/// the integer `scale` (bicubic); both come back as the mean of each scale x scale block divided
/// by `scale`, in pixels of the input. The disparities the core can answer shrink to its
/// range / `scale` (see [`Engine::range_at`]).
pub fn core_scaled(
    engine: &mut Engine,
    left: &Plane,
    right: &Plane,
    stats: Option<(ViewStats, ViewStats)>,
    scale: usize,
) -> Result<(Plane, Plane)> {
    if scale == 0 {
        return Err(Error::Param {
            param: Param::Scales,
            problem: ParamProblem::Zero,
        });
    }
    // Checked at the input's size, so that a message names the sizes the caller gave.
    engine.check_pair(left, right)?;
    let (lu, ru) = if scale > 1 {
        (
            Cow::Owned(upsample_cubic(left, scale)),
            Cow::Owned(upsample_cubic(right, scale)),
        )
    } else {
        (Cow::Borrowed(left), Cow::Borrowed(right))
    };
    let (mut disparity, mut sigma) = engine.core(&lu, &ru, stats)?;
    drop((lu, ru));
    if scale > 1 {
        let gain = 1.0 / scale as f32;
        disparity = downsample_mean(&disparity, scale, gain);
        sigma = downsample_mean(&sigma, scale, gain);
    }
    Ok((disparity, sigma))
}

/// [`core_scaled`] followed by the CBEM graph, which scores the answer at the input's size, as it
/// was trained; returns (disparity, error score), the score being sigma without a CBEM graph.
pub fn run_scaled(
    engine: &mut Engine,
    left: &Plane,
    right: &Plane,
    stats: Option<(ViewStats, ViewStats)>,
    scale: usize,
) -> Result<(Plane, Plane)> {
    let (disparity, sigma) = core_scaled(engine, left, right, stats, scale)?;
    match engine.cbem_score(left, right, &disparity, &sigma)? {
        Some(score) => Ok((disparity, score)),
        None => Ok((disparity, sigma)),
    }
}
