//! The scene over the world grid: height, albedo and lighting per pixel, which both views are
//! rendered from.

/// The scene's per-pixel surface, row-major over `w` x `h`.
pub(crate) struct Scene {
    pub(crate) w: usize,
    pub(crate) h: usize,
    pub(crate) height: Vec<f32>,
    pub(crate) albedo: Vec<[f32; 3]>,
    /// n . s before cast shadows (0 where the surface faces away from the sun).
    pub(crate) direct: Vec<f32>,
    /// Rough surface class: drives texture contrast.
    pub(crate) class: Vec<u8>,
}

/// Surface class of bare ground and streets.
pub(crate) const GROUND: u8 = 0;
/// Surface class of roofs (trees are not planted inside them).
pub(crate) const ROOF: u8 = 2;
/// Surface class of tree crowns.
pub(crate) const TREE: u8 = 3;
