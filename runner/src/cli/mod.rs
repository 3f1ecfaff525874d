//! The `cbem-run` command line: clap structs, their mapping to the library's jobs, the printing
//! of reports, and the flag names in error messages. Nothing below `cli` depends on it.

pub mod args;
pub mod dev;
pub mod names;
pub mod run;

pub use args::{Cli, Command, EvalArgs, InferArgs, PostArgs};
pub use names::message;
pub use run::run;
