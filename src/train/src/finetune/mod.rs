//! Step 3 of the routine: the core fine-tuned with a self-supervised loss masked by the frozen
//! CBEM's score, with early stop (docs/DESIGN.md §5-6).

pub mod config;
pub mod selfsup;
pub mod train;

pub use config::{FinetuneConfig, FinetuneRunConfig};
pub use selfsup::{selfsup_loss, trust_mask};
pub use train::{finetune, FinetuneOptions, FinetuneSummary};
