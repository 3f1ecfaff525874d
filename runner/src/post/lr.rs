//! Left-right consistency: the check itself, and the post-filter's votes and runs that rest on it.

use super::median::{plane_std, score_votes, weighted_median_in, WeightedMedian};
use super::scale::Scale;
use super::scaled::right_scaled;
use crate::error::Result;
use crate::ort::{Engine, ViewStats};
use cbem_core::contract::INVALID_DISP;
use cbem_core::plane::Plane;

/// Left-right consistency: 1 where the right view's disparity at the matched pixel agrees within
/// 1 px. `right_same_sign` is the right-view disparity in the left view's sign (x_l = x_r + d).
pub fn lr_check(left: &[f32], right_same_sign: &[f32], width: usize) -> Vec<u8> {
    let mut mask = vec![0u8; left.len()];
    for (i, &d) in left.iter().enumerate() {
        if d == INVALID_DISP || !d.is_finite() {
            continue;
        }
        let (x, row) = (i % width, i - i % width);
        let xr = (x as f32 - d).round();
        if xr < 0.0 || xr >= width as f32 {
            continue;
        }
        let dr = right_same_sign[row + xr as usize];
        if dr != INVALID_DISP && (d - dr).abs() <= 1.0 {
            mask[i] = 1;
        }
    }
    mask
}

/// The left-right distance |d - d_r(x - d)| of every left pixel, the classical error score:
/// `UNMATCHED` where the disparity is invalid or its match leaves the image (no check possible,
/// ranked as least trusted). `right_same_sign` as for [`lr_check`].
pub fn lr_distance(left: &[f32], right_same_sign: &[f32], width: usize) -> Vec<f32> {
    /// A distance larger than any disparity range.
    const UNMATCHED: f32 = 1e6;
    left.iter()
        .enumerate()
        .map(|(i, &d)| {
            let (x, row) = (i % width, i - i % width);
            let xr = (x as f32 - d).round();
            if d == INVALID_DISP || !d.is_finite() || xr < 0.0 || xr >= width as f32 {
                return UNMATCHED;
            }
            let dr = right_same_sign[row + xr as usize];
            if dr == INVALID_DISP || !dr.is_finite() {
                UNMATCHED
            } else {
                (d - dr).abs()
            }
        })
        .collect()
}

/// Post-filters the left disparity `disp` of the pair (`left`, `right`) as `p` says, over
/// `region` (None: everywhere). With `p.lr_support` it first runs `engine` on the mirrored,
/// swapped pair (with the swapped `stats`) for the right view's disparity and lets only the
/// left-right consistent pixels vote (`known_right`, the right view's disparity at scale 1, if
/// already computed, spares that run). With `p.score_votes` and a CBEM `score` (same size as
/// `disp`), votes are weighted by 1 - score. `stats` also gives the guide's scale (the left
/// std); without it the left view's own std is used.
#[allow(clippy::too_many_arguments)]
pub fn filter_pair(
    engine: &mut Engine,
    left: &Plane,
    right: &Plane,
    disp: Plane,
    score: Option<&Plane>,
    stats: Option<(ViewStats, ViewStats)>,
    p: WeightedMedian,
    threads: usize,
    region: Option<(usize, usize, usize, usize)>,
    known_right: Option<&Plane>,
) -> Result<Plane> {
    if p.radius == 0 {
        return Ok(disp);
    }
    let guide_std = stats.map_or_else(|| plane_std(left), |(a, _)| a.std);
    let votes = votes_for(
        engine,
        left,
        right,
        &disp,
        score,
        stats,
        p,
        Scale::ONE,
        known_right,
    )?;
    let region = region.unwrap_or((0, disp.width, 0, disp.height));
    Ok(weighted_median_in(
        &disp,
        left,
        p,
        guide_std,
        threads,
        region,
        votes.as_deref(),
    ))
}

/// The vote factors `p` asks for on `disp` (the core's answer at input `scale`): with
/// `p.lr_support` its left-right check against the mirrored, swapped pair run at the same scale
/// (or `known_right`, that run's answer if already computed), times 1 - `score` with
/// `p.score_votes` and a score; None when neither applies.
#[allow(clippy::too_many_arguments)]
pub fn votes_for(
    engine: &mut Engine,
    left: &Plane,
    right: &Plane,
    disp: &Plane,
    score: Option<&Plane>,
    stats: Option<(ViewStats, ViewStats)>,
    p: WeightedMedian,
    scale: Scale,
    known_right: Option<&Plane>,
) -> Result<Option<Vec<f32>>> {
    let mut votes: Option<Vec<f32>> = None;
    if p.lr_support {
        let dr = match known_right {
            Some(d) => std::borrow::Cow::Borrowed(d),
            None => std::borrow::Cow::Owned(right_scaled(engine, left, right, stats, scale)?),
        };
        let mask = lr_check(&disp.data, &dr.data, disp.width);
        votes = Some(mask.into_iter().map(f32::from).collect());
    }
    if let Some(s) = score.filter(|_| p.score_votes) {
        let sv = score_votes(&s.data);
        votes = Some(match votes {
            None => sv,
            Some(v) => v.iter().zip(&sv).map(|(a, b)| a * b).collect(),
        });
    }
    Ok(votes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lr_check_accepts_agreement_and_rejects_the_rest() {
        let w = 6;
        let left = vec![2.0, 2.0, 2.0, 2.0, INVALID_DISP, 2.0];
        let mut right = vec![2.0; w];
        right[3] = 5.0; // left x = 5 maps to right x = 3, which disagrees
        let m = lr_check(&left, &right, w);
        // x = 0, 1 map outside the image; x = 4 is invalid.
        assert_eq!(m, vec![0, 0, 1, 1, 0, 0]);
        // the distance behind the check: 0 where they agree, 3 at x = 5, "unmatched" elsewhere
        let d = lr_distance(&left, &right, w);
        assert_eq!((d[2], d[3], d[5]), (0.0, 0.0, 3.0));
        assert!(d[0] > 1e5 && d[1] > 1e5 && d[4] > 1e5);
    }
}
