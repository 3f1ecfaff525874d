//! The runner's one error type. Every variant renders as one line that says what failed and, where
//! the user can fix it, how.

use std::path::PathBuf;

/// Hint appended to every "no usable onnxruntime" message, because that is the one failure a fresh
/// checkout always hits first.
pub const ORT_HINT: &str = "run scripts/setup-ort.sh or pass --ort-lib PATH";

/// Everything that can go wrong in `cbem-run`.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Reading or writing rasters, datasets or the model manifest failed (`cbem`'s own error).
    #[error(transparent)]
    Data(#[from] cbem_core::Error),
    /// No onnxruntime library at any of the default places.
    #[error("no onnxruntime library found (searched {searched}); {hint}", hint = ORT_HINT)]
    OrtNotFound {
        /// The places looked at, in order, already joined for display.
        searched: String,
    },
    /// An explicitly named onnxruntime library (flag or environment) does not exist.
    #[error("onnxruntime library {} (from {origin}) does not exist; {hint}", path.display(), hint = ORT_HINT)]
    OrtMissing {
        /// The path that was named.
        path: PathBuf,
        /// Where the path came from (`--ort-lib`, `ORT_DYLIB_PATH`).
        origin: &'static str,
    },
    /// A file was found but cannot be used as onnxruntime (not a library, wrong library, too old).
    #[error("onnxruntime library {}: {msg}; {hint}", path.display(), hint = ORT_HINT)]
    OrtLoad {
        /// The library file.
        path: PathBuf,
        /// Why it cannot be used.
        msg: String,
    },
    /// onnxruntime reported an error while building a session or running a graph.
    #[error("{context}: {msg}")]
    Ort {
        /// What the runner was doing.
        context: String,
        /// onnxruntime's message.
        msg: String,
    },
    /// A model folder that is missing, incomplete, or whose graph breaks the core-model contract.
    #[error("model {}: {msg}", dir.display())]
    Model {
        /// The model folder.
        dir: PathBuf,
        /// What is wrong with it.
        msg: String,
    },
    /// Bad command-line arguments or arguments that do not fit together.
    #[error("{0}")]
    Usage(String),
    /// A file or folder operation of the runner itself failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or folder concerned.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
}

/// The runner's result alias.
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// Wraps an onnxruntime error with what the runner was doing when it happened.
    pub fn ort<R>(context: impl Into<String>, e: ort::Error<R>) -> Self {
        Error::Ort {
            context: context.into(),
            msg: e.message().to_string(),
        }
    }

    /// A model-folder error.
    pub fn model(dir: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        Error::Model {
            dir: dir.into(),
            msg: msg.into(),
        }
    }

    /// The error as exactly one line, because onnxruntime's messages sometimes span several and the
    /// CLI promises one line per error.
    pub fn one_line(&self) -> String {
        let text = self.to_string();
        let parts: Vec<&str> = text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .collect();
        parts.join(" | ")
    }
}
