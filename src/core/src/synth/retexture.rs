//! Labelled pairs with real textures: a real left view, a plausible disparity field, and a right
//! view rendered from them, with exact ground truth by construction (docs/DESIGN.md §6.2).
//!
//! The field is defined on the right view's grid: smooth terrain, flat-roofed buildings and
//! small tall objects (dome-shaped crowns up to 30 px above the ground, the case a coarse-to-fine
//! cascade loses). The right pixel xr shows the left texture at xr + d_r(xr), sampled with
//! linear interpolation, so every right pixel's match is exact. The left ground truth comes from
//! mapping every right pixel to the left and keeping, per left pixel, the nearest surface (a
//! z-buffer on height, between neighbouring right pixels of one surface interpolated linearly);
//! left pixels no right pixel maps to are occluded in the right view, or match outside it, and
//! are -999. Where the left view shows a higher surface than the one a right pixel sees (the
//! right view sees around it), the right pixel takes texture from the left view at a fixed
//! offset: real texture, but not the left's, as a wall only one view sees would be. The right
//! view then gets its own radiometry (gain, gamma, a low-frequency shading field as a different
//! date and sun would give, noise) and a constant sub-pixel vertical offset (the residual
//! parallax of real rectified pairs).

use super::noise::{field, uniform};
use crate::contract::INVALID_DISP;
use crate::dataset::augment::gaussian;
use crate::plane::Plane;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// How the disparity field and the right view's changes are drawn.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RetextureConfig {
    /// Terrain relief amplitude (px of disparity, either side of the base).
    pub terrain: f32,
    /// Range of the base disparity (px).
    pub base: (f32, f32),
    /// Buildings per megapixel.
    pub buildings_per_mpx: f32,
    /// Building height range (px of disparity).
    pub building_height: (f32, f32),
    /// Small tall objects (crowns) per megapixel.
    pub trees_per_mpx: f32,
    /// Crown radius range (px).
    pub tree_radius: (f32, f32),
    /// Crown height range (px of disparity above the ground).
    pub tree_height: (f32, f32),
    /// Largest vertical offset of the right view (px, either sign).
    pub vshift: f32,
    /// Range of the right view's gain.
    pub gain: (f32, f32),
    /// Range of the right view's gamma.
    pub gamma: (f32, f32),
    /// Largest relative amplitude of the right view's shading field.
    pub shading: f32,
    /// Noise std of the right view, relative to the left view's std.
    pub noise: f32,
}

impl Default for RetextureConfig {
    fn default() -> Self {
        // Ranges from the real pairs' properties (disparities within about [-32, 32], vertical
        // parallax -2.5 .. +1.25 px) and the failure case (crowns > 15 px high).
        RetextureConfig {
            terrain: 4.0,
            base: (-10.0, 10.0),
            buildings_per_mpx: 60.0,
            building_height: (3.0, 18.0),
            trees_per_mpx: 400.0,
            tree_radius: (2.0, 6.0),
            tree_height: (8.0, 24.0),
            vshift: 1.5,
            gain: (0.85, 1.15),
            gamma: (0.85, 1.2),
            shading: 0.15,
            noise: 0.03,
        }
    }
}

/// One rendered pair: the left view as given, the rendered right view (same scale), the left
/// ground truth (-999 where occluded or outside) and the heights above ground of the left
/// pixels' surfaces (for the error on the highest pixels).
#[derive(Clone, Debug)]
pub struct Retextured {
    /// Left view (the input).
    pub left: Plane,
    /// Right view.
    pub right: Plane,
    /// Left disparity: left (x, y) matches right (x - d, y - vshift).
    pub disp: Plane,
    /// Height of each left pixel's surface above the terrain, px of disparity (0 on ground).
    pub height: Plane,
    /// The vertical offset applied to the right view.
    pub vshift: f32,
}

