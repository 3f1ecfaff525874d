//! cbem-stereo's candle side of the network: layers that each carry their ONNX emission, the
//! cascaded core model, and the unsupervised losses.

#![warn(missing_docs)]

pub mod cbem;
pub mod config;
pub mod error;
pub mod init;
pub mod layers;
pub mod loss;
pub mod model;
pub mod ops;

pub use error::{Error, Result};
