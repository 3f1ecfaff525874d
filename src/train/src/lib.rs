//! cbem-stereo's training (docs/DESIGN.md §6): the three steps of the paper's routine on one
//! optimizer, one run-folder layout and one training loop, and export of trained weights to the
//! model folders the runner executes.

#![warn(missing_docs)]

pub mod batch;
pub mod bench;
pub mod cbem_training;
pub mod config;
pub mod core_training;
pub mod error;
pub mod export;
pub mod finetune;
pub mod optim;
pub mod plot;
pub mod routine;
pub mod run;
pub mod trainer;

pub use error::{Error, Result};
