//! Everything done to the core's answers: the edge-aware weighted median, the left-right check
//! and its votes, resampling and scaled runs, and the fusion of several scales.

pub mod fusion;
pub mod lr;
pub mod median;
pub mod resample;
pub mod scale;
pub mod scaled;

pub use fusion::{predict, Prediction, ScaleChoice};
pub use lr::lr_check;
pub use median::WeightedMedian;
pub use scale::Scale;
pub use scaled::UpscaledPass;
