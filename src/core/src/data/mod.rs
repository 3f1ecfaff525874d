//! Data layer: raster and disparity I/O, dataset listing, augmentation and the synthetic
//! VHR stereo generator. Candle-free, so the runner shares exactly the same reading and
//! normalisation code as training.

pub mod augment;
pub mod dataset;
pub mod raster;
pub mod synth;

pub use augment::{random_crop, PhotometricAug};
pub use dataset::{detect_format, list_pairs, load_sample, Format, PairPaths, StereoSample};
pub use raster::{
    colorize, read_disparity, read_raster, write_disparity_tiff, write_gray_png, write_png_rgb,
    write_raster_png, write_raster_tiff, GeoTags, Plane, Raster, INVALID_DISP,
};
pub use synth::{domain, generate_pair, write_us3d, SynthConfig, SynthPair};
