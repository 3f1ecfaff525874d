//! Rendering a pair from its scene: radiance, the disparity field, both views' radiometry, the
//! right view forward-splatted with a z-buffer (walls only the right view sees filled in), and
//! the exact ground truth with its occlusion mask.

use super::city::build_scene;
use super::config::SynthConfig;
use super::noise::uniform;
use super::scene::Scene;
use super::sun::{cast_shadows, Sun};
use crate::contract::INVALID_DISP;
use crate::dataset::augment::gaussian;
use crate::plane::Plane;
use crate::raster::Raster;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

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

/// Per-pair radiometry of a view.
struct Radiometry {
    gain: [f32; 3],
    offset: f32,
    gamma: f32,
    noise: f32,
}

impl Radiometry {
    /// One pixel of the view: radiometry, sensor noise, quantisation to 0..255.
    fn apply(&self, c: [f32; 3], rng: &mut ChaCha8Rng) -> [f32; 3] {
        let mut out = [0.0; 3];
        for ch in 0..3 {
            let v = self.gain[ch] * c[ch].clamp(0.0, 1.0).powf(self.gamma) + self.offset;
            out[ch] = ((v + self.noise * gaussian(rng)).clamp(0.0, 1.0) * 255.0).round();
        }
        out
    }
}

/// Sub-samples per world pixel in the forward splat.
const SUB: usize = 4;
/// Height difference (metres) under which two splatted samples are the same surface.
const TOL: f32 = 0.75;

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
    let sat = cfg.saturation.clamp(0.0, 1.0);
    let radiance = radiance(&scene, &shadow, &sun, sat);
    let (disp_w, k) = disparity_field(cfg, &mut rng, &scene, (w, h, margin), max_d);
    let (left_rad, right_rad) = radiometries(cfg, &mut rng, sat);
    let mut noise_l = ChaCha8Rng::seed_from_u64(rng.random());
    let mut noise_r = ChaCha8Rng::seed_from_u64(rng.random());
    let views = Views {
        scene: &scene,
        radiance: &radiance,
        disp_w: &disp_w,
        w,
        h,
        margin,
        sat,
        k,
        gsd,
        flat: sun.s[2],
        wall_dir_east: sun.direct(-1e4, 0.0), // wall facing east ~ gradient -inf in x
        wall_dir_west: sun.direct(1e4, 0.0),
    };
    let out = views.render((&left_rad, &right_rad), (&mut noise_l, &mut noise_r));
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
        left: raster(out.left),
        right: raster(out.right),
        disp: Plane::new(w, h, out.disp),
        occluded: out.occluded,
    }
}

/// Radiance of the world: albedo x (sky + sun), grey-mixed by the saturation.
fn radiance(scene: &Scene, shadow: &[bool], sun: &Sun, sat: f32) -> Vec<[f32; 3]> {
    let ww = scene.w;
    let h = scene.h;
    let ambient = [0.30f32, 0.32, 0.36];
    let flat = sun.s[2];
    let exposure = 0.9 / (0.32 + flat);
    (0..ww * h)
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
        .collect()
}

/// Disparity over the world grid, d = offset + slope + k h, with the offset drawn so that the
/// pair spans both signs and stays inside the range; returns it with k (pixels per metre).
fn disparity_field(
    cfg: &SynthConfig,
    rng: &mut ChaCha8Rng,
    scene: &Scene,
    (w, h, margin): (usize, usize, usize),
    max_d: f32,
) -> (Vec<f32>, f32) {
    let ww = scene.w;
    let (kl, kh) = cfg.parallax_per_metre;
    let mut k = uniform(rng, (kl.abs(), kh.abs()));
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
        uniform(rng, (o_lo, o_hi))
    } else {
        -0.5 * (lo + hi)
    };
    let disp_w: Vec<f32> = (0..ww * h)
        .map(|i| (offset + rel(i % ww, i / ww, scene.height[i])).clamp(-max_d, max_d))
        .collect();
    (disp_w, k)
}

/// The radiometry of the left view (noise only) and a random one for the right view.
fn radiometries(cfg: &SynthConfig, rng: &mut ChaCha8Rng, sat: f32) -> (Radiometry, Radiometry) {
    let left_rad = Radiometry {
        gain: [1.0; 3],
        offset: 0.0,
        gamma: 1.0,
        noise: cfg.noise_std.max(0.0),
    };
    let g = uniform(rng, cfg.right_gain);
    let right_rad = Radiometry {
        gain: [
            g * (0.97 + 0.06 * rng.random::<f32>()),
            g * (0.97 + 0.06 * rng.random::<f32>()),
            g * (0.97 + 0.06 * rng.random::<f32>()),
        ],
        offset: uniform(rng, cfg.right_offset),
        gamma: uniform(rng, cfg.right_gamma).max(0.05),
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
    (left_rad, right_rad)
}

/// A view pixel; a panchromatic domain (saturation 0) gets one noise draw for all bands, so
/// the image stays grey.
fn grey(sat: f32, c: [f32; 3], rad: &Radiometry, rng: &mut ChaCha8Rng) -> [f32; 3] {
    if sat == 0.0 {
        let v = rad.apply([c[0]; 3], rng)[0];
        [v; 3]
    } else {
        rad.apply(c, rng)
    }
}

/// Everything rendering the views needs, fixed for the pair.
struct Views<'a> {
    scene: &'a Scene,
    radiance: &'a [[f32; 3]],
    /// Disparity over the world grid (width `scene.w`).
    disp_w: &'a [f32],
    w: usize,
    h: usize,
    margin: usize,
    sat: f32,
    k: f32,
    gsd: f32,
    flat: f32,
    wall_dir_east: f32,
    wall_dir_west: f32,
}

