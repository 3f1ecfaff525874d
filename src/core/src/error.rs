//! The library's one error type.

use std::path::{Path, PathBuf};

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
    /// A name that is not one of a fixed set (a dataset format, ...).
    #[error("unknown {kind} '{name}' (expected {expected})")]
    UnknownName {
        /// What kind of name it is.
        kind: &'static str,
        /// The name given.
        name: String,
        /// The accepted names, in prose.
        expected: &'static str,
    },
    /// A dataset folder that does not follow its layout (missing folders, unpaired files).
    #[error("{}: {reason}", path.display())]
    Layout {
        /// The folder or file concerned.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// An in-memory image whose values do not match its size, or a size no file can hold.
    #[error("{}: {reason}", path.display())]
    Raster {
        /// The file being read or written.
        path: PathBuf,
        /// What does not fit.
        reason: String,
    },
    /// The `tiff` encoder failed on a whole-image write.
    #[error("{}: TIFF encoding failed: {source}", path.display())]
    TiffEncode {
        /// The file being written.
        path: PathBuf,
        /// The encoder's error.
        source: tiff::TiffError,
    },
    /// The PNG encoder failed.
    #[error("{}: PNG encoding failed: {source}", path.display())]
    PngEncode {
        /// The file being written.
        path: PathBuf,
        /// The encoder's error.
        source: image::ImageError,
    },
    /// A window request that selects no pixel of a streamed image.
    #[error("empty window {x0}..{x1} x {y0}..{y1}")]
    EmptyWindow {
        /// First column.
        x0: usize,
        /// Column after the last.
        x1: usize,
        /// First row.
        y0: usize,
        /// Row after the last.
        y1: usize,
    },
    /// A streamed chunk asked for columns it does not hold (an internal invariant).
    #[error("chunk {cx},{cy} has no columns in {x0}..{x1}")]
    ChunkColumns {
        /// Chunk column.
        cx: usize,
        /// Chunk row.
        cy: usize,
        /// First column asked for.
        x0: usize,
        /// Column after the last asked for.
        x1: usize,
    },
    /// A streaming writer used against its contract (sizes, order, overlap, unfinished output).
    #[error("{}: {reason}", path.display())]
    Writer {
        /// The output file.
        path: PathBuf,
        /// What was wrong with the call.
        reason: String,
    },
    /// A model folder's manifest lists a file the folder does not hold.
    #[error("model folder {} lists {file} but the file is missing", dir.display())]
    ManifestMissing {
        /// The model folder.
        dir: PathBuf,
        /// The listed file name.
        file: String,
    },
    /// A model file whose sha256 differs from the manifest's.
    #[error("{}: sha256 {got} does not match model.json ({want})", path.display())]
    Checksum {
        /// The file concerned.
        path: PathBuf,
        /// The checksum of its bytes.
        got: String,
        /// The checksum the manifest lists.
        want: String,
    },
    /// A library function called with arguments it cannot work with.
    #[error("{function}: {reason}")]
    Argument {
        /// The function called.
        function: &'static str,
        /// What is wrong with the arguments.
        reason: String,
    },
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

    /// A [`Error::Decode`] for `path`.
    pub fn decode(path: &Path, msg: impl Into<String>) -> Self {
        Error::Decode {
            path: path.to_path_buf(),
            msg: msg.into(),
        }
    }

    /// An [`Error::Unsupported`] for `path`.
    pub(crate) fn unsupported(path: &Path, msg: impl Into<String>) -> Self {
        Error::Unsupported {
            path: path.to_path_buf(),
            msg: msg.into(),
        }
    }

    /// A decoder error of the `tiff` crate, sorted into unsupported (valid TIFF we do not read,
    /// or over the decoding limit, described by `limit`) and undecodable (corrupt, truncated),
    /// so callers can tell a user's format choice from a damaged file.
    pub(crate) fn tiff_decode(path: &Path, e: tiff::TiffError, limit: &str) -> Self {
        match e {
            tiff::TiffError::UnsupportedError(u) => Error::unsupported(path, u.to_string()),
            tiff::TiffError::LimitsExceeded => Error::unsupported(path, limit),
            other => Error::decode(path, other.to_string()),
        }
    }
}
