//! Multi-scale inference: the core run on the views as given and upsampled, fused by the
//! post-filter's weighted median with votes weighted by CBEM's score.
//!
//! The core's finest stage works at 1/2 resolution, so its depth edges are blurred over a few
//! pixels and half of its error sits within 3 px of a depth jump. Run on views upsampled by 2, the
//! same stage works at the input's full resolution, but the disparities it can answer shrink to
//! half the range and it sees textures at another scale, which helps some scenes and hurts
//! others. Fusing both answers per pixel, each vote weighted by 1 - its CBEM score, keeps the
//! better one where CBEM can tell them apart; a candidate is only asked where the base run's
//! disparities lie well inside its range (per tile, by the 1st and 99th percentiles, and per
//! pixel), so scenes with large disparities fall back to the base run. Measured in the default
//! model's card.

use super::lr::{filter_pair, votes_for};
use super::median::{plane_std, usable, weighted_median_fused, WeightedMedian};
use super::scale::Scale;
use super::scaled::{core_scaled, core_scaled_in, right_scaled};
use crate::error::{Error, Param, ParamProblem, Result};
use crate::ort::{Engine, ViewStats};
use cbem_core::plane::Plane;

/// Pixels a candidate's range is shrunk by on each side before the base disparity must lie
/// inside it: the base run is itself off by a pixel or two near depth jumps, and the candidate's
/// soft-argmin is biased towards the centre within a few pixels of its range's ends.
pub const GUARD_PX: f32 = 4.0;

/// Which input scales the core runs at (`--scales`): the first is the base run, which decides
/// validity and the range; the others are candidates fused into it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ScaleChoice {
    /// 1 and 1.75 for a model with a CBEM graph (whose score weighs the scales' votes), else 1.
    /// 1.75 rather than 2: within 2 % of the 2x run's fused EPE on every measured set, in 0.85x
    /// the time of the whole run (docs/DESIGN.md §8).
    Auto,
    /// These scales, the base first.
    List(Vec<Scale>),
}

impl std::str::FromStr for ScaleChoice {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        if s.trim() == "auto" {
            return Ok(ScaleChoice::Auto);
        }
        let list = s
            .split(',')
            .map(|t| {
                t.parse::<Scale>()
                    .map_err(|m| format!("{m} (give e.g. 1 or 1,2 or 1,1.75 or auto)"))
            })
            .collect::<std::result::Result<Vec<_>, _>>()?;
        for (i, f) in list.iter().enumerate() {
            if list[..i].contains(f) {
                return Err(format!("scale {f} is listed twice"));
            }
        }
        Ok(ScaleChoice::List(list))
    }
}

impl ScaleChoice {
    /// The scales for a model with or without a CBEM graph.
    pub fn resolve(&self, has_cbem: bool) -> Vec<Scale> {
        match self {
            ScaleChoice::Auto if has_cbem => vec![Scale::ONE, Scale::SEVEN_QUARTERS],
            ScaleChoice::Auto => vec![Scale::ONE],
            ScaleChoice::List(l) => l.clone(),
        }
    }
}

/// One line for text reports: the scales, and on how many of `runs` tiles or pairs the scales
/// beyond the base were used.
pub fn describe(scales: &[Scale], fused: usize, runs: usize, what: &str) -> String {
    let list = scales
        .iter()
        .map(|s| s.to_string())
        .collect::<Vec<_>>()
        .join(",");
    if scales.len() < 2 {
        format!("input scale {list}")
    } else {
        format!("input scales {list}, fused on {fused} of {runs} {what}")
    }
}

/// One tile's (or pair's) answer.
#[derive(Debug, Clone)]
pub struct Prediction {
    /// Disparity, post-filtered and fused.
    pub disp: Plane,
    /// Error score. One scale: that of the unfiltered disparity. Fused: CBEM's score of the
    /// fused disparity itself, with the base run's sigma (the base sigma without CBEM).
    pub score: Plane,
    /// The candidate scales (beyond the base) that this tile used.
    pub fused: Vec<Scale>,
}

/// Whether the 1st and 99th percentiles of the valid values lie in [lo, hi).
fn spread_inside(d: &[f32], lo: f32, hi: f32) -> bool {
    let mut v: Vec<f32> = d.iter().copied().filter(|&x| usable(x)).collect();
    if v.is_empty() || lo >= hi {
        return false;
    }
    let k = |q: f64| ((v.len() - 1) as f64 * q).round() as usize;
    let (k1, k99) = (k(0.01), k(0.99));
    let a = *v.select_nth_unstable_by(k1, f32::total_cmp).1;
    let b = *v.select_nth_unstable_by(k99, f32::total_cmp).1;
    a >= lo && b < hi
}

