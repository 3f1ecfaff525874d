//! Streaming raster I/O for scenes of any size.

pub mod stream;
pub mod tiffout;
