//! Deterministic generator of VHR-like rectified satellite stereo pairs with exact ground truth.
//!
//! A height field is built over the left view's grid (plus a margin on both sides, so that
//! the right view is fully covered): low terrain, a rotated street grid, blocks of buildings
//! (rectangles and L-shapes with flat, gabled or hipped roofs) and trees. The left image is
//! that scene lit by the sun with cast shadows. The disparity is d = offset + slope + k * h,
//! and the right image is the same scene forward-splatted to x_r = x - d with a z-buffer in
//! which the higher point (nearer to the satellite) wins; pixels nobody maps to are building
//! walls that only the right view sees. Ground truth is therefore exact by construction, with
//! -999 where the match leaves the right image, and an occlusion mask comes for free.

use super::augment::gaussian;
use super::dataset::PairPaths;
use super::raster::{
    colorize, write_disparity_tiff, write_png_rgb, write_raster_tiff, Plane, Raster, INVALID_DISP,
};
use crate::error::{Error, Result};
use crate::fsutil::write_atomic;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Relative frequencies of the roof shapes.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct RoofMix {
    /// Flat roofs (with parapet and rooftop structures).
    pub flat: f32,
    /// Two slopes meeting at a ridge along the longer side.
    pub gabled: f32,
    /// Four slopes.
    pub hipped: f32,
}

/// Everything that defines a synthetic domain. Lengths in metres unless said otherwise;
/// ranges are (low, high), sampled uniformly per pair or per object.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct SynthConfig {
    /// Image width = height, pixels.
    pub size: usize,
    /// Disparities stay inside [-max_abs_disp, max_abs_disp], pixels.
    pub max_abs_disp: f32,
    /// Ground sampling distance, metres per pixel.
    pub gsd: f32,
    /// Disparity per metre of height, |k| in pixels per metre (the pair's base-to-height
    /// ratio divided by the GSD); the sign is drawn per pair.
    pub parallax_per_metre: (f32, f32),
    /// Street grid spacing (block size incl. street).
    pub block_size: (f32, f32),
    /// Street width.
    pub street_width: (f32, f32),
    /// Largest rotation of the street grid against the image axes, degrees.
    pub grid_angle_deg: f32,
    /// Probability that a lot is built on.
    pub building_density: f32,
    /// Building eave height above the terrain.
    pub building_height: (f32, f32),
    /// Roof shape frequencies.
    pub roof_mix: RoofMix,
    /// Probability that a building is L-shaped.
    pub l_shape_prob: f32,
    /// Expected fraction of the area covered by tree crowns.
    pub tree_density: f32,
    /// Tree height.
    pub tree_height: (f32, f32),
    /// Tree crown radius.
    pub tree_radius: (f32, f32),
    /// Sun azimuth, degrees clockwise from north (image up is north, right is east).
    pub sun_azimuth_deg: f32,
    /// Sun elevation above the horizon, degrees.
    pub sun_elevation_deg: f32,
    /// Wavelength of the coarsest texture octave, pixels.
    pub texture_scale: f32,
    /// Amplitude of the smooth terrain.
    pub terrain_amplitude: f32,
    /// Colour saturation: 1 = natural colours, 0 = grey (panchromatic-looking, 3 equal bands).
    pub saturation: f32,
    /// Gain of the right view against the left.
    pub right_gain: (f32, f32),
    /// Offset of the right view (in [0, 1] intensity units).
    pub right_offset: (f32, f32),
    /// Gamma of the right view.
    pub right_gamma: (f32, f32),
    /// Independent sensor noise of each view (std, [0, 1] units).
    pub noise_std: f32,
}

impl Default for SynthConfig {
    fn default() -> Self {
        domain("city-a").unwrap_or_else(city_a)
    }
}

fn city_a() -> SynthConfig {
    SynthConfig {
        size: 256,
        max_abs_disp: 24.0,
        gsd: 0.5,
        parallax_per_metre: (0.3, 0.7),
        block_size: (45.0, 75.0),
        street_width: (8.0, 14.0),
        grid_angle_deg: 35.0,
        building_density: 0.85,
        building_height: (6.0, 30.0),
        roof_mix: RoofMix {
            flat: 0.5,
            gabled: 0.3,
            hipped: 0.2,
        },
        l_shape_prob: 0.25,
        tree_density: 0.12,
        tree_height: (4.0, 12.0),
        tree_radius: (1.5, 4.0),
        sun_azimuth_deg: 135.0,
        sun_elevation_deg: 60.0,
        texture_scale: 24.0,
        terrain_amplitude: 2.0,
        saturation: 1.0,
        right_gain: (0.9, 1.1),
        right_offset: (-0.03, 0.03),
        right_gamma: (0.9, 1.1),
        noise_std: 0.008,
    }
}

/// Named synthetic domains. "city-a": the default unsupervised training domain, US3D-like
/// (dense mid-rise, colour, sun from the south-east, 0.5 m). "city-b": another sensor, sun and
/// city (sparser and taller buildings, sun from the south-west and lower, stronger radiometric
/// difference between the views, panchromatic-looking, 0.65 m like GaoFen-7). "city-c": held out
/// from every training step, for evaluation on an unseen domain.
pub fn domain(name: &str) -> Option<SynthConfig> {
    match name {
        "city-a" => Some(city_a()),
        "city-b" => Some(SynthConfig {
            gsd: 0.65,
            parallax_per_metre: (0.2, 0.45),
            block_size: (60.0, 110.0),
            street_width: (10.0, 18.0),
            grid_angle_deg: 45.0,
            building_density: 0.5,
            building_height: (12.0, 60.0),
            roof_mix: RoofMix {
                flat: 0.75,
                gabled: 0.1,
                hipped: 0.15,
            },
            l_shape_prob: 0.35,
            tree_density: 0.06,
            tree_height: (5.0, 15.0),
            tree_radius: (2.0, 5.0),
            sun_azimuth_deg: 215.0,
            sun_elevation_deg: 38.0,
            texture_scale: 40.0,
            terrain_amplitude: 4.0,
            saturation: 0.0,
            right_gain: (0.75, 1.3),
            right_offset: (-0.08, 0.08),
            right_gamma: (0.75, 1.35),
            noise_std: 0.015,
            ..city_a()
        }),
        // An evaluation-only domain that no training step sees: low-rise suburbs with trees at
        // WorldView-3's 0.3 m, sun from the south at mid elevation, muted colour.
        "city-c" => Some(SynthConfig {
            gsd: 0.3,
            parallax_per_metre: (0.6, 1.2),
            block_size: (30.0, 55.0),
            street_width: (6.0, 10.0),
            grid_angle_deg: 10.0,
            building_density: 0.7,
            building_height: (3.0, 12.0),
            roof_mix: RoofMix {
                flat: 0.2,
                gabled: 0.5,
                hipped: 0.3,
            },
            l_shape_prob: 0.15,
            tree_density: 0.25,
            tree_height: (3.0, 10.0),
            tree_radius: (1.5, 3.5),
            sun_azimuth_deg: 170.0,
            sun_elevation_deg: 50.0,
            texture_scale: 16.0,
            terrain_amplitude: 3.0,
            saturation: 0.6,
            right_gain: (0.85, 1.2),
            right_offset: (-0.05, 0.05),
            right_gamma: (0.85, 1.2),
            noise_std: 0.01,
            ..city_a()
        }),
        _ => None,
    }
}

