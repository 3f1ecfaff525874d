//! Everything that talks to onnxruntime: finding and loading the library, building sessions on a
//! model folder's graphs, checking them against the graph contract, and running them.

mod contract;
pub mod conv_op;
pub mod engine;
pub mod folder;
pub mod library;
pub mod rewrite;
pub mod spent;

pub use engine::{Conv3dKernel, Engine, ViewStats};
pub use folder::{default_model_dir, PROJECT_ROOT};
pub use library::{init, locate, LibSource, Located, ENV_VAR, PROJECT_ORT_DIR};
pub use spent::{GraphSpend, Spent};
