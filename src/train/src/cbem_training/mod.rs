//! Step 2 of the routine: CBEM, the error predictor, trained on a few labelled pairs of another
//! domain with the core frozen (docs/DESIGN.md §5).

pub mod bce;
pub mod config;
pub mod data;
pub mod eval;
pub mod train;

pub use bce::bce_loss;
pub use config::{CbemConfig, CbemRunConfig, CbemTrainConfig};
pub use data::{load_labelled, prepare, Prepared};
pub use eval::{evaluate, CbemEval};
pub use train::{load_cbem_run, train_cbem, CbemTrainOptions, CbemTrainSummary};
