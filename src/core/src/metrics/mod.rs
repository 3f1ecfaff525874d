//! Evaluation metrics: disparity accuracy (EPE, D1, bad1) and error-score quality (AUROC,
//! sparsification), as defined in docs/DESIGN.md §2: pooled over the valid pixels of a set,
//! plus the per-image mean.

pub mod disparity;
pub mod median;
pub mod pixel;
pub mod raised;
pub mod score;

pub use disparity::{DispStats, EvalReport};
pub use median::median;
pub use pixel::gt_valid;
pub use score::{auroc, oracle_sparsification, sparsification};
