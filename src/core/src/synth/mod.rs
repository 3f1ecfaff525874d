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

mod buildings;
mod city;
pub mod config;
mod ground;
mod noise;
pub mod render;
pub mod retexture;
mod scene;
mod sun;
mod trees;
pub mod writer;

#[cfg(test)]
mod tests;

pub use config::{domain, RoofMix, SynthConfig, DOMAINS};
pub use render::{generate_pair, SynthPair};
pub use retexture::{retexture, RetextureConfig, Retextured};
pub use writer::write_us3d;
