//! The `infer` job: checking that a job fits together, planning the tiles, running the band loop
//! over a scene of any size, and reporting what was done.

pub mod job;
pub mod pipeline;
pub mod plan;
pub mod report;
pub mod run;
pub mod thumb;

pub use job::{Job, SceneStats, Settings, DEFAULT_MARGIN, DEFAULT_TILE};
pub use report::{InferReport, InferTimings};
pub use run::{infer, Matched, Matcher, SceneFacts, Views};
pub use thumb::PREVIEW_MAX;
