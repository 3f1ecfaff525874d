//! Step 1 of the routine: the cascaded core trained without ground truth (docs/DESIGN.md §6).

pub mod loss;
pub mod run;
pub mod train;
pub mod validate;

pub use loss::forward_loss;
pub use run::{build_model, load_core, load_init, load_run, steps_done, RunConfig};
pub use train::{train, TrainOptions, TrainSummary};
pub use validate::{validate, ValReport};
