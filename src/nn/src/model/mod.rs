//! The core stereo model (docs/DESIGN.md §3): shared multi-scale features, a concatenation +
//! group-wise correlation cost volume over the signed disparity range, 3-D aggregation and
//! soft-argmin with uncertainty, refined by two cascade stages.

mod aggregation;
mod cascade;
mod features;
mod full_refine;
mod stage;

#[cfg(test)]
mod tests;

pub use aggregation::{Aggregation, RefineAggregation};
pub use cascade::{CoreModel, CoreOutput, StageOutput};
pub use features::{FeatureNet, StageFeatures};
pub use full_refine::{FullRefine, ZERO_INIT};
pub use stage::RefineStage;

/// Names of the core graph's optional standardisation inputs ([1, 3] = mean, std, w) for the
/// left and the right view; see [`CoreModel::to_onnx`].
pub use cbem_core::contract::STATS_INPUTS;
