//! Step 4 of the pipeline: trained run folders -> model folders of ONNX graphs, weights and a
//! manifest, which the runner executes.

pub mod cbem;
pub mod model_folder;

pub use self::cbem::export_cbem;
pub use self::model_folder::{export_run, reemit_core, INPUT_DESCRIPTION};
