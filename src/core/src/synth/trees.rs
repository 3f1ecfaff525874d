//! Trees: dome-shaped, leaf-textured crowns over the ground, never inside a taller roof.

use super::config::SynthConfig;
use super::noise::{uniform, value_noise};
use super::scene::{Scene, ROOF, TREE};
use super::sun::Sun;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Plants the domain's density of trees into `scene` and `height` (the scene's height while it
/// is being built); `tex2` is the fine texture that roughens the crowns.
pub(crate) fn plant_trees(
    cfg: &SynthConfig,
    rng: &mut ChaCha8Rng,
    scene: &mut Scene,
    height: &mut [f32],
    sun: &Sun,
    tex2: &[f32],
) {
    let (w, h) = (scene.w, scene.h);
    let gsd = cfg.gsd.max(0.05);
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
}
