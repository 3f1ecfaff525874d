//! `cbem-run`: the standalone onnxruntime runner for cbem-stereo models.
//!
//! It never depends on candle: it shares only the candle-free part of `cbem` (raster and dataset
//! I/O, metrics, the model manifest, the graph contract) and runs the exported ONNX graphs with
//! onnxruntime, loaded at run time from a shared library (see [`ort::library`]).
//!
//! Dependencies run one way: [`cli`] -> [`eval`] -> [`infer`] -> [`post`] -> [`ort`], with
//! [`preview`] and [`error`] used throughout; the tiling, fusion and post-filter design is
//! docs/DESIGN.md §8.

#![warn(missing_docs)]

pub mod cli;
pub mod error;
pub mod eval;
pub mod infer;
pub mod ort;
pub mod post;
pub mod preview;

pub use error::{Error, Result};
