//! The library's one error type.

use std::path::PathBuf;

/// Everything that can go wrong in the `cbem` library. Messages are one line and name the file.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be opened, read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file concerned.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A file exists but its content cannot be decoded (corrupt, truncated, not an image).
    #[error("{}: cannot decode: {msg}", path.display())]
    Decode {
        /// The file concerned.
        path: PathBuf,
        /// What the decoder said.
        msg: String,
    },
    /// A valid file in a layout, band count or bit depth the project does not support.
    #[error("{}: unsupported: {msg}", path.display())]
    Unsupported {
        /// The file concerned.
        path: PathBuf,
        /// What is unsupported.
        msg: String,
    },
    /// An image holds NaN or infinite pixels.
    #[error("{}: {count} non-finite pixel value(s), first at (x={x}, y={y})", path.display())]
    NonFinite {
        /// The file concerned.
        path: PathBuf,
        /// How many values are NaN or infinite.
        count: usize,
        /// Column of the first one.
        x: usize,
        /// Row of the first one.
        y: usize,
    },
    /// Two rasters that must agree in size do not.
    #[error("size mismatch: {what}: {a_w}x{a_h} vs {b_w}x{b_h}")]
    SizeMismatch {
        /// What was compared.
        what: String,
        /// First width.
        a_w: usize,
        /// First height.
        a_h: usize,
        /// Second width.
        b_w: usize,
        /// Second height.
        b_h: usize,
    },
    /// Bad arguments or configuration.
    #[error("{0}")]
    Invalid(String),
    /// A JSON document could not be parsed or written.
    #[error("{}: {source}", path.display())]
    Json {
        /// The file concerned.
        path: PathBuf,
        /// The underlying error.
        source: serde_json::Error,
    },
}

/// The library's result alias.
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
