//! Buildings: blocks of lots between the streets, rectangles and L-shapes with flat, gabled or
//! hipped roofs and rooftop structures, rasterised into the scene.

use super::config::SynthConfig;
use super::ground::Grid;
use super::scene::{Scene, ROOF};
use super::sun::Sun;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Roof shape.
#[derive(Clone, Copy, PartialEq)]
pub(crate) enum Roof {
    Flat,
    Gabled,
    Hipped,
}

/// A box in street-grid coordinates (u, v, metres).
pub(crate) struct Block {
    pub(crate) cu: f32,
    pub(crate) cv: f32,
    pub(crate) a: f32,
    pub(crate) b: f32,
    pub(crate) base: f32,
    pub(crate) height: f32,
    pub(crate) roof: Roof,
    pub(crate) rise: f32,
    pub(crate) colour: [f32; 3],
    pub(crate) parapet: bool,
}

/// Roof colours, jittered per building.
pub(crate) const ROOF_COLOURS: [[f32; 3]; 7] = [
    [0.62, 0.62, 0.60],
    [0.50, 0.28, 0.22],
    [0.32, 0.32, 0.34],
    [0.72, 0.70, 0.64],
    [0.36, 0.42, 0.48],
    [0.55, 0.50, 0.42],
    [0.82, 0.82, 0.80],
];

/// What planning the lots of a world needs besides the random draws.
struct Planner<'a> {
    cfg: &'a SynthConfig,
    grid: &'a Grid,
    w: usize,
    h: usize,
    /// Terrain height (with cars), for each building's base.
    height: &'a [f32],
    roof_total: f32,
}

/// The buildings of a `w` x `h` world, enumerated block by block over the (u, v) extent of the
/// world rectangle.
pub(crate) fn plan_buildings(
    cfg: &SynthConfig,
    rng: &mut ChaCha8Rng,
    grid: &Grid,
    (w, h): (usize, usize),
    height: &[f32],
) -> Vec<Block> {
    let (bu, bv, sw) = (grid.bu, grid.bv, grid.sw);
    let corners = [
        (0.0, 0.0),
        (w as f32, 0.0),
        (0.0, h as f32),
        (w as f32, h as f32),
    ];
    let uvs: Vec<(f32, f32)> = corners.iter().map(|&(x, y)| grid.to_uv(x, y)).collect();
    let umin = uvs.iter().map(|p| p.0).fold(f32::MAX, f32::min);
    let umax = uvs.iter().map(|p| p.0).fold(f32::MIN, f32::max);
    let vmin = uvs.iter().map(|p| p.1).fold(f32::MAX, f32::min);
    let vmax = uvs.iter().map(|p| p.1).fold(f32::MIN, f32::max);
    let planner = Planner {
        cfg,
        grid,
        w,
        h,
        height,
        roof_total: (cfg.roof_mix.flat + cfg.roof_mix.gabled + cfg.roof_mix.hipped).max(1e-6),
    };
    let mut boxes: Vec<Block> = Vec::new();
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
                    planner.lot(rng, (&us, &vs), (li, lj), &mut boxes);
                }
            }
        }
    }
    boxes
}

impl Planner<'_> {
    /// The terrain height under grid point (u, v) (the rotation inverted, clamped to the world).
    fn terrain_at(&self, u: f32, v: f32) -> f32 {
        let (c, s, pu, pv, gsd) = self.grid.frame();
        let (w, h) = (self.w, self.h);
        let height = self.height;
        // Invert the rotation to find the pixel under (u, v).
        let (du, dv) = (u - pu, v - pv);
        let (px, py) = (c * du - s * dv, s * du + c * dv);
        let (x, y) = ((px / gsd) as isize, (py / gsd) as isize);
        let x = x.clamp(0, w as isize - 1) as usize;
        let y = y.clamp(0, h as isize - 1) as usize;
        height[y * w + x]
    }

    /// Builds on lot (li, lj) of a block cut at `us` x `vs`, with the probability of the
    /// domain's density.
    fn lot(
        &self,
        rng: &mut ChaCha8Rng,
        (us, vs): (&[f32], &[f32]),
        (li, lj): (usize, usize),
        boxes: &mut Vec<Block>,
    ) {
        let (cfg, roof_total) = (self.cfg, self.roof_total);
        if rng.random::<f32>() >= cfg.building_density {
            return;
        }
        let m = |rng: &mut ChaCha8Rng| 0.5 + 2.5 * rng.random::<f32>();
        let (la, lb) = (us[li] + m(rng), us[li + 1] - m(rng));
        let (ma, mb) = (vs[lj] + m(rng), vs[lj + 1] - m(rng));
        if lb - la < 5.0 || mb - ma < 5.0 {
            return;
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
        let base = self.terrain_at(base_u, base_v);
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
                let cu = base_u + (a - sa - 1.0).max(0.0) * (rng.random::<f32>() * 2.0 - 1.0);
                let cv = base_v + (b - sb - 1.0).max(0.0) * (rng.random::<f32>() * 2.0 - 1.0);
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

pub(crate) fn rasterise_box(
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
