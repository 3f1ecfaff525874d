//! The `eval` job: a labelled dataset through the model, measured against its ground truth.

pub mod report;
pub mod run;

pub use report::{EvalSummary, ScoreQuality};
pub use run::{eval, EvalJob};