/// Names accepted by [`domain`].
pub const DOMAINS: &[&str] = &["city-a", "city-b", "city-c"];

/// One generated pair with its exact ground truth.
#[derive(Clone, Debug)]
pub struct SynthPair {
    /// `synth_<seed>_<index>`.
    pub name: String,
    /// Left view, u8 RGB (3 bands, values 0..255 as f32).
    pub left: Raster,
    /// Right view, u8 RGB.
    pub right: Raster,
    /// Left disparity (x_r = x - d); -999 where the match falls outside the right image.
    pub disp: Plane,
    /// Left pixels whose match in the right view is hidden by something higher.
    pub occluded: Vec<bool>,
}

// ---------------------------------------------------------------------------------------------
// Noise

#[inline]
fn hash(ix: i32, iy: i32, seed: u32) -> f32 {
    let mut h = (ix as u32).wrapping_mul(0x27d4_eb2d)
        ^ (iy as u32).wrapping_mul(0x1656_67b1)
        ^ seed.wrapping_mul(0x9e37_79b9);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2c1b_3c6d);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297a_2d39);
    h ^= h >> 15;
    (h >> 8) as f32 * (2.0 / 16_777_216.0) - 1.0
}

/// Smooth value noise in [-1, 1].
#[inline]
fn value_noise(x: f32, y: f32, seed: u32) -> f32 {
    let (fx, fy) = (x.floor(), y.floor());
    let (ix, iy) = (fx as i32, fy as i32);
    let (tx, ty) = (x - fx, y - fy);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let a = hash(ix, iy, seed);
    let b = hash(ix + 1, iy, seed);
    let c = hash(ix, iy + 1, seed);
    let d = hash(ix + 1, iy + 1, seed);
    let top = a + (b - a) * sx;
    let bot = c + (d - c) * sx;
    top + (bot - top) * sy
}

/// Fractal noise, roughly in [-1, 1]: `octaves` octaves starting at wavelength `scale` px.
fn fbm(x: f32, y: f32, scale: f32, octaves: u32, seed: u32) -> f32 {
    let (mut f, mut amp, mut sum, mut norm) = (1.0 / scale, 1.0, 0.0, 0.0);
    for o in 0..octaves {
        sum += amp * value_noise(x * f, y * f, seed.wrapping_add(o * 7919));
        norm += amp;
        f *= 2.0;
        amp *= 0.55;
    }
    sum / norm
}

fn field(w: usize, h: usize, scale: f32, octaves: u32, seed: u32) -> Vec<f32> {
    let mut v = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            v.push(fbm(x as f32, y as f32, scale, octaves, seed));
        }
    }
    v
}

fn uniform(rng: &mut ChaCha8Rng, (lo, hi): (f32, f32)) -> f32 {
    lo + (hi - lo) * rng.random::<f32>()
}

// ---------------------------------------------------------------------------------------------
// Scene

#[derive(Clone, Copy, PartialEq)]
enum Roof {
    Flat,
    Gabled,
    Hipped,
}

/// A box in street-grid coordinates (u, v, metres).
struct Block {
    cu: f32,
    cv: f32,
    a: f32,
    b: f32,
    base: f32,
    height: f32,
    roof: Roof,
    rise: f32,
    colour: [f32; 3],
    parapet: bool,
}

struct Scene {
    w: usize,
    h: usize,
    height: Vec<f32>,
    albedo: Vec<[f32; 3]>,
    /// n . s before cast shadows (0 where the surface faces away from the sun).
    direct: Vec<f32>,
    /// Rough surface class: drives texture contrast.
    class: Vec<u8>,
}

const GROUND: u8 = 0;
const ROOF: u8 = 2;
const TREE: u8 = 3;

const ROOF_COLOURS: [[f32; 3]; 7] = [
    [0.62, 0.62, 0.60],
    [0.50, 0.28, 0.22],
    [0.32, 0.32, 0.34],
    [0.72, 0.70, 0.64],
    [0.36, 0.42, 0.48],
    [0.55, 0.50, 0.42],
    [0.82, 0.82, 0.80],
];

const CAR_COLOURS: [[f32; 3]; 6] = [
    [0.85, 0.85, 0.85],
    [0.08, 0.08, 0.09],
    [0.55, 0.56, 0.58],
    [0.60, 0.10, 0.10],
    [0.12, 0.20, 0.45],
    [0.75, 0.72, 0.62],
];

struct Sun {
    /// Unit vector towards the sun in (east, south, up).
    s: [f32; 3],
    /// Horizontal step towards the sun in pixels (x right, y down).
    step: (f32, f32),
    tan_e: f32,
}

impl Sun {
    fn new(cfg: &SynthConfig) -> Sun {
        let az = cfg.sun_azimuth_deg.to_radians();
        let el = cfg.sun_elevation_deg.clamp(5.0, 89.0).to_radians();
        let (ce, se) = (el.cos(), el.sin());
        Sun {
            s: [ce * az.sin(), -ce * az.cos(), se],
            step: (az.sin(), -az.cos()),
            tan_e: el.tan(),
        }
    }

    /// Direct light for a surface with height gradient (dz/dx, dz/dy) in metres per metre.
    fn direct(&self, gx: f32, gy: f32) -> f32 {
        let inv = 1.0 / (gx * gx + gy * gy + 1.0).sqrt();
        ((-gx * self.s[0] - gy * self.s[1] + self.s[2]) * inv).max(0.0)
    }
}

