//! cbem-stereo's candle-free core: the shared contract, images and their file formats (PNG,
//! PFM, TIFF whole and streamed), datasets, the synthetic generator, metrics and the model
//! manifest, shared by training and the onnxruntime runner.

#![warn(missing_docs)]

#[cfg(feature = "cli")]
pub mod cli;
pub mod contract;
pub mod dataset;
pub mod error;
pub mod fsutil;
pub mod io;
pub mod manifest;
pub mod mask;
pub mod metrics;
pub mod plane;
pub mod progress;
pub mod raster;
pub mod synth;
pub mod sys;
pub mod viz;

pub use error::{Error, Result};