/// Runs `engine` on the pair at each of `scales` and post-filters as `p` says over `region` (None:
/// everywhere). One scale is a plain run plus [`filter_pair`]. With more, each
/// candidate whose range (shrunk by [`GUARD_PX`]) holds the base run's 1st-99th percentile
/// disparities runs too and votes where the base disparity lies in that shrunk range; the
/// weighted median then takes every eligible candidate's votes at once, each weighted by
/// 1 - its score when `p.score_votes` (and by its own left-right check with `p.lr_support`).
/// Without the filter (radius 0) each pixel takes the eligible candidate with the lowest score.
#[allow(clippy::too_many_arguments)]
pub fn predict(
    engine: &mut Engine,
    left: &Plane,
    right: &Plane,
    stats: Option<(ViewStats, ViewStats)>,
    scales: &[Scale],
    p: WeightedMedian,
    threads: usize,
    region: Option<(usize, usize, usize, usize)>,
) -> Result<Prediction> {
    let (&base, extra) = scales.split_first().ok_or(Error::Param {
        param: Param::Scales,
        problem: ParamProblem::Empty,
    })?;
    let (d0, sigma0) = core_scaled(engine, left, right, stats, base)?;
    // A CBEM with the left-right input scores every candidate against the base run's right view:
    // one more core run per tile, shared with the left-right votes.
    let dr0 = if engine.cbem_takes_right() {
        Some(right_scaled(engine, left, right, stats, base)?)
    } else {
        None
    };
    let dr0 = dr0.as_ref();
    let s0 = match engine.cbem_score(left, right, &d0, &sigma0, dr0)? {
        Some(q) => q,
        None => sigma0.clone(),
    };
    // the upscaled runs answer the tile's interior and the post-filter's halo only
    let need = region.map(|(x0, x1, y0, y1)| {
        let (r, w, h) = (p.radius, d0.width, d0.height);
        (
            x0.saturating_sub(r),
            (x1 + r).min(w),
            y0.saturating_sub(r),
            (y1 + r).min(h),
        )
    });
    let cands = candidates(engine, left, right, stats, extra, (&d0, &sigma0, dr0), need)?;
    if cands.is_empty() {
        let known = dr0.filter(|_| base.is_one());
        let disp = filter_pair(
            engine,
            left,
            right,
            d0,
            Some(&s0),
            stats,
            p,
            threads,
            region,
            known,
        )?;
        return Ok(Prediction {
            disp,
            score: s0,
            fused: Vec::new(),
        });
    }
    let fused: Vec<Scale> = cands.iter().map(|c| c.scale).collect();
    let region = region.unwrap_or((0, d0.width, 0, d0.height));
    let disp = if p.radius == 0 {
        lowest_score(d0, &s0, &cands, region)
    } else {
        let base = Candidate {
            scale: base,
            disp: d0,
            score: s0,
            guard: None,
        };
        let mut all = vec![base];
        all.extend(cands);
        fuse_median(engine, left, right, stats, &all, p, threads, region, dr0)?
    };
    let score = rescore(engine, left, right, &disp, sigma0, dr0)?;
    Ok(Prediction { disp, score, fused })
}

/// One scale's answer in a fusion.
struct Candidate {
    scale: Scale,
    disp: Plane,
    score: Plane,
    /// 1 where both the base and this candidate's disparity lie well inside its range, else 0;
    /// None for the base run, which votes everywhere.
    guard: Option<Vec<f32>>,
}

/// Runs the scales beyond the base whose shrunk range holds the base run's disparities `d0`,
/// over `need` (see [`core_scaled_in`]); pixels a run did not compute take the base run's
/// (disparity, sigma) for CBEM's context and get no vote. `dr0` is the base run's right-view
/// disparity for a CBEM that takes it.
fn candidates(
    engine: &mut Engine,
    left: &Plane,
    right: &Plane,
    stats: Option<(ViewStats, ViewStats)>,
    extra: &[Scale],
    (d0, sigma0, dr0): (&Plane, &Plane, Option<&Plane>),
    need: Option<(usize, usize, usize, usize)>,
) -> Result<Vec<Candidate>> {
    let mut cands = Vec::new();
    for &s in extra {
        let (lo, hi) = engine.range_at(s.factor());
        let (lo, hi) = (lo + GUARD_PX, hi - GUARD_PX);
        if !spread_inside(&d0.data, lo, hi) {
            continue;
        }
        let seed = Some((d0, sigma0));
        let (mut d, mut sigma) = core_scaled_in(engine, left, right, stats, s, need, seed)?;
        let mut computed = vec![true; d.data.len()];
        for (i, c) in computed.iter_mut().enumerate() {
            if d.data[i].is_nan() {
                (d.data[i], sigma.data[i], *c) = (d0.data[i], sigma0.data[i], false);
            }
        }
        let sc = engine
            .cbem_score(left, right, &d, &sigma, dr0)?
            .unwrap_or(sigma);
        let guard = d0
            .data
            .iter()
            .zip(&d.data)
            .zip(&computed)
            .map(|((&a, &b), &c)| {
                let inside = |x: f32| usable(x) && x >= lo && x < hi;
                f32::from(u8::from(c && inside(a) && inside(b)))
            })
            .collect();
        cands.push(Candidate {
            scale: s,
            disp: d,
            score: sc,
            guard: Some(guard),
        });
    }
    Ok(cands)
}

