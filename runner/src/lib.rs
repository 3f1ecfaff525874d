//! `cbem-run`: the standalone onnxruntime runner for cbem-stereo models.
//!
//! It never depends on candle: it shares only the candle-free part of `cbem` (raster and dataset
//! I/O, metrics, the model manifest) and runs the exported ONNX graphs with onnxruntime, loaded at
//! run time from a shared library (see [`ortlib`]).

#![warn(missing_docs)]

pub mod cli;
pub mod dev;
pub mod error;
pub mod fusion;
pub mod model;
pub mod ortlib;
pub mod postfilter;
pub mod preview;
pub mod resample;
pub mod scene;
pub mod tiling;

pub use error::{Error, Result};
