//! Building the whole scene of a pair: terrain, streets and cars, buildings, trees.

use super::buildings::{plan_buildings, rasterise_box};
use super::config::SynthConfig;
use super::ground::{ground_albedo, terrain_light, Grid, GroundTexture};
use super::noise::field;
use super::scene::{Scene, GROUND};
use super::sun::Sun;
use super::trees::plant_trees;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// The scene of a `w` x `h` world. The draws happen in a fixed order (field seeds, grid,
/// buildings, trees), which is what makes a pair reproducible from its seed and index.
pub(crate) fn build_scene(
    cfg: &SynthConfig,
    rng: &mut ChaCha8Rng,
    w: usize,
    h: usize,
    sun: &Sun,
) -> Scene {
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

    let grid = Grid::draw(cfg, rng, gsd);
    let texture = GroundTexture {
        tex: &tex,
        tex2: &tex2,
        mask: &mask,
    };
    let (albedo, cars) = ground_albedo(&grid, w, h, &texture, &seeds);
    let class = vec![GROUND; n];
    let mut direct = terrain_light(&height, w, h, gsd, sun);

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

    let boxes = plan_buildings(cfg, rng, &grid, (w, h), &height);
    for b in &boxes {
        rasterise_box(&mut scene, &mut height, b, grid.frame(), sun, &tex2);
    }
    plant_trees(cfg, rng, &mut scene, &mut height, sun, &tex2);
    scene.height = height;
    scene
}
