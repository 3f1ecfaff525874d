//! The core run on views upsampled by an input scale, its answers brought back to the input's
//! pixels (see [`super::resample`] for why bicubic up and area means down).

use super::resample::{downsample_to, upsample_cubic};
use super::scale::Scale;
use crate::error::Result;
use crate::infer::plan::{run_tile, spans_in, Plan, DEFAULT_MARGIN};
use crate::ort::{Engine, ViewStats};
use cbem_core::plane::Plane;
use std::borrow::Cow;

/// The smallest pixel budget of an upscaled run's sub-windows: below about a megapixel the
/// margin and reach every sub-window repeats cost more than the memory they save (a 1 Mpx
/// window peaks at about 0.85 GiB with the default model).
pub const PIECE_MIN_PX: usize = 1 << 20;

/// The core graph's (disparity, sigma) for the pair with the core run on the views upsampled by
/// `scale` (bicubic); both come back as the mean over each input pixel's footprint divided by
/// the horizontal scale, in pixels of the input. The disparities the core can answer shrink to its
/// range / `scale` (see [`Engine::range_at`]).
pub fn core_scaled(
    engine: &mut Engine,
    left: &Plane,
    right: &Plane,
    stats: Option<(ViewStats, ViewStats)>,
    scale: Scale,
) -> Result<(Plane, Plane)> {
    core_scaled_in(engine, left, right, stats, scale, None, None)
}

/// How an upscaled run of a two-scale fusion computes its answer (docs/DESIGN.md §8).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum UpscaledPass {
    /// The whole cascade on the upsampled views (the default).
    #[default]
    Full,
    /// The cascade's last stage alone on the upsampled views, seeded by the base run's answer:
    /// about half the time of the full pass (needs the folder's seeded last-stage graph).
    Last,
}

impl std::str::FromStr for UpscaledPass {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        match s {
            "full" => Ok(UpscaledPass::Full),
            "last" => Ok(UpscaledPass::Last),
            _ => Err(format!("expected full or last, got {s:?}")),
        }
    }
}

/// A base run's (disparity, sigma) at the input's size, in its pixels: the seed of an upscaled
/// run's last stage when the engine runs upscaled passes seeded (docs/DESIGN.md §8).
pub type Seed<'a> = Option<(&'a Plane, &'a Plane)>;

/// Input pixels [x0, x1) x [y0, y1) that a run must answer; None: all of them.
pub type Region = Option<(usize, usize, usize, usize)>;

/// [`core_scaled`] that needs answers only inside `region`: an upscaled run cut into sub-windows
/// computes only the sub-windows covering it (their context still comes from the whole views)
/// and leaves NaN elsewhere. A tile's fusion needs its interior and the post-filter's halo, not
/// the tile's context margin, which the base run has already paid for (docs/DESIGN.md §8).
/// With a `seed` and an engine set to seeded upscaled runs, the upscaled run is the core's last
/// stage alone, seeded by it.
pub fn core_scaled_in(
    engine: &mut Engine,
    left: &Plane,
    right: &Plane,
    stats: Option<(ViewStats, ViewStats)>,
    scale: Scale,
    region: Region,
    seed: Seed<'_>,
) -> Result<(Plane, Plane)> {
    // Checked at the input's size, so that a message names the sizes the caller gave.
    engine.check_pair(left, right)?;
    let up = !scale.is_one();
    let (lu, ru) = if up {
        (
            Cow::Owned(upsample_cubic(left, scale)),
            Cow::Owned(upsample_cubic(right, scale)),
        )
    } else {
        (Cow::Borrowed(left), Cow::Borrowed(right))
    };
    let seed = seed.filter(|_| up && engine.seeded_upscale());
    // the exact ratios of the upsampled sizes (the scale itself for whole scales)
    let rx = lu.width as f64 / left.width as f64;
    let ry = lu.height as f64 / left.height as f64;
    let (mut disparity, mut sigma) = if up {
        let budget = (left.width * left.height).max(PIECE_MIN_PX);
        let span = |a: usize, b: usize, r: f64, n: usize| {
            (
                (a as f64 * r).floor() as usize,
                ((b as f64 * r).ceil() as usize).min(n),
            )
        };
        let up = region.map(|(x0, x1, y0, y1)| {
            let (ux0, ux1) = span(x0, x1, rx, lu.width);
            let (uy0, uy1) = span(y0, y1, ry, lu.height);
            (ux0, ux1, uy0, uy1)
        });
        let seed = seed.map(|s| (s, (rx, ry)));
        core_in_pieces(engine, &lu, &ru, stats, budget, up, seed)?
    } else {
        engine.core(&lu, &ru, stats)?
    };
    drop((lu, ru));
    if up {
        let gain = (1.0 / rx) as f32;
        disparity = downsample_to(&disparity, left.width, left.height, gain);
        sigma = downsample_to(&sigma, left.width, left.height, gain);
    }
    Ok((disparity, sigma))
}