/// The right view's z-buffer over one row, reused from row to row.
struct RowBuffers {
    zbest: Vec<f32>,
    csum: Vec<[f32; 3]>,
    cnt: Vec<u32>,
    row_col: Vec<[f32; 3]>,
}

/// Both views, the ground truth and the occlusion mask.
struct Rendered {
    left: Vec<f32>,
    right: Vec<f32>,
    disp: Vec<f32>,
    occluded: Vec<bool>,
}

impl Views<'_> {
    fn render(
        &self,
        (left_rad, right_rad): (&Radiometry, &Radiometry),
        (noise_l, noise_r): (&mut ChaCha8Rng, &mut ChaCha8Rng),
    ) -> Rendered {
        let (w, h, margin) = (self.w, self.h, self.margin);
        let (ww, disp_w, sat) = (self.scene.w, self.disp_w, self.sat);
        let mut out = Rendered {
            left: Vec::with_capacity(w * h * 3),
            right: vec![0.0f32; w * h * 3],
            disp: vec![INVALID_DISP; w * h],
            occluded: vec![false; w * h],
        };
        let mut buf = RowBuffers {
            zbest: vec![f32::MIN; w],
            csum: vec![[0.0f32; 3]; w],
            cnt: vec![0u32; w],
            row_col: vec![[0.0f32; 3]; w],
        };
        for y in 0..h {
            let row = y * ww;
            let (left, disp) = (&mut out.left, &mut out.disp);
            let radiance = self.radiance;
            // Left view and ground truth.
            for x in 0..w {
                let i = row + margin + x;
                left.extend_from_slice(&grey(sat, radiance[i], left_rad, noise_l));
                let d = disp_w[i];
                let xr = x as f32 - d;
                if xr >= 0.0 && xr <= (w - 1) as f32 {
                    disp[y * w + x] = d;
                }
            }
            self.splat_row(row, &mut buf);
            self.fill_holes(y, &mut buf);
            let right = &mut out.right;
            for x in 0..w {
                let v = grey(sat, buf.row_col[x], right_rad, noise_r);
                right[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&v);
            }
            self.occlusion_row(y, &buf, &mut out);
        }
        out
    }

    /// Forward splat of world row `row` into the right view's z-buffer, in which the higher
    /// point (nearer to the satellite) wins, then the mean colour of each right pixel.
    fn splat_row(&self, row: usize, buf: &mut RowBuffers) {
        let (w, margin, ww) = (self.w, self.margin, self.scene.w);
        let (disp_w, scene, radiance) = (self.disp_w, self.scene, self.radiance);
        let RowBuffers {
            zbest,
            csum,
            cnt,
            row_col,
        } = buf;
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
    }

    /// Holes: walls seen only from the right view, in row `y`.
    fn fill_holes(&self, y: usize, buf: &mut RowBuffers) {
        let (w, k, gsd, flat) = (self.w, self.k, self.gsd, self.flat);
        let (wall_dir_east, wall_dir_west) = (self.wall_dir_east, self.wall_dir_west);
        let RowBuffers {
            zbest,
            cnt,
            row_col,
            ..
        } = buf;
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
    }

    /// Occlusion in row `y`: the right pixel at the match was won by something higher.
    fn occlusion_row(&self, y: usize, buf: &RowBuffers, out: &mut Rendered) {
        let (w, margin, row) = (self.w, self.margin, y * self.scene.w);
        let (disp_w, scene) = (self.disp_w, self.scene);
        let (zbest, cnt) = (&buf.zbest, &buf.cnt);
        let (disp, occluded) = (&out.disp, &mut out.occluded);
        for x in 0..w {
            let i = row + margin + x;
            let xr = (x as f32 - disp_w[i]).round();
            if xr >= 0.0 && xr < w as f32 && disp[y * w + x] != INVALID_DISP {
                let j = xr as usize;
                occluded[y * w + x] = cnt[j] > 0 && zbest[j] > scene.height[i] + TOL;
            }
        }
    }
}
