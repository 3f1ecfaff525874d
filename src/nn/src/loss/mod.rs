//! Unsupervised losses (docs/DESIGN.md §4): appearance (SSIM + L1), census and edge-aware
//! smoothness, the forward-backward occlusion mask and the sum over the cascade's stages.
//! Images are [B, 1, H, W] intensities in [0, 1]; disparities [B, 1, H, W] in pixels.

mod appearance;
mod census;
mod config;
mod occlusion;
mod smoothness;
mod total;

#[cfg(test)]
mod tests;

pub use appearance::{appearance, dssim, masked_mean};
pub use census::{census_mask, census_penalty, census_term, census_transform, CENSUS_RADIUS};
pub use config::{LossConfig, CASCADE_CENSUS_WEIGHT, CASCADE_SMOOTH_WEIGHT};
pub use occlusion::occlusion_mask;
pub use smoothness::smoothness;
pub use total::{
    area_down, cascade, mask_fraction, smooth_l1, supervised, unsupervised, unsupervised_masked,
    LossParts,
};