/// The right-view disparity field, its heights above the terrain, and which surface each pixel
/// belongs to (0 the ground, then one id per building and crown).
fn disparity_field(
    w: usize,
    h: usize,
    cfg: &RetextureConfig,
    rng: &mut ChaCha8Rng,
) -> (Vec<f32>, Vec<f32>, Vec<u32>) {
    let base = uniform(rng, cfg.base);
    let (sx, sy) = (uniform(rng, (-0.004, 0.004)), uniform(rng, (-0.004, 0.004)));
    let terrain = field(w, h, 220.0, 3, rng.random());
    let mut height = vec![0.0f32; w * h];
    let mut id = vec![0u32; w * h];
    let mut next = 0u32;
    let mpx = (w * h) as f32 / 1e6;
    let n_b = (cfg.buildings_per_mpx * mpx).round() as usize;
    for _ in 0..n_b {
        let (bw, bh) = (uniform(rng, (10.0, 70.0)), uniform(rng, (10.0, 70.0)));
        let (cx, cy) = (uniform(rng, (0.0, w as f32)), uniform(rng, (0.0, h as f32)));
        let top = uniform(rng, cfg.building_height);
        next += 1;
        let (x0, x1) = (
            (cx - bw / 2.0).max(0.0) as usize,
            ((cx + bw / 2.0) as usize).min(w),
        );
        let (y0, y1) = (
            (cy - bh / 2.0).max(0.0) as usize,
            ((cy + bh / 2.0) as usize).min(h),
        );
        for y in y0..y1 {
            for x in x0..x1 {
                if top > height[y * w + x] {
                    height[y * w + x] = top;
                    id[y * w + x] = next;
                }
            }
        }
    }
    let n_t = (cfg.trees_per_mpx * mpx).round() as usize;
    for _ in 0..n_t {
        let r = uniform(rng, cfg.tree_radius);
        let (cx, cy) = (uniform(rng, (0.0, w as f32)), uniform(rng, (0.0, h as f32)));
        let top = uniform(rng, cfg.tree_height);
        next += 1;
        let (x0, x1) = (
            (cx - r).max(0.0) as usize,
            ((cx + r).ceil() as usize).min(w),
        );
        let (y0, y1) = (
            (cy - r).max(0.0) as usize,
            ((cy + r).ceil() as usize).min(h),
        );
        for y in y0..y1 {
            for x in x0..x1 {
                let q = ((x as f32 + 0.5 - cx).powi(2) + (y as f32 + 0.5 - cy).powi(2)) / (r * r);
                let v = top * (1.0 - q.min(1.0)).sqrt();
                if q < 1.0 && v > height[y * w + x] {
                    height[y * w + x] = v;
                    id[y * w + x] = next;
                }
            }
        }
    }
    let mut d = vec![0.0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let ground = base + cfg.terrain * terrain[i] + sx * x as f32 + sy * y as f32;
            d[i] = ground + height[i];
        }
    }
    (d, height, id)
}

/// Renders one pair from the left view `left` (intensity, any scale) with `seed`.
pub fn retexture(left: &Plane, cfg: &RetextureConfig, seed: u64) -> Retextured {
    let (w, h) = (left.width, left.height);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (dr, hr, id) = disparity_field(w, h, cfg, &mut rng);
    // Left ground truth: map right pixels to the left, a z-buffer on height.
    let mut disp = vec![INVALID_DISP; w * h];
    let mut zl = vec![f32::NEG_INFINITY; w * h];
    for y in 0..h {
        for xr in 0..w.saturating_sub(1) {
            let (i, j) = (y * w + xr, y * w + xr + 1);
            // neighbours on one surface are joined, however steep (a crown's dome); between
            // two surfaces is a depth edge
            if id[i] != id[j] {
                continue;
            }
            let (xa, xb) = (xr as f32 + dr[i], xr as f32 + 1.0 + dr[j]);
            let (lo, hi) = (xa.min(xb), xa.max(xb));
            for x in
                (lo.ceil().max(0.0) as usize)..=(hi.floor().min(w as f32 - 1.0).max(-1.0) as usize)
            {
                if (x as f32) < lo || (x as f32) > hi || hi - lo < 1e-6 {
                    continue;
                }
                let t = (x as f32 - xa) / (xb - xa);
                let z = hr[i] + t * (hr[j] - hr[i]);
                let k = y * w + x;
                if z > zl[k] {
                    zl[k] = z;
                    disp[k] = dr[i] + t * (dr[j] - dr[i]);
                }
            }
        }
    }
    let vshift = uniform(&mut rng, (-cfg.vshift, cfg.vshift));
    let right = render_right(left, &dr, &hr, &zl, vshift, cfg, &mut rng);
    let height = zl
        .iter()
        .map(|&z| if z.is_finite() { z } else { 0.0 })
        .collect();
    Retextured {
        left: left.clone(),
        right,
        disp: Plane::new(w, h, disp),
        height: Plane::new(w, h, height),
        vshift,
    }
}

/// Linear interpolation of `p` at (x, y), edges replicated.
fn sample(p: &Plane, x: f32, y: f32) -> f32 {
    let (w, h) = (p.width as f32, p.height as f32);
    let (x, y) = (x.clamp(0.0, w - 1.0), y.clamp(0.0, h - 1.0));
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(p.width - 1), (y0 + 1).min(p.height - 1));
    let (tx, ty) = (x - x0 as f32, y - y0 as f32);
    let at = |xx: usize, yy: usize| p.data[yy * p.width + xx];
    let top = at(x0, y0) + tx * (at(x1, y0) - at(x0, y0));
    let bot = at(x0, y1) + tx * (at(x1, y1) - at(x0, y1));
    top + ty * (bot - top)
}