fn build_scene(cfg: &SynthConfig, rng: &mut ChaCha8Rng, w: usize, h: usize, sun: &Sun) -> Scene {
    let n = w * h;
    let gsd = cfg.gsd.max(0.05);
    let tex_scale = cfg.texture_scale.max(2.0);
    let seeds: Vec<u32> = (0..6).map(|_| rng.random()).collect();

    // Terrain: low frequency, with normals from its gradient.
    let amp = cfg.terrain_amplitude.max(0.0);
    let terrain = field(w, h, 160.0 / gsd.max(0.1) * 0.5, 2, seeds[0]);
    let mut height: Vec<f32> = terrain.iter().map(|t| amp * t).collect();
    let tex = field(w, h, tex_scale, 4, seeds[1]);
    let tex2 = field(w, h, tex_scale * 0.25, 3, seeds[2]);
    let mask = field(w, h, tex_scale * 4.0, 2, seeds[3]);

    // Street grid.
    let theta = (rng.random::<f32>() * 2.0 - 1.0) * cfg.grid_angle_deg.to_radians();
    let (c, s) = (theta.cos(), theta.sin());
    let bu = uniform(rng, cfg.block_size).max(10.0);
    let bv = uniform(rng, cfg.block_size).max(10.0);
    let sw = uniform(rng, cfg.street_width).clamp(2.0, bu.min(bv) * 0.5);
    let (pu, pv) = (rng.random::<f32>() * bu, rng.random::<f32>() * bv);
    let to_uv = |x: f32, y: f32| {
        let (px, py) = (x * gsd, y * gsd);
        (c * px + s * py + pu, -s * px + c * py + pv)
    };

    let ground_colour = [0.47f32, 0.45, 0.41];
    let grass_colour = [0.26f32, 0.34, 0.18];
    let asphalt = [0.21f32, 0.21, 0.22];
    let mut albedo = vec![[0.0f32; 3]; n];
    let mut cars: Vec<usize> = Vec::new();
    let class = vec![GROUND; n];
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

    // Ground lighting from the terrain gradient.
    let mut direct = vec![0.0f32; n];
    for y in 0..h {
        for x in 0..w {
            let (x0, x1) = (x.saturating_sub(1), (x + 1).min(w - 1));
            let (y0, y1) = (y.saturating_sub(1), (y + 1).min(h - 1));
            let gx = (height[y * w + x1] - height[y * w + x0]) / ((x1 - x0).max(1) as f32 * gsd);
            let gy = (height[y1 * w + x] - height[y0 * w + x]) / ((y1 - y0).max(1) as f32 * gsd);
            direct[y * w + x] = sun.direct(gx, gy);
        }
    }

    // Cars after the terrain lighting, so their edges do not tilt the ground normals.
    for &i in &cars {
        height[i] += 1.5;
        direct[i] = sun.s[2];
    }

    let mut scene = Scene {
        w,
        h,
        height: Vec::new(),
        albedo,
        direct,
        class,
    };

    // Blocks of buildings, enumerated over the (u, v) extent of the world rectangle.
    let corners = [
        (0.0, 0.0),
        (w as f32, 0.0),
        (0.0, h as f32),
        (w as f32, h as f32),
    ];
    let uvs: Vec<(f32, f32)> = corners.iter().map(|&(x, y)| to_uv(x, y)).collect();
    let umin = uvs.iter().map(|p| p.0).fold(f32::MAX, f32::min);
    let umax = uvs.iter().map(|p| p.0).fold(f32::MIN, f32::max);
    let vmin = uvs.iter().map(|p| p.1).fold(f32::MAX, f32::min);
    let vmax = uvs.iter().map(|p| p.1).fold(f32::MIN, f32::max);
    let terrain_at = |height: &Vec<f32>, u: f32, v: f32| {
        // Invert the rotation to find the pixel under (u, v).
        let (du, dv) = (u - pu, v - pv);
        let (px, py) = (c * du - s * dv, s * du + c * dv);
        let (x, y) = ((px / gsd) as isize, (py / gsd) as isize);
        let x = x.clamp(0, w as isize - 1) as usize;
        let y = y.clamp(0, h as isize - 1) as usize;
        height[y * w + x]
    };
    let mut boxes: Vec<Block> = Vec::new();
    let roof_total = (cfg.roof_mix.flat + cfg.roof_mix.gabled + cfg.roof_mix.hipped).max(1e-6);
    let (i0, i1) = ((umin / bu).floor() as i32 - 1, (umax / bu).ceil() as i32);
    let (j0, j1) = ((vmin / bv).floor() as i32 - 1, (vmax / bv).ceil() as i32);
    for i in i0..=i1 {
        for j in j0..=j1 {
            let (u0, u1) = (i as f32 * bu + sw + 1.5, (i + 1) as f32 * bu - 1.5);
            let (v0, v1) = (j as f32 * bv + sw + 1.5, (j + 1) as f32 * bv - 1.5);
            if u1 - u0 < 6.0 || v1 - v0 < 6.0 {
                continue;
            }
            let nu = rng.random_range(1..=3usize);
            let nv = rng.random_range(1..=2usize);
            let cuts = |rng: &mut ChaCha8Rng, a: f32, b: f32, k: usize| {
                let mut v: Vec<f32> = (1..k)
                    .map(|_| a + (b - a) * (0.25 + 0.5 * rng.random::<f32>()))
                    .collect();
                v.sort_by(f32::total_cmp);
                let mut out = vec![a];
                out.extend(v);
                out.push(b);
                out
            };
            let us = cuts(rng, u0, u1, nu);
            let vs = cuts(rng, v0, v1, nv);
            for li in 0..nu {
                for lj in 0..nv {
                    if rng.random::<f32>() >= cfg.building_density {
                        continue;
                    }
                    let m = |rng: &mut ChaCha8Rng| 0.5 + 2.5 * rng.random::<f32>();
                    let (la, lb) = (us[li] + m(rng), us[li + 1] - m(rng));
                    let (ma, mb) = (vs[lj] + m(rng), vs[lj + 1] - m(rng));
                    if lb - la < 5.0 || mb - ma < 5.0 {
                        continue;
                    }
                    let (hl, hh) = cfg.building_height;
                    let height_m = hl + (hh - hl).max(0.0) * rng.random::<f32>().powf(1.6);
                    let r = rng.random::<f32>() * roof_total;
                    let roof = if r < cfg.roof_mix.flat {
                        Roof::Flat
                    } else if r < cfg.roof_mix.flat + cfg.roof_mix.gabled {
                        Roof::Gabled
                    } else {
                        Roof::Hipped
                    };
                    let colour = ROOF_COLOURS[rng.random_range(0..ROOF_COLOURS.len())];
                    let jitter = 0.85 + 0.3 * rng.random::<f32>();
                    let colour = [colour[0] * jitter, colour[1] * jitter, colour[2] * jitter];
                    let pitch = (22.0 + 18.0 * rng.random::<f32>()).to_radians().tan();
                    let base_u = 0.5 * (la + lb);
                    let base_v = 0.5 * (ma + mb);
                    let base = terrain_at(&height, base_u, base_v);
                    let mk = |u0: f32, u1: f32, v0: f32, v1: f32| {
                        let (a, b) = (0.5 * (u1 - u0), 0.5 * (v1 - v0));
                        Block {
                            cu: 0.5 * (u0 + u1),
                            cv: 0.5 * (v0 + v1),
                            a,
                            b,
                            base,
                            height: height_m,
                            roof,
                            rise: pitch * a.min(b),
                            colour,
                            parapet: roof == Roof::Flat,
                        }
                    };
                    if rng.random::<f32>() < cfg.l_shape_prob {
                        // L-shape: the lot minus one corner, as two boxes.
                        let fu = la + (lb - la) * (0.4 + 0.25 * rng.random::<f32>());
                        let fv = ma + (mb - ma) * (0.4 + 0.25 * rng.random::<f32>());
                        if rng.random::<bool>() {
                            boxes.push(mk(la, fu, ma, mb));
                            boxes.push(mk(fu, lb, ma, fv));
                        } else {
                            boxes.push(mk(la, lb, ma, fv));
                            boxes.push(mk(la, fu, fv, mb));
                        }
                    } else {
                        boxes.push(mk(la, lb, ma, mb));
                        if roof == Roof::Flat && rng.random::<f32>() < 0.5 {
                            // Rooftop structure (stair house, plant room).
                            let (a, b) = (0.5 * (lb - la), 0.5 * (mb - ma));
                            let sa = (1.5 + 2.5 * rng.random::<f32>()).min(a * 0.4);
                            let sb = (1.5 + 2.5 * rng.random::<f32>()).min(b * 0.4);
                            let cu = base_u
                                + (a - sa - 1.0).max(0.0) * (rng.random::<f32>() * 2.0 - 1.0);
                            let cv = base_v
                                + (b - sb - 1.0).max(0.0) * (rng.random::<f32>() * 2.0 - 1.0);
                            boxes.push(Block {
                                cu,
                                cv,
                                a: sa,
                                b: sb,
                                base,
                                height: height_m + 2.0 + 2.5 * rng.random::<f32>(),
                                roof: Roof::Flat,
                                rise: 0.0,
                                colour: [colour[0] * 0.8, colour[1] * 0.8, colour[2] * 0.8],
                                parapet: false,
                            });
                        }
                    }
                }
            }
        }
    }

    for b in &boxes {
        rasterise_box(&mut scene, &mut height, b, (c, s, pu, pv, gsd), sun, &tex2);
    }

    // Trees: crowns over the ground, never inside a taller roof.
    let (rl, rh) = cfg.tree_radius;
    let r_mean = (0.5 * (rl + rh)).max(0.5);
    let area = w as f32 * h as f32 * gsd * gsd;
    let count =
        (cfg.tree_density.max(0.0) * area / (std::f32::consts::PI * r_mean * r_mean)) as usize;
    for _ in 0..count {
        let cx = rng.random::<f32>() * w as f32;
        let cy = rng.random::<f32>() * h as f32;
        let ci = (cy as usize).min(h - 1) * w + (cx as usize).min(w - 1);
        if scene.class[ci] == ROOF {
            continue;
        }
        let r = uniform(rng, cfg.tree_radius).max(0.5) / gsd;
        let th = uniform(rng, cfg.tree_height).max(1.0);
        let shade = 0.8 + 0.4 * rng.random::<f32>();
        let ground = height[ci];
        let tseed: u32 = rng.random();
        let (x0, x1) = (
            ((cx - r).floor().max(0.0)) as usize,
            ((cx + r).ceil() as usize).min(w - 1),
        );
        let (y0, y1) = (
            ((cy - r).floor().max(0.0)) as usize,
            ((cy + r).ceil() as usize).min(h - 1),
        );
        for y in y0..=y1 {
            for x in x0..=x1 {
                let (dx, dy) = ((x as f32 - cx) / r, (y as f32 - cy) / r);
                let rho2 = dx * dx + dy * dy;
                if rho2 >= 1.0 {
                    continue;
                }
                let i = y * w + x;
                let dome = (1.0 - rho2).sqrt();
                let leaf = value_noise(x as f32 * 0.7, y as f32 * 0.7, tseed);
                let z = ground + th * (0.55 + 0.45 * dome) + 0.6 * leaf;
                if z <= height[i] {
                    continue;
                }
                height[i] = z;
                let k = shade * (0.75 + 0.5 * (0.5 + 0.5 * leaf)) * (0.9 + 0.2 * tex2[i]);
                scene.albedo[i] = [0.11 * k, 0.19 * k, 0.08 * k];
                scene.class[i] = TREE;
                // Sphere-like crown normal, roughened by the leaf noise.
                let nz = dome.max(0.15);
                let gx = dx / nz + 0.4 * leaf;
                let gy = dy / nz - 0.4 * leaf;
                scene.direct[i] = sun.direct(gx, gy);
            }
        }
    }
    scene.height = height;
    scene
}

