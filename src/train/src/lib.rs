//! cbem-stereo's training: the three steps of the paper's routine, their run folders and
//! checkpoints, and export of trained weights to model folders.

pub mod bench;
pub mod cbem;
pub mod error;
pub mod exporter;
pub mod finetune;
pub mod plot;
pub mod routine;
pub mod train;

pub use error::{Error, Result};