/// The right view: the left texture at each right pixel's match, its own radiometry.
fn render_right(
    left: &Plane,
    dr: &[f32],
    hr: &[f32],
    zl: &[f32],
    vshift: f32,
    cfg: &RetextureConfig,
    rng: &mut ChaCha8Rng,
) -> Plane {
    let (w, h) = (left.width, left.height);
    let n = (w * h) as f32;
    let mean = left.data.iter().sum::<f32>() / n;
    let std = (left.data.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / n)
        .sqrt()
        .max(1e-6);
    let top = left.data.iter().copied().fold(0f32, f32::max).max(1e-6);
    let shade = field(w, h, 300.0, 2, rng.random());
    let (gain, gamma) = (uniform(rng, cfg.gain), uniform(rng, cfg.gamma));
    let amp = uniform(rng, (0.0, cfg.shading));
    let noise = cfg.noise * std;
    let mut out = Vec::with_capacity(w * h);
    for y in 0..h {
        for xr in 0..w {
            let i = y * w + xr;
            let x = xr as f32 + dr[i];
            // the left pixel there shows a higher surface: the right view sees around it
            let k = y * w + (x.round().clamp(0.0, w as f32 - 1.0) as usize);
            let hidden = zl[k] > hr[i] + 0.5;
            let sx = if hidden { x + 17.0 } else { x };
            // the right view is offset vertically: its row y shows the left's row y + vshift
            let v = sample(left, sx, y as f32 + vshift) / top;
            let v = gain * v.clamp(0.0, 1.0).powf(gamma) * (1.0 + amp * shade[i]);
            out.push((top * v + noise * gaussian(rng)).clamp(0.0, top.max(1.0)));
        }
    }
    Plane::new(w, h, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn textured(w: usize, h: usize) -> Plane {
        let v = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                0.5 + 0.25 * (x * 0.37).sin() * (y * 0.23).cos() + 0.1 * (x * 0.9 + y).sin()
            })
            .collect();
        Plane::new(w, h, v)
    }

    /// Linear interpolation of a row of `v` at x.
    fn along(v: &[f32], w: usize, y: usize, x: f32) -> f32 {
        let x0 = x.floor().clamp(0.0, (w - 2) as f32) as usize;
        let t = x - x0 as f32;
        v[y * w + x0] + t * (v[y * w + x0 + 1] - v[y * w + x0])
    }

    #[test]
    fn ground_truth_is_exact_where_valid() {
        let (w, h) = (160usize, 120usize);
        let left = textured(w, h);
        let identity = RetextureConfig {
            vshift: 0.0,
            noise: 0.0,
            shading: 0.0,
            gain: (1.0, 1.0),
            gamma: (1.0, 1.0),
            ..RetextureConfig::default()
        };
        let p = retexture(&left, &identity, 3);
        let q = retexture(&left, &identity, 3);
        assert!(p.right == q.right && p.disp == q.disp, "not deterministic");
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (dr, _, _) = disparity_field(w, h, &identity, &mut rng);
        let (mut m, mut geo, mut photo) = (0usize, 0f32, Vec::new());
        for y in 0..h {
            for x in 2..w - 2 {
                let d = p.disp.data[y * w + x];
                let xr = x as f32 - d;
                if d == INVALID_DISP || !(1.0..(w - 2) as f32).contains(&xr) {
                    continue;
                }
                // the right pixel the left one maps to has that disparity, and shows its texture
                geo = geo.max((along(&dr, w, y, xr) - d).abs());
                // photometry away from depth edges (where the right view interpolates between
                // two surfaces, or sees one the left does not)
                let x0 = xr.floor() as usize;
                let flat = (0..2).all(|k| (dr[y * w + x0 + k] - d).abs() < 0.5);
                if flat {
                    photo.push((along(&p.right.data, w, y, xr) - left.data[y * w + x]).abs());
                }
                m += 1;
            }
        }
        assert!(m as f32 > 0.7 * (w * h) as f32, "{m}");
        // 1e-3 px: the f32 arithmetic of the mapping; inside one surface the field is smooth
        assert!(geo < 1e-3, "geometric error {geo}");
        // the texture changes by less than 0.1 per pixel, so two linear interpolations agree
        // to a fraction of that
        photo.sort_by(f32::total_cmp);
        let p99 = photo[photo.len() * 99 / 100];
        assert!(
            photo.len() > m / 2 && p99 < 0.03,
            "photometric error p99 {p99}"
        );
    }

    #[test]
    fn has_small_tall_objects_and_a_vertical_offset() {
        let p = retexture(&textured(256, 256), &RetextureConfig::default(), 9);
        let tall = p.height.data.iter().filter(|&&z| z > 15.0).count();
        assert!(tall > 50, "{tall}");
        assert!(p.vshift.abs() <= 1.5);
        assert!(p.right.data.iter().all(|v| v.is_finite()));
    }
}