fn rasterise_box(
    scene: &mut Scene,
    height: &mut [f32],
    b: &Block,
    (c, s, pu, pv, gsd): (f32, f32, f32, f32, f32),
    sun: &Sun,
    tex2: &[f32],
) {
    let (w, h) = (scene.w, scene.h);
    // Bounding box in pixels of the rotated rectangle.
    let mut xs = [0.0f32; 4];
    let mut ys = [0.0f32; 4];
    for (k, (su, sv)) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)]
        .iter()
        .enumerate()
    {
        let (du, dv) = (b.cu + su * b.a - pu, b.cv + sv * b.b - pv);
        xs[k] = (c * du - s * dv) / gsd;
        ys[k] = (s * du + c * dv) / gsd;
    }
    let fmin = |v: &[f32; 4]| v.iter().copied().fold(f32::MAX, f32::min);
    let fmax = |v: &[f32; 4]| v.iter().copied().fold(f32::MIN, f32::max);
    let x0 = fmin(&xs).floor().max(0.0) as usize;
    let y0 = fmin(&ys).floor().max(0.0) as usize;
    let x1 = (fmax(&xs).ceil().min(w as f32 - 1.0)).max(0.0) as usize;
    let y1 = (fmax(&ys).ceil().min(h as f32 - 1.0)).max(0.0) as usize;
    if fmax(&xs) < 0.0 || fmax(&ys) < 0.0 || fmin(&xs) > w as f32 || fmin(&ys) > h as f32 {
        return;
    }
    let along_u = b.a >= b.b;
    for y in y0..=y1 {
        for x in x0..=x1 {
            let (px, py) = (x as f32 * gsd, y as f32 * gsd);
            let du = c * px + s * py + pu - b.cu;
            let dv = -s * px + c * py + pv - b.cv;
            if du.abs() > b.a || dv.abs() > b.b {
                continue;
            }
            // Roof height above the eaves and its gradient in (u, v).
            let (dz, gu, gv, across) = match b.roof {
                Roof::Flat => (0.0, 0.0, 0.0, 0.0),
                Roof::Gabled => {
                    if along_u {
                        let sl = b.rise / b.b;
                        (
                            sl * (b.b - dv.abs()),
                            0.0,
                            -sl * dv.signum(),
                            dv.abs() / b.b,
                        )
                    } else {
                        let sl = b.rise / b.a;
                        (
                            sl * (b.a - du.abs()),
                            -sl * du.signum(),
                            0.0,
                            du.abs() / b.a,
                        )
                    }
                }
                Roof::Hipped => {
                    let sl = b.rise / b.a.min(b.b);
                    let (eu, ev) = (sl * (b.a - du.abs()), sl * (b.b - dv.abs()));
                    if eu < ev {
                        (eu, -sl * du.signum(), 0.0, du.abs() / b.a)
                    } else {
                        (ev, 0.0, -sl * dv.signum(), dv.abs() / b.b)
                    }
                }
            };
            let edge = (b.a - du.abs()).min(b.b - dv.abs());
            let rim = b.parapet && edge < 0.6;
            let z = b.base + b.height + dz + if rim { 0.8 } else { 0.0 };
            let i = y * w + x;
            if z <= height[i] {
                continue;
            }
            height[i] = z;
            // Back to image axes: d/dx = c d/du - s d/dv, d/dy = s d/du + c d/dv.
            let (gx, gy) = (c * gu - s * gv, s * gu + c * gv);
            scene.direct[i] = sun.direct(gx, gy);
            let t = tex2[i];
            let mut k = 0.88 + 0.2 * t;
            if b.roof != Roof::Flat {
                // Roof tiles: fine stripes parallel to the ridge.
                k *= 0.93 + 0.07 * (across * b.a.min(b.b) * 15.0).sin();
            }
            if rim {
                k *= 0.75;
            }
            scene.albedo[i] = [b.colour[0] * k, b.colour[1] * k, b.colour[2] * k];
            scene.class[i] = ROOF;
        }
    }
}