/// The right view's disparity in the left view's sign (x_l = x_r + d) at input `scale`: the core
/// run of [`core_scaled`] on the mirrored, swapped pair (swapped `stats`), flipped back. It feeds
/// the left-right check and a CBEM with the left-right input.
pub fn right_scaled(
    engine: &mut Engine,
    left: &Plane,
    right: &Plane,
    stats: Option<(ViewStats, ViewStats)>,
    scale: Scale,
) -> Result<Plane> {
    let swapped = stats.map(|(a, b)| (b, a));
    let (dr, _) = core_scaled(engine, &right.flip_x(), &left.flip_x(), swapped, scale)?;
    Ok(dr.flip_x())
}

/// The core on upsampled views, cut into sub-windows no larger than `budget` pixels (the base
/// run's window, at least [`PIECE_MIN_PX`]), so that the upscaled run's memory stays that of the base run instead of
/// scale^2 times it (docs/DESIGN.md §8). Sub-windows take the default context margin and the
/// model's whole search reach in the upsampled pixels, exactly like scene tiles, and the
/// statistics of the whole upsampled window (when the graph takes them) so that the sub-windows
/// are standardised as the window would be. A graph without statistics inputs runs whole.
fn core_in_pieces(
    engine: &mut Engine,
    left: &Plane,
    right: &Plane,
    stats: Option<(ViewStats, ViewStats)>,
    budget: usize,
    region: Region,
    seed: Option<((&Plane, &Plane), Ratio)>,
) -> Result<(Plane, Plane)> {
    let (w, h) = (left.width, left.height);
    let (dmin, dmax) = engine.range_at(1.0);
    let margin = DEFAULT_MARGIN;
    let reach = (dmax.max(0.0).ceil() + (-dmin).max(0.0).ceil()) as usize;
    let tile = sub_tile(budget, margin, reach);
    if w * h <= budget || !engine.has_stats() || tile >= w.max(h) {
        return match seed {
            Some((base, r)) => {
                let (sd, ss) = seed_window(base, r, (0, 0), (w, h));
                engine.core_last(left, right, stats, &sd, &ss)
            }
            None => engine.core(left, right, stats),
        };
    }
    let stats = stats.unwrap_or_else(|| (plane_stats(left), plane_stats(right)));
    let plan = Plan::new(w, h, tile, margin, dmin, dmax);
    let (rx0, rx1, ry0, ry1) = region.unwrap_or((0, w, 0, h));
    let (rx1, ry1) = (rx1.min(w), ry1.min(h));
    let mut disp = vec![f32::NAN; w * h];
    let mut sigma = vec![f32::NAN; w * h];
    let (mut l, mut r) = (left, right);
    for rows in spans_in(ry0, ry1, tile) {
        for cols in spans_in(rx0, rx1, tile) {
            // the window's origin, from where the tile's interior lies inside it
            let mut run = |a: &Plane, b: &Plane, (ix, _, iy, _): (usize, usize, usize, usize)| {
                let Some((base, r)) = seed else {
                    return engine.core(a, b, Some(stats));
                };
                let origin = (cols.0 - ix, rows.0 - iy);
                let (sd, ss) = seed_window(base, r, origin, (a.width, a.height));
                engine.core_last(a, b, Some(stats), &sd, &ss)
            };
            let t = run_tile(&plan, &mut l, &mut r, cols, rows, 0, &mut run)?;
            let (x0, x1) = t.cols;
            for (k, y) in (t.rows.0..t.rows.1).enumerate() {
                let src = k * t.disp.width..(k + 1) * t.disp.width;
                disp[y * w + x0..y * w + x1].copy_from_slice(&t.disp.data[src.clone()]);
                sigma[y * w + x0..y * w + x1].copy_from_slice(&t.sigma.data[src]);
            }
        }
    }
    Ok((Plane::new(w, h, disp), Plane::new(w, h, sigma)))
}

