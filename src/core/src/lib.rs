//! cbem-stereo's candle-free core: the data layer, TIFF / PNG / PFM I/O, the synthetic generator,
//! metrics and the model manifest, shared by training and the onnxruntime runner.

pub mod contract;
pub mod data;
pub mod error;
pub mod fsutil;
pub mod io;
pub mod manifest;
pub mod metrics;
pub mod progress;
pub mod sys;

pub use error::{Error, Result};