/// Cast shadows: march from each pixel towards the sun; anything higher than the ray blocks.
fn cast_shadows(scene: &Scene, sun: &Sun, gsd: f32) -> Vec<bool> {
    let (w, h) = (scene.w, scene.h);
    let hmax = scene.height.iter().copied().fold(f32::MIN, f32::max);
    let rise = sun.tan_e * gsd; // metres the ray climbs per pixel
    let mut shadow = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let z0 = scene.height[i] + 0.05;
            let steps = ((hmax - z0) / rise).ceil();
            if steps <= 0.0 {
                continue;
            }
            let steps = steps as usize;
            for t in 1..=steps {
                let qx = (x as f32 + t as f32 * sun.step.0).round();
                let qy = (y as f32 + t as f32 * sun.step.1).round();
                if qx < 0.0 || qy < 0.0 || qx >= w as f32 || qy >= h as f32 {
                    break;
                }
                if scene.height[qy as usize * w + qx as usize] > z0 + t as f32 * rise {
                    shadow[i] = true;
                    break;
                }
            }
        }
    }
    shadow
}

/// Per-pair radiometry of a view.
struct Radiometry {
    gain: [f32; 3],
    offset: f32,
    gamma: f32,
    noise: f32,
}

impl Radiometry {
    fn apply(&self, c: [f32; 3], rng: &mut ChaCha8Rng) -> [f32; 3] {
        let mut out = [0.0; 3];
        for ch in 0..3 {
            let v = self.gain[ch] * c[ch].clamp(0.0, 1.0).powf(self.gamma) + self.offset;
            out[ch] = ((v + self.noise * gaussian(rng)).clamp(0.0, 1.0) * 255.0).round();
        }
        out
    }
}

