//! The training side's one error type.

use std::path::PathBuf;

/// Everything that can go wrong while training, fine-tuning or exporting.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Data, manifest or file errors from the candle-free core.
    #[error(transparent)]
    Core(#[from] cbem_core::Error),
    /// An error from candle.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// Writing an ONNX graph failed.
    #[error(transparent)]
    Export(#[from] cbem_export::Error),
    /// A file could not be opened, read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file concerned.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A JSON document could not be parsed or written.
    #[error("{}: {source}", path.display())]
    Json {
        /// The file concerned.
        path: PathBuf,
        /// The underlying error.
        source: serde_json::Error,
    },
    /// Bad arguments or configuration.
    #[error("{0}")]
    Invalid(String),
}

/// The training side's result alias.
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// Wraps an I/O error with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}