/// Without the filter: each pixel of `region` takes the eligible candidate with the lowest score.
fn lowest_score(
    d0: Plane,
    s0: &Plane,
    cands: &[Candidate],
    region: (usize, usize, usize, usize),
) -> Plane {
    let mut disp = d0;
    let mut best = s0.data.clone();
    let w = disp.width;
    for c in cands {
        let guard = c.guard.as_deref().unwrap_or_default();
        for (i, ((&v, &q), &g)) in c.disp.data.iter().zip(&c.score.data).zip(guard).enumerate() {
            let inside =
                i % w >= region.0 && i % w < region.1 && i / w >= region.2 && i / w < region.3;
            if inside && g > 0.0 && usable(disp.data[i]) && q < best[i] {
                best[i] = q;
                disp.data[i] = v;
            }
        }
    }
    disp
}

/// With the filter: one weighted median over the votes of every candidate (the base first,
/// whose right-view disparity `dr0` may be known already).
#[allow(clippy::too_many_arguments)]
fn fuse_median(
    engine: &mut Engine,
    left: &Plane,
    right: &Plane,
    stats: Option<(ViewStats, ViewStats)>,
    all: &[Candidate],
    p: WeightedMedian,
    threads: usize,
    region: (usize, usize, usize, usize),
    dr0: Option<&Plane>,
) -> Result<Plane> {
    let mut votes = Vec::with_capacity(all.len());
    for (i, c) in all.iter().enumerate() {
        let known = dr0.filter(|_| i == 0);
        let mut v = votes_for(
            engine,
            left,
            right,
            &c.disp,
            Some(&c.score),
            stats,
            p,
            c.scale,
            known,
        )?;
        if let Some(g) = &c.guard {
            v = Some(match v {
                None => g.clone(),
                Some(v) => v.iter().zip(g).map(|(a, b)| a * b).collect(),
            });
        }
        votes.push(v);
    }
    let guide_std = stats.map_or_else(|| plane_std(left), |(a, _)| a.std);
    let list: Vec<(&Plane, Option<&[f32]>)> = all
        .iter()
        .zip(&votes)
        .map(|(c, v)| (&c.disp, v.as_deref()))
        .collect();
    Ok(weighted_median_fused(
        &list, left, p, guide_std, threads, region,
    ))
}

/// CBEM's score of the fused disparity with the base run's sigma (the core's sigma where the
/// model has no CBEM graph). Scoring the answer actually written ranks its errors far better
/// than taking the candidates' scores: on held-out city-b pairs an AUROC of 0.868 against 0.751
/// for the lower of the two (see the model card).
fn rescore(
    engine: &mut Engine,
    left: &Plane,
    right: &Plane,
    disp: &Plane,
    sigma: Plane,
    dr0: Option<&Plane>,
) -> Result<Plane> {
    Ok(engine
        .cbem_score(left, right, disp, &sigma, dr0)?
        .unwrap_or(sigma))
}

#[cfg(test)]
mod tests {
    use super::*;
    use cbem_core::contract::INVALID_DISP;

    #[test]
    fn scale_lists_parse_and_resolve() {
        assert_eq!("auto".parse::<ScaleChoice>(), Ok(ScaleChoice::Auto));
        assert_eq!(
            "1, 2".parse::<ScaleChoice>(),
            Ok(ScaleChoice::List(vec![Scale::ONE, Scale::TWO]))
        );
        assert_eq!(
            "1,1.5".parse::<ScaleChoice>(),
            Ok(ScaleChoice::List(vec![Scale::ONE, Scale::THREE_HALVES]))
        );
        assert_eq!(
            ScaleChoice::Auto.resolve(true),
            vec![Scale::ONE, Scale::SEVEN_QUARTERS]
        );
        assert_eq!(ScaleChoice::Auto.resolve(false), vec![Scale::ONE]);
        let two = vec![Scale::TWO];
        assert_eq!(ScaleChoice::List(two.clone()).resolve(true), two);
        for bad in ["0", "5", "1,x", "", "1,1", "1.3", "1,1.50,1.5"] {
            assert!(bad.parse::<ScaleChoice>().is_err(), "{bad:?} parsed");
        }
    }

    #[test]
    fn spread_check_uses_robust_percentiles_and_skips_invalid_values() {
        let mut d: Vec<f32> = (0..1000).map(|i| -10.0 + 20.0 * i as f32 / 999.0).collect();
        assert!(spread_inside(&d, -10.0, 10.5));
        assert!(!spread_inside(&d, -9.0, 10.5));
        // a handful of outliers (under 1 %) do not count, nor invalid pixels
        d[..5].iter_mut().for_each(|v| *v = -60.0);
        d[5..50].iter_mut().for_each(|v| *v = INVALID_DISP);
        d[50] = f32::NAN;
        assert!(spread_inside(&d, -10.0, 10.5));
        assert!(!spread_inside(&[INVALID_DISP; 4], -10.0, 10.0));
    }
}