/// Generates pair `index` of the set defined by `cfg` and `seed`. The same inputs give
/// bit-identical output (ChaCha8 with the index as stream; no global state, no threads).
pub fn generate_pair(cfg: &SynthConfig, seed: u64, index: usize) -> SynthPair {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(index as u64);
    let size = cfg.size.max(8);
    let max_d = cfg.max_abs_disp.abs().max(1.0);
    let margin = max_d.ceil() as usize + 2;
    let (w, h) = (size, size);
    let ww = w + 2 * margin;
    let gsd = cfg.gsd.max(0.05);
    let sun = Sun::new(cfg);
    let scene = build_scene(cfg, &mut rng, ww, h, &sun);
    let shadow = cast_shadows(&scene, &sun, gsd);

    // Radiance: albedo x (sky + sun), grey-mixed by the saturation.
    let ambient = [0.30f32, 0.32, 0.36];
    let flat = sun.s[2];
    let exposure = 0.9 / (0.32 + flat);
    let sat = cfg.saturation.clamp(0.0, 1.0);
    let radiance: Vec<[f32; 3]> = (0..ww * h)
        .map(|i| {
            let d = if shadow[i] { 0.0 } else { scene.direct[i] };
            let a = scene.albedo[i];
            let mut c = [0.0; 3];
            for ch in 0..3 {
                c[ch] = a[ch] * (ambient[ch] + d) * exposure;
            }
            let l = 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2];
            [
                l + sat * (c[0] - l),
                l + sat * (c[1] - l),
                l + sat * (c[2] - l),
            ]
        })
        .collect();

    // Disparity over the world grid: d = offset + slope + k h, with the offset drawn so that
    // the pair spans both signs and stays inside the range.
    let (kl, kh) = cfg.parallax_per_metre;
    let mut k = uniform(&mut rng, (kl.abs(), kh.abs()));
    let hmin = scene.height.iter().copied().fold(f32::MAX, f32::min);
    let hmax = scene.height.iter().copied().fold(f32::MIN, f32::max);
    let sx = (rng.random::<f32>() * 2.0 - 1.0) * max_d / 8.0;
    let sy = (rng.random::<f32>() * 2.0 - 1.0) * max_d / 8.0;
    let slope_span = sx.abs() + sy.abs();
    if k * (hmax - hmin) + slope_span > 1.6 * max_d {
        k = ((1.6 * max_d - slope_span) / (hmax - hmin).max(1e-3)).max(0.0);
    }
    if rng.random::<bool>() {
        k = -k;
    }
    let rel = |x: usize, y: usize, z: f32| {
        sx * ((x as f32 - margin as f32) / w as f32 - 0.5)
            + sy * (y as f32 / h as f32 - 0.5)
            + k * (z - hmin)
    };
    let (mut lo, mut hi) = (f32::MAX, f32::MIN);
    for y in 0..h {
        for x in margin..margin + w {
            let r = rel(x, y, scene.height[y * ww + x]);
            lo = lo.min(r);
            hi = hi.max(r);
        }
    }
    let m = (0.25 * (hi - lo)).min(2.0);
    let o_lo = (-0.9 * max_d - lo).max(m - hi);
    let o_hi = (-m - lo).min(0.9 * max_d - hi);
    let offset = if o_hi > o_lo {
        uniform(&mut rng, (o_lo, o_hi))
    } else {
        -0.5 * (lo + hi)
    };
    let disp_w: Vec<f32> = (0..ww * h)
        .map(|i| (offset + rel(i % ww, i / ww, scene.height[i])).clamp(-max_d, max_d))
        .collect();

    let left_rad = Radiometry {
        gain: [1.0; 3],
        offset: 0.0,
        gamma: 1.0,
        noise: cfg.noise_std.max(0.0),
    };
    let g = uniform(&mut rng, cfg.right_gain);
    let right_rad = Radiometry {
        gain: [
            g * (0.97 + 0.06 * rng.random::<f32>()),
            g * (0.97 + 0.06 * rng.random::<f32>()),
            g * (0.97 + 0.06 * rng.random::<f32>()),
        ],
        offset: uniform(&mut rng, cfg.right_offset),
        gamma: uniform(&mut rng, cfg.right_gamma).max(0.05),
        noise: cfg.noise_std.max(0.0),
    };
    let right_rad = if sat == 0.0 {
        // Panchromatic: keep the three bands equal.
        Radiometry {
            gain: [right_rad.gain[0]; 3],
            ..right_rad
        }
    } else {
        right_rad
    };
    let mut noise_l = ChaCha8Rng::seed_from_u64(rng.random());
    let mut noise_r = ChaCha8Rng::seed_from_u64(rng.random());

    let mut left = Vec::with_capacity(w * h * 3);
    let mut right = vec![0.0f32; w * h * 3];
    let mut disp = vec![INVALID_DISP; w * h];
    let mut occluded = vec![false; w * h];
    let grey = |c: [f32; 3], rad: &Radiometry, rng: &mut ChaCha8Rng| -> [f32; 3] {
        if sat == 0.0 {
            // One noise draw for all bands, so the pan image stays grey.
            let v = rad.apply([c[0]; 3], rng)[0];
            [v; 3]
        } else {
            rad.apply(c, rng)
        }
    };

    const SUB: usize = 4;
    const TOL: f32 = 0.75;
    let mut zbest = vec![f32::MIN; w];
    let mut csum = vec![[0.0f32; 3]; w];
    let mut cnt = vec![0u32; w];
    let mut row_col = vec![[0.0f32; 3]; w];
    let wall_dir_east = sun.direct(-1e4, 0.0); // wall facing east ~ gradient -inf in x
    let wall_dir_west = sun.direct(1e4, 0.0);
    for y in 0..h {
        let row = y * ww;
        // Left view and ground truth.
        for x in 0..w {
            let i = row + margin + x;
            left.extend_from_slice(&grey(radiance[i], &left_rad, &mut noise_l));
            let d = disp_w[i];
            let xr = x as f32 - d;
            if xr >= 0.0 && xr <= (w - 1) as f32 {
                disp[y * w + x] = d;
            }
        }
        // Right view: forward splat with a z-buffer.
        zbest.fill(f32::MIN);
        csum.fill([0.0; 3]);
        cnt.fill(0);
        for xw in 0..ww - 1 {
            let (i0, i1) = (row + xw, row + xw + 1);
            let (d0, d1) = (disp_w[i0], disp_w[i1]);
            let (z0, z1) = (scene.height[i0], scene.height[i1]);
            let (c0, c1) = (radiance[i0], radiance[i1]);
            let jump = (d1 - d0).abs() > 1.0;
            for s in 0..SUB {
                let f = (s as f32 + 0.5) / SUB as f32;
                let (d, z, col) = if jump {
                    if f < 0.5 {
                        (d0, z0, c0)
                    } else {
                        (d1, z1, c1)
                    }
                } else {
                    let lerp = |a: f32, b: f32| a + (b - a) * f;
                    (
                        lerp(d0, d1),
                        lerp(z0, z1),
                        [lerp(c0[0], c1[0]), lerp(c0[1], c1[1]), lerp(c0[2], c1[2])],
                    )
                };
                let xr = (xw as f32 - margin as f32) + f - d;
                let ir = xr.round();
                if ir < 0.0 || ir >= w as f32 {
                    continue;
                }
                let ir = ir as usize;
                if z > zbest[ir] + TOL {
                    zbest[ir] = z;
                    csum[ir] = col;
                    cnt[ir] = 1;
                } else if z >= zbest[ir] - TOL {
                    zbest[ir] = zbest[ir].max(z);
                    for ch in 0..3 {
                        csum[ir][ch] += col[ch];
                    }
                    cnt[ir] += 1;
                }
            }
        }
        for i in 0..w {
            if cnt[i] > 0 {
                let n = cnt[i] as f32;
                row_col[i] = [csum[i][0] / n, csum[i][1] / n, csum[i][2] / n];
            }
        }
        // Holes: walls seen only from the right view. Use the higher neighbour's colour,
        // lit as a vertical east/west face, with floors and windows.
        let mut i = 0;
        while i < w {
            if cnt[i] > 0 {
                i += 1;
                continue;
            }
            let a = i;
            while i < w && cnt[i] == 0 {
                i += 1;
            }
            let b = i; // hole is a..b
            let left_z = if a > 0 { zbest[a - 1] } else { f32::MIN };
            let right_z = if b < w { zbest[b] } else { f32::MIN };
            let (src, building_left) = if left_z >= right_z {
                (a.checked_sub(1), true)
            } else {
                (Some(b), false)
            };
            let base = match src {
                Some(j) if j < w && cnt[j] > 0 => row_col[j],
                _ => [0.3, 0.3, 0.3],
            };
            let lit = if building_left {
                wall_dir_east
            } else {
                wall_dir_west
            };
            let shade = (0.35 + 0.6 * lit) / (0.32 + flat).max(0.3);
            for (j, px) in row_col.iter_mut().enumerate().take(b).skip(a) {
                let from_edge = if building_left { j + 1 - a } else { b - j } as f32;
                let metres = from_edge / k.abs().max(0.05);
                let floor = (metres / 3.2).fract();
                let column = (y as f32 * gsd / 2.8).fract();
                let window = (0.35..0.85).contains(&floor) && (0.25..0.75).contains(&column);
                let wk = shade * if window { 0.55 } else { 1.0 };
                *px = [base[0] * wk, base[1] * wk, base[2] * wk];
            }
        }
        for x in 0..w {
            let v = grey(row_col[x], &right_rad, &mut noise_r);
            right[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&v);
        }
        // Occlusion: the right pixel at the match was won by something higher.
        for x in 0..w {
            let i = row + margin + x;
            let xr = (x as f32 - disp_w[i]).round();
            if xr >= 0.0 && xr < w as f32 && disp[y * w + x] != INVALID_DISP {
                let j = xr as usize;
                occluded[y * w + x] = cnt[j] > 0 && zbest[j] > scene.height[i] + TOL;
            }
        }
    }
    let raster = |data: Vec<f32>| Raster {
        width: w,
        height: h,
        bands: 3,
        bit_depth: 8,
        data,
        geo: None,
    };
    SynthPair {
        name: format!("synth_{seed}_{index:03}"),
        left: raster(left),
        right: raster(right),
        disp: Plane::new(w, h, disp),
        occluded,
    }
}

