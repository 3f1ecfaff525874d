//! cbem-stereo's candle side of the network: layers that each carry their ONNX emission, the
//! cascaded core model, and the unsupervised losses.

pub mod config;
pub mod init;
pub mod loss;
pub mod model;
pub mod nn;
pub mod ops;
