//! File formats: reading by signature, PNG, PFM and TIFF (whole-image and streaming).

pub mod pfm;
pub mod png;
pub mod read;
pub mod tiff;

#[cfg(test)]
mod tests;

pub use pfm::write_pfm;
pub use png::{write_png_rgb, write_raster_png};
pub use read::{read_disparity, read_raster};
