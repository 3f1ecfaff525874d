//! The ground: the rotated street grid with its asphalt, markings and cars, and bare or grassy
//! ground between the streets, lit by the terrain's slope.

use super::config::SynthConfig;
use super::noise::{hash, uniform};
use super::sun::Sun;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Car body colours.
pub(crate) const CAR_COLOURS: [[f32; 3]; 6] = [
    [0.85, 0.85, 0.85],
    [0.08, 0.08, 0.09],
    [0.55, 0.56, 0.58],
    [0.60, 0.10, 0.10],
    [0.12, 0.20, 0.45],
    [0.75, 0.72, 0.62],
];

/// The street grid, rotated against the image axes: metres (u, v) along the grid from pixel
/// (x, y) are a rotation by (c, s) of (x, y) * gsd plus the phase (pu, pv).
pub(crate) struct Grid {
    pub(crate) c: f32,
    pub(crate) s: f32,
    pub(crate) pu: f32,
    pub(crate) pv: f32,
    pub(crate) gsd: f32,
    /// Block size along u and v, streets included.
    pub(crate) bu: f32,
    pub(crate) bv: f32,
    /// Street width.
    pub(crate) sw: f32,
}

impl Grid {
    /// Draws a grid for `cfg` (five draws, in this order: angle, block sizes, street, phase).
    pub(crate) fn draw(cfg: &SynthConfig, rng: &mut ChaCha8Rng, gsd: f32) -> Grid {
        let theta = (rng.random::<f32>() * 2.0 - 1.0) * cfg.grid_angle_deg.to_radians();
        let (c, s) = (theta.cos(), theta.sin());
        let bu = uniform(rng, cfg.block_size).max(10.0);
        let bv = uniform(rng, cfg.block_size).max(10.0);
        let sw = uniform(rng, cfg.street_width).clamp(2.0, bu.min(bv) * 0.5);
        let (pu, pv) = (rng.random::<f32>() * bu, rng.random::<f32>() * bv);
        Grid {
            c,
            s,
            pu,
            pv,
            gsd,
            bu,
            bv,
            sw,
        }
    }

    /// Grid coordinates (metres) of pixel (x, y).
    pub(crate) fn to_uv(&self, x: f32, y: f32) -> (f32, f32) {
        let (c, s) = (self.c, self.s);
        let (px, py) = (x * self.gsd, y * self.gsd);
        (c * px + s * py + self.pu, -s * px + c * py + self.pv)
    }

    /// The frame the box rasteriser needs: (c, s, pu, pv, gsd).
    pub(crate) fn frame(&self) -> (f32, f32, f32, f32, f32) {
        (self.c, self.s, self.pu, self.pv, self.gsd)
    }
}

/// The texture fields of the ground: coarse, fine, and the grass mask.
pub(crate) struct GroundTexture<'a> {
    pub(crate) tex: &'a [f32],
    pub(crate) tex2: &'a [f32],
    pub(crate) mask: &'a [f32],
}

/// Ground albedo of a `w` x `h` world and the pixels covered by cars (their height is added
/// after the terrain lighting, so that their edges do not tilt the ground normals).
pub(crate) fn ground_albedo(
    grid: &Grid,
    w: usize,
    h: usize,
    t: &GroundTexture<'_>,
    seeds: &[u32],
) -> (Vec<[f32; 3]>, Vec<usize>) {
    let (tex, tex2, mask) = (t.tex, t.tex2, t.mask);
    let (bu, bv, sw) = (grid.bu, grid.bv, grid.sw);
    let to_uv = |x: f32, y: f32| grid.to_uv(x, y);
    let ground_colour = [0.47f32, 0.45, 0.41];
    let grass_colour = [0.26f32, 0.34, 0.18];
    let asphalt = [0.21f32, 0.21, 0.22];
    let mut albedo = vec![[0.0f32; 3]; w * h];
    let mut cars: Vec<usize> = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let (u, v) = to_uv(x as f32, y as f32);
            let (mu, mv) = (u.rem_euclid(bu), v.rem_euclid(bv));
            let t = tex[i];
            let col = if mu < sw || mv < sw {
                // Street: asphalt, dashed centre line along the street's direction.
                let along_v = mu < sw;
                let (across, along) = if along_v { (mu, v) } else { (mv, u) };
                let line = (across - sw * 0.5).abs() < 0.12 && along.rem_euclid(6.0) < 3.0;
                let edge = across < 0.25 || across > sw - 0.25;
                // Parked and driving cars: one slot every 7 m per lane, hashed.
                let lane = usize::from(across > sw * 0.5);
                let street = if along_v {
                    (u / bu).floor() as i32
                } else {
                    (v / bv).floor() as i32 + 100_000
                };
                let slot = (along / 7.0).floor();
                let pos = along - slot * 7.0;
                let centre = sw * (0.25 + 0.5 * lane as f32);
                let car = hash(slot as i32, street * 2 + lane as i32, seeds[4]);
                if car > 0.1 && (1.0..5.5).contains(&pos) && (across - centre).abs() < 0.9 {
                    let pick = hash(slot as i32, street * 2 + lane as i32, seeds[5]);
                    let k = (pick * 0.5 + 0.5) * CAR_COLOURS.len() as f32;
                    let cc = CAR_COLOURS[(k as usize).min(CAR_COLOURS.len() - 1)];
                    // The windscreen reads darker than the body.
                    let glass = (2.2..3.0).contains(&pos);
                    cars.push(i);
                    if glass {
                        [cc[0] * 0.35, cc[1] * 0.35, cc[2] * 0.35]
                    } else {
                        cc
                    }
                } else if line || edge {
                    [0.78, 0.77, 0.72]
                } else {
                    let k = 0.85 + 0.3 * (0.5 + 0.5 * t);
                    [asphalt[0] * k, asphalt[1] * k, asphalt[2] * k]
                }
            } else {
                let g = (mask[i] * 3.0).clamp(-1.0, 1.0) * 0.5 + 0.5;
                let k = 0.65 + 0.6 * (0.5 + 0.5 * t) + 0.3 * tex2[i];
                let mut out = [0.0; 3];
                for ch in 0..3 {
                    out[ch] = (ground_colour[ch] * (1.0 - g) + grass_colour[ch] * g) * k;
                }
                out
            };
            albedo[i] = col;
        }
    }
    (albedo, cars)
}

/// Direct light on the terrain from its height gradient.
pub(crate) fn terrain_light(height: &[f32], w: usize, h: usize, gsd: f32, sun: &Sun) -> Vec<f32> {
    let mut direct = vec![0.0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let (x0, x1) = (x.saturating_sub(1), (x + 1).min(w - 1));
            let (y0, y1) = (y.saturating_sub(1), (y + 1).min(h - 1));
            let gx = (height[y * w + x1] - height[y * w + x0]) / ((x1 - x0).max(1) as f32 * gsd);
            let gy = (height[y1 * w + x] - height[y0 * w + x]) / ((y1 - y0).max(1) as f32 * gsd);
            direct[y * w + x] = sun.direct(gx, gy);
        }
    }
    direct
}