#[derive(Serialize)]
struct PairInfo {
    name: String,
    index: usize,
    disp_min: f32,
    disp_max: f32,
    valid_fraction: f64,
    occluded_fraction: f64,
}

#[derive(Serialize)]
struct SynthManifest<'a> {
    generator: &'static str,
    seed: u64,
    pairs: Vec<PairInfo>,
    config: &'a SynthConfig,
}

/// Writes `pairs` generated pairs in the US3D track-2 layout: `<prefix>_<seed>_<idx>_LEFT_RGB.tif`,
/// `_RIGHT_RGB.tif` (u8 RGB), `_LEFT_DSP.tif` (float32, -999 invalid), plus `synth.json` (config,
/// seed, per-pair disparity range) and `<prefix>_<seed>_preview.png` of the first pair (left,
/// right, disparity). Returns the pairs as `list_pairs(out, Format::Us3d)` would list them.
pub fn write_us3d(
    out: &Path,
    cfg: &SynthConfig,
    seed: u64,
    pairs: usize,
    prefix: &str,
) -> Result<Vec<PairPaths>> {
    if pairs == 0 {
        return Err(Error::Invalid("write_us3d: zero pairs requested".into()));
    }
    if prefix.is_empty() || prefix.contains(['/', '\\']) {
        return Err(Error::Invalid(format!("write_us3d: bad prefix '{prefix}'")));
    }
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let mut listed = Vec::with_capacity(pairs);
    let mut infos = Vec::with_capacity(pairs);
    for idx in 0..pairs {
        let p = generate_pair(cfg, seed, idx);
        let name = format!("{prefix}_{seed}_{idx:03}");
        let left = out.join(format!("{name}_LEFT_RGB.tif"));
        let right = out.join(format!("{name}_RIGHT_RGB.tif"));
        let dsp = out.join(format!("{name}_LEFT_DSP.tif"));
        write_raster_tiff(&left, &p.left)?;
        write_raster_tiff(&right, &p.right)?;
        write_disparity_tiff(&dsp, &p.disp, None)?;
        let valid: Vec<f32> = p
            .disp
            .data
            .iter()
            .copied()
            .filter(|&d| d != INVALID_DISP)
            .collect();
        let n = p.disp.data.len() as f64;
        infos.push(PairInfo {
            name: name.clone(),
            index: idx,
            disp_min: valid.iter().copied().fold(f32::INFINITY, f32::min),
            disp_max: valid.iter().copied().fold(f32::NEG_INFINITY, f32::max),
            valid_fraction: valid.len() as f64 / n,
            occluded_fraction: p.occluded.iter().filter(|&&o| o).count() as f64 / n,
        });
        if idx == 0 {
            write_preview(
                &out.join(format!("{prefix}_{seed}_preview.png")),
                &p,
                cfg.max_abs_disp,
            )?;
        }
        listed.push(PairPaths {
            name,
            left,
            right,
            disp: Some(dsp),
        });
    }
    let manifest = SynthManifest {
        generator: "cbem synth v1",
        seed,
        pairs: infos,
        config: cfg,
    };
    let json_path = out.join("synth.json");
    let bytes = serde_json::to_vec_pretty(&manifest).map_err(|e| Error::Json {
        path: json_path.clone(),
        source: e,
    })?;
    write_atomic(&json_path, &bytes)?;
    Ok(listed)
}

