//! Run folders, checkpoints and resumable sessions, shared by every training step.

pub mod folder;
pub mod session;

pub use folder::{
    files, load_weights, read_json, save_tensors, var_tensors, write_json, Latest, RunFolder,
};
pub use session::{open, Log, Session, Start};
