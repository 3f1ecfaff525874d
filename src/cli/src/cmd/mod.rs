//! One module per `cbem` command: its clap arguments and the mapping onto the libraries.

pub mod baseline;
pub mod bench;
pub mod cbem;
pub mod export;
pub mod finetune;
pub mod render;
pub mod schedule;
pub mod synth;
pub mod train;