/// Upsampled over base pixels, per axis (x, y): the scale for whole scales.
type Ratio = (f64, f64);

/// The seed of the upscaled window at `(x0, y0)`, `(w, h)` (upscaled pixels) from the base run's
/// (disparity, sigma): each upscaled pixel takes the base pixel under its centre, its value
/// times the horizontal ratio (for a whole scale k: each base pixel repeated over a k x k block,
/// times k). Built per window so that no whole-window seed is held (docs/DESIGN.md §8).
fn seed_window(
    (d, s): (&Plane, &Plane),
    (rx, ry): Ratio,
    (x0, y0): (usize, usize),
    (w, h): (usize, usize),
) -> (Plane, Plane) {
    let under = |i: usize, r: f64, n: usize| (((i as f64 + 0.5) / r) as usize).min(n - 1);
    let xs: Vec<usize> = (x0..x0 + w).map(|x| under(x, rx, d.width)).collect();
    let gain = rx as f32;
    let up = |p: &Plane| {
        let mut out = Vec::with_capacity(w * h);
        for y in y0..y0 + h {
            let row = &p.data[under(y, ry, p.height) * p.width..];
            out.extend(xs.iter().map(|&x| row[x] * gain));
        }
        Plane::new(w, h, out)
    };
    (up(d), up(s))
}

/// The largest tile side (a multiple of 32, at least 64) whose window, with `margin` on every
/// side and `reach` extra columns, holds at most `budget` pixels.
fn sub_tile(budget: usize, margin: usize, reach: usize) -> usize {
    let fits = |t: usize| (t + 2 * margin + reach) * (t + 2 * margin) <= budget;
    let mut t = (budget as f64).sqrt() as usize / 32 * 32;
    while t > 64 && !fits(t) {
        t -= 32;
    }
    t.max(64)
}

/// Mean and population standard deviation of a plane, as the graph's own standardisation
/// computes them (the graph adds its epsilon to the std itself).
fn plane_stats(p: &Plane) -> ViewStats {
    let n = p.data.len().max(1) as f64;
    let mean = p.data.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = p
        .data
        .iter()
        .map(|&v| (v as f64 - mean).powi(2))
        .sum::<f64>()
        / n;
    ViewStats {
        mean: mean as f32,
        std: var.sqrt() as f32,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::post::resample::upsample_nearest;

    /// A window's seed is the crop of the whole upsampled seed, at even and odd origins.
    #[test]
    fn seed_window_is_the_crop_of_the_whole_upsampled_seed() {
        let (w, h) = (7, 5);
        let d = Plane::new(w, h, (0..w * h).map(|i| i as f32 * 0.5 - 3.0).collect());
        let s = Plane::new(w, h, (0..w * h).map(|i| 1.0 + (i % 4) as f32).collect());
        let whole = (upsample_nearest(&d, 2, 2.0), upsample_nearest(&s, 2, 2.0));
        for (origin, size) in [((0, 0), (14, 10)), ((3, 1), (9, 8)), ((4, 2), (10, 7))] {
            let (wd, ws) = seed_window((&d, &s), (2.0, 2.0), origin, size);
            assert_eq!(wd, whole.0.crop(origin.0, origin.1, size.0, size.1));
            assert_eq!(ws, whole.1.crop(origin.0, origin.1, size.0, size.1));
        }
    }
}