fn write_preview(path: &Path, p: &SynthPair, max_d: f32) -> Result<()> {
    let (w, h) = (p.disp.width, p.disp.height);
    let colours = colorize(&p.disp, -max_d.abs(), max_d.abs());
    let mut rgb = Vec::with_capacity(w * 3 * h * 3);
    for y in 0..h {
        for src in [&p.left.data, &p.right.data] {
            rgb.extend(src[y * w * 3..(y + 1) * w * 3].iter().map(|&v| v as u8));
        }
        rgb.extend_from_slice(&colours[y * w * 3..(y + 1) * w * 3]);
    }
    write_png_rgb(path, w * 3, h, &rgb)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::dataset::{list_pairs, load_sample, Format};

    fn small(name: &str) -> SynthConfig {
        SynthConfig {
            size: 128,
            ..domain(name).unwrap()
        }
    }

    fn intensity(r: &Raster) -> Plane {
        r.intensity(Path::new("synth")).unwrap()
    }

    /// Mean |left(x) - right(x - shift(x))| over the mask, right sampled with linear
    /// interpolation along x; pixels whose sample leaves the image are skipped.
    fn warp_mae(
        l: &Plane,
        r: &Plane,
        shift: impl Fn(usize) -> f32,
        mask: impl Fn(usize) -> bool,
    ) -> f64 {
        let (mut s, mut n) = (0.0f64, 0usize);
        for y in 0..l.height {
            for x in 0..l.width {
                let i = y * l.width + x;
                if !mask(i) {
                    continue;
                }
                let xr = x as f32 - shift(i);
                if xr < 0.0 || xr > (l.width - 1) as f32 {
                    continue;
                }
                let x0 = xr.floor() as usize;
                let x1 = (x0 + 1).min(l.width - 1);
                let f = xr - x0 as f32;
                let v = r.get(x0, y) * (1.0 - f) + r.get(x1, y) * f;
                s += (l.data[i] - v).abs() as f64;
                n += 1;
            }
        }
        assert!(n > 100);
        s / n as f64
    }

    fn check_warp(cfg: &SynthConfig, seed: u64, idx: usize, standardise: bool) -> (f64, f64, f64) {
        let p = generate_pair(cfg, seed, idx);
        let (mut l, mut r) = (intensity(&p.left), intensity(&p.right));
        if standardise {
            for pl in [&mut l, &mut r] {
                let n = pl.data.len() as f32;
                let m = pl.data.iter().sum::<f32>() / n;
                let sd = (pl.data.iter().map(|v| (v - m) * (v - m)).sum::<f32>() / n).sqrt();
                pl.data.iter_mut().for_each(|v| *v = (*v - m) / sd);
            }
        }
        let d = &p.disp.data;
        let ok = |i: usize| d[i] != INVALID_DISP && !p.occluded[i];
        let gt = warp_mae(&l, &r, |i| d[i], ok);
        let zero = warp_mae(&l, &r, |_| 0.0, ok);
        let neg = warp_mae(&l, &r, |i| -d[i], ok);
        eprintln!("warp MAE seed {seed} pair {idx}: gt {gt:.4} zero {zero:.4} -d {neg:.4}");
        (gt, zero, neg)
    }

    #[test]
    fn deterministic() {
        let cfg = small("city-a");
        let a = generate_pair(&cfg, 42, 3);
        let b = generate_pair(&cfg, 42, 3);
        assert_eq!(a.left, b.left);
        assert_eq!(a.right, b.right);
        assert_eq!(
            a.disp.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            b.disp.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        assert_eq!(a.occluded, b.occluded);
        let c = generate_pair(&cfg, 42, 4);
        assert_ne!(a.left, c.left);
        let d = generate_pair(&cfg, 43, 3);
        assert_ne!(a.left, d.left);
    }

    #[test]
    fn disparity_signs_range_and_validity() {
        for name in DOMAINS {
            let cfg = small(name);
            for idx in 0..4 {
                let p = generate_pair(&cfg, 7, idx);
                let v: Vec<f32> = p
                    .disp
                    .data
                    .iter()
                    .copied()
                    .filter(|&d| d != INVALID_DISP)
                    .collect();
                assert!(
                    v.len() > p.disp.data.len() / 2,
                    "{name}/{idx}: too few valid pixels"
                );
                assert!(v
                    .iter()
                    .all(|d| d.is_finite() && d.abs() <= cfg.max_abs_disp));
                let neg = v.iter().filter(|&&d| d < -0.5).count();
                let pos = v.iter().filter(|&&d| d > 0.5).count();
                assert!(neg > 0 && pos > 0, "{name}/{idx}: neg {neg} pos {pos}");
                // -999 exactly where the match leaves the right image.
                for (i, &d) in p.disp.data.iter().enumerate() {
                    if d == INVALID_DISP {
                        assert!(!p.occluded[i]);
                    } else {
                        let xr = (i % cfg.size) as f32 - d;
                        assert!(xr >= 0.0 && xr <= (cfg.size - 1) as f32);
                    }
                }
                assert!(p
                    .left
                    .data
                    .iter()
                    .chain(&p.right.data)
                    .all(|&v| (0.0..=255.0).contains(&v) && v.fract() == 0.0));
            }
        }
    }

    #[test]
    fn warping_by_ground_truth_reconstructs_left() {
        // Without radiometric differences the check is strict.
        let plain = SynthConfig {
            right_gain: (1.0, 1.0),
            right_offset: (0.0, 0.0),
            right_gamma: (1.0, 1.0),
            ..small("city-a")
        };
        for idx in 0..3 {
            let (gt, zero, neg) = check_warp(&plain, 11, idx, false);
            assert!(
                gt < zero / 3.0 && gt < neg / 3.0,
                "pair {idx}: gt {gt} zero {zero} neg {neg}"
            );
        }
        // With the domains' radiometry, after per-image standardisation.
        for name in DOMAINS {
            let (gt, zero, neg) = check_warp(&small(name), 5, 0, true);
            assert!(
                gt < zero / 2.0 && gt < neg / 2.0,
                "{name}: gt {gt} zero {zero} neg {neg}"
            );
        }
    }

    #[test]
    fn occlusion_exists_with_buildings() {
        let cfg = small("city-a");
        let p = generate_pair(&cfg, 1, 0);
        let occ = p.occluded.iter().filter(|&&o| o).count();
        assert!(occ > 20, "occluded pixels: {occ}");
        assert!(occ < p.occluded.len() / 4, "occluded pixels: {occ}");
        // No buildings, no trees, flat terrain: only cars (1.5 m) can hide anything.
        let empty = SynthConfig {
            building_density: 0.0,
            tree_density: 0.0,
            terrain_amplitude: 0.0,
            ..cfg
        };
        let p = generate_pair(&empty, 1, 0);
        let occ_empty = p.occluded.iter().filter(|&&o| o).count();
        assert!(occ_empty * 4 < occ, "empty {occ_empty} vs buildings {occ}");
    }

    #[test]
    fn domains_differ_and_serde_roundtrip() {
        let a = domain("city-a").unwrap();
        let b = domain("city-b").unwrap();
        assert_ne!(a.sun_azimuth_deg, b.sun_azimuth_deg);
        assert!(
            b.building_density < a.building_density && b.building_height.1 > a.building_height.1
        );
        assert!(domain("nowhere").is_none());
        assert_eq!(SynthConfig::default(), a);
        let j = serde_json::to_string(&b).unwrap();
        assert_eq!(serde_json::from_str::<SynthConfig>(&j).unwrap(), b);
        // Missing fields take the defaults.
        let partial: SynthConfig = serde_json::from_str(r#"{"size": 64}"#).unwrap();
        assert_eq!(partial.size, 64);
        assert_eq!(partial.gsd, a.gsd);
        // city-b is panchromatic-looking: equal bands.
        let p = generate_pair(&small("city-b"), 2, 0);
        assert!(p.right.data.chunks(3).all(|c| c[0] == c[1] && c[1] == c[2]));
    }

    #[test]
    fn write_us3d_is_listed_and_loads() {
        let t = tempfile::tempdir().unwrap();
        let cfg = SynthConfig {
            size: 64,
            ..domain("city-a").unwrap()
        };
        let written = write_us3d(t.path(), &cfg, 9, 2, "SYN").unwrap();
        let listed = list_pairs(t.path(), Format::Us3d).unwrap();
        assert_eq!(written, listed);
        assert_eq!(listed[0].name, "SYN_9_000");
        let s = load_sample(&listed[1]).unwrap();
        let p = generate_pair(&cfg, 9, 1);
        assert_eq!(
            s.disp
                .as_ref()
                .unwrap()
                .data
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>(),
            p.disp.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        assert_eq!(s.left, intensity(&p.left));
        let j: serde_json::Value =
            serde_json::from_slice(&std::fs::read(t.path().join("synth.json")).unwrap()).unwrap();
        assert_eq!(j["seed"], 9);
        assert_eq!(j["pairs"].as_array().unwrap().len(), 2);
        assert!(j["pairs"][0]["disp_min"].as_f64().unwrap() < 0.0);
        assert!(j["pairs"][0]["disp_max"].as_f64().unwrap() > 0.0);
        assert_eq!(j["config"]["size"], 64);
        assert!(t.path().join("SYN_9_preview.png").is_file());
        assert!(write_us3d(t.path(), &cfg, 9, 0, "SYN").is_err());
    }

    /// Timing probe, run explicitly: `cargo test --release -- --ignored synth_timing --nocapture`.
    #[test]
    #[ignore]
    fn synth_timing() {
        for size in [256usize, 1024] {
            for name in DOMAINS {
                let cfg = SynthConfig {
                    size,
                    ..domain(name).unwrap()
                };
                let t = std::time::Instant::now();
                let reps = if size == 256 { 5 } else { 1 };
                for i in 0..reps {
                    std::hint::black_box(generate_pair(&cfg, 1, i));
                }
                println!(
                    "{name} {size}x{size}: {:.3} s/pair",
                    t.elapsed().as_secs_f64() / reps as f64
                );
            }
        }
    }
}
