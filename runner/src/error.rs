//! The runner's one error type.
//!
//! Every variant keeps what failed as data (and the underlying error as its source), so that a
//! front end can word the message in its own terms: the library never names a command-line flag,
//! and [`Naming`] is how the CLI puts its flag names into the same sentences. Every message is one
//! line that says what failed and, where the user can fix it, how.

use std::fmt;
use std::path::{Path, PathBuf};

/// A job parameter that the library checks; front ends name it in their own words.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Param {
    /// Interior tile side.
    Tile,
    /// Radius of the weighted-median post-filter.
    FilterRadius,
    /// Intensity scale of the post-filter's weights.
    FilterSigma,
    /// Left-right consistent support of the post-filter.
    LrSupport,
    /// onnxruntime intra-op threads.
    Threads,
    /// Input scales the core runs at.
    Scales,
}

/// What is wrong with a [`Param`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ParamProblem {
    /// A positive number was needed.
    NotPositive(f32),
    /// Above what the runner supports (in px).
    AboveMax {
        /// The value given.
        got: usize,
        /// The largest supported value.
        max: usize,
    },
    /// Below the model's minimum input size.
    BelowModelMinimum {
        /// The value given.
        got: usize,
        /// The model's minimum.
        min: usize,
    },
    /// Zero where at least 1 is needed.
    Zero,
    /// Only meaningful with the post-filter switched on.
    NeedsFilter,
    /// An empty list.
    Empty,
    /// One graph run with this value needs more memory than the process can get.
    Memory {
        /// Estimated need, MiB (a lower bound).
        need_mib: u64,
        /// Available, MiB.
        avail_mib: u64,
    },
}

/// Where an explicitly named onnxruntime library path came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LibOrigin {
    /// The caller named it (the CLI: its library argument).
    Explicit,
    /// This environment variable.
    EnvVar(&'static str),
}

/// Which output file an [`Error::Output`] concerns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutputKind {
    /// The disparity TIFF.
    Disparity,
    /// The error-score TIFF.
    Score,
    /// The right-view disparity TIFF.
    RightDisparity,
    /// The left-right consistency mask.
    LrMask,
    /// The colour preview PNG.
    Preview,
    /// The evaluation report JSON.
    Report,
}

/// Why an output cannot be written; checked before any expensive work.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum OutputProblem {
    /// The folder it would go into does not exist.
    MissingFolder(PathBuf),
    /// The name is that of an existing folder.
    IsFolder,
    /// Another output of the same run names the same file.
    SameFileAs(OutputKind),
    /// It would overwrite one of the run's inputs.
    OverwritesInput,
    /// It exists and is not a regular file (a FIFO, a device node, a symbolic link, a socket),
    /// which the rename into place would replace.
    NotRegular(&'static str),
}

/// A requested disparity range that cannot be searched.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RangeError {
    /// Minimum not below maximum (or not finite).
    Empty {
        /// Requested [min, max).
        range: (f32, f32),
    },
    /// Wider than the model's range.
    TooWide {
        /// Requested [min, max).
        range: (f32, f32),
        /// The model's [min, max).
        model: (f32, f32),
    },
    /// Fits in width but not after rounding the shift to whole pixels.
    Unaligned {
        /// Requested [min, max).
        range: (f32, f32),
        /// The model's [min, max).
        model: (f32, f32),
        /// The whole-pixel shift tried.
        shift: i64,
    },
    /// A range with an end farther from 0 than the scene is wide: no pixel can match there.
    OutsideScene {
        /// Requested [min, max).
        range: (f32, f32),
        /// Scene width.
        width: usize,
    },
    /// An evaluation range with minimum not below maximum.
    EvalEmpty {
        /// Requested [min, max).
        range: (f32, f32),
    },
}

/// Everything that can go wrong in `cbem-run`.
#[derive(Debug)]
pub enum Error {
    /// Reading or writing rasters, datasets or the model manifest failed (`cbem`'s own error).
    Data(cbem_core::Error),
    /// No onnxruntime library at any of the default places.
    OrtNotFound {
        /// The environment variable looked at after the explicit path.
        env_var: &'static str,
        /// The default places looked at then, in order.
        searched: Vec<PathBuf>,
    },
    /// An explicitly named onnxruntime library (argument or environment) does not exist.
    OrtMissing {
        /// The path that was named.
        path: PathBuf,
        /// Where the path came from.
        origin: LibOrigin,
    },
    /// A file was found but cannot be used as onnxruntime (not a library, wrong library, too old).
    OrtLoad {
        /// The library file.
        path: PathBuf,
        /// Why it cannot be used.
        reason: String,
    },
    /// onnxruntime reported an error while building a session or running a graph.
    Ort {
        /// What the runner was doing.
        context: String,
        /// onnxruntime's error.
        source: ort::Error,
    },
    /// A model folder that is missing, incomplete, or whose graph breaks the core-model contract.
    Model {
        /// The model folder.
        dir: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// No model folder was named and none of the default ones exists.
    NoDefaultModel {
        /// The folders looked at, in order.
        tried: Vec<PathBuf>,
    },
    /// Views smaller than the model accepts.
    InputTooSmall {
        /// Input width.
        width: usize,
        /// Input height.
        height: usize,
        /// The model folder.
        model: PathBuf,
        /// The model's minimum side.
        min: usize,
    },
    /// Planes handed to the engine that do not fit together (a caller's mistake, not the user's).
    Mismatch(String),
    /// A job parameter outside what the runner supports.
    Param {
        /// Which parameter.
        param: Param,
        /// What is wrong with it.
        problem: ParamProblem,
    },
    /// A disparity range that cannot be searched or evaluated.
    Range(RangeError),
    /// An output that cannot be written.
    Output {
        /// Which output.
        output: OutputKind,
        /// Its path.
        path: PathBuf,
        /// Why not.
        problem: OutputProblem,
    },
    /// An evaluation pair without ground truth.
    NoGroundTruth {
        /// The pair's name.
        pair: String,
    },
    /// A JSON report could not be rendered.
    Json(serde_json::Error),
    /// A file or folder operation of the runner itself failed.
    Io {
        /// The file or folder concerned.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
}

/// The runner's result alias.
pub type Result<T> = std::result::Result<T, Error>;

impl From<cbem_core::Error> for Error {
    fn from(e: cbem_core::Error) -> Self {
        Error::Data(e)
    }
}

impl From<serde_json::Error> for Error {
    fn from(e: serde_json::Error) -> Self {
        Error::Json(e)
    }
}

/// How messages name what a user sets. The library's own wording ([`PlainNames`]) says what a
/// thing is; a front end substitutes its own handles (the CLI: its flags) without rewording.
pub trait Naming {
    /// A job parameter.
    fn param(&self, p: Param) -> &'static str;
    /// An output file.
    fn output(&self, o: OutputKind) -> &'static str;
    /// An onnxruntime library named explicitly (not through the environment).
    fn explicit_library(&self) -> &'static str;
    /// How to provide onnxruntime, appended to every "no usable onnxruntime" message.
    fn ort_hint(&self) -> &'static str;
    /// What to do about a range error.
    fn range_hint(&self, e: &RangeError) -> Option<&'static str>;
    /// Naming a model folder.
    fn model_choice(&self) -> &'static str;
}

/// The library's own wording, used by `Display`.
pub struct PlainNames;

impl Naming for PlainNames {
    fn param(&self, p: Param) -> &'static str {
        match p {
            Param::Tile => "tile size",
            Param::FilterRadius => "post-filter radius",
            Param::FilterSigma => "post-filter sigma",
            Param::LrSupport => "left-right support",
            Param::Threads => "thread count",
            Param::Scales => "input scales",
        }
    }

    fn output(&self, o: OutputKind) -> &'static str {
        match o {
            OutputKind::Disparity => "disparity output",
            OutputKind::Score => "score output",
            OutputKind::RightDisparity => "right disparity output",
            OutputKind::LrMask => "lr mask output",
            OutputKind::Preview => "preview output",
            OutputKind::Report => "report output",
        }
    }

    fn explicit_library(&self) -> &'static str {
        "explicit path"
    }

    fn ort_hint(&self) -> &'static str {
        "run scripts/setup-ort.sh or name the library explicitly"
    }

    fn range_hint(&self, e: &RangeError) -> Option<&'static str> {
        match e {
            RangeError::Empty { .. } => Some("its minimum must be below its maximum"),
            RangeError::TooWide { .. } => Some("narrow it"),
            _ => None,
        }
    }

    fn model_choice(&self) -> &'static str {
        "no model folder given"
    }
}

impl Error {
    /// Wraps an onnxruntime error with what the runner was doing when it happened.
    pub fn ort(context: impl Into<String>, e: impl Into<ort::Error>) -> Self {
        Error::Ort {
            context: context.into(),
            source: e.into(),
        }
    }

    /// A model-folder error.
    pub fn model(dir: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        Error::Model {
            dir: dir.into(),
            reason: reason.into(),
        }
    }

    /// The message in `names`' wording (`Display` uses [`PlainNames`]).
    pub fn render(&self, names: &dyn Naming) -> String {
        match self {
            Error::Data(e) => e.to_string(),
            Error::OrtNotFound { env_var, searched } => {
                let searched: Vec<String> =
                    searched.iter().map(|p| p.display().to_string()).collect();
                format!(
                    "no onnxruntime library found (searched {}, {}, {}); {}",
                    names.explicit_library(),
                    env_var,
                    searched.join(", "),
                    names.ort_hint()
                )
            }
            Error::OrtMissing { path, origin } => format!(
                "onnxruntime library {} (from {}) does not exist; {}",
                path.display(),
                match origin {
                    LibOrigin::Explicit => names.explicit_library(),
                    LibOrigin::EnvVar(v) => v,
                },
                names.ort_hint()
            ),
            Error::OrtLoad { path, reason } => format!(
                "onnxruntime library {}: {reason}; {}",
                path.display(),
                names.ort_hint()
            ),
            Error::Ort { context, source } => format!("{context}: {}", source.message()),
            Error::Model { dir, reason } => format!("model {}: {reason}", dir.display()),
            Error::NoDefaultModel { tried } => {
                let tried: Vec<String> = tried.iter().map(|p| p.display().to_string()).collect();
                format!(
                    "{} and no default model folder found (tried {})",
                    names.model_choice(),
                    tried.join(", ")
                )
            }
            Error::InputTooSmall {
                width,
                height,
                model,
                min,
            } => format!(
                "input is {width}x{height} but model {} needs at least {min}x{min}",
                model.display()
            ),
            Error::Mismatch(what) => what.clone(),
            Error::Param { param, problem } => param_message(names, *param, *problem),
            Error::Range(e) => match names.range_hint(e) {
                Some(hint) => format!("{}; {hint}", range_fact(e)),
                None => range_fact(e),
            },
            Error::Output {
                output,
                path,
                problem,
            } => output_message(names, *output, path, problem),
            Error::NoGroundTruth { pair } => {
                format!("pair {pair}: no ground-truth disparity to evaluate against")
            }
            Error::Json(e) => format!("cannot render the JSON report: {e}"),
            Error::Io { path, source } => format!("{}: {source}", path.display()),
        }
    }

    /// The error as exactly one line in `names`' wording, because onnxruntime's messages sometimes
    /// span several and the CLI promises one line per error.
    pub fn one_line_with(&self, names: &dyn Naming) -> String {
        let text = self.render(names);
        let parts: Vec<&str> = text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .collect();
        parts.join(" | ")
    }

    /// [`Error::one_line_with`] in the library's own wording.
    pub fn one_line(&self) -> String {
        self.one_line_with(&PlainNames)
    }
}

fn param_message(names: &dyn Naming, param: Param, problem: ParamProblem) -> String {
    let p = names.param(param);
    match problem {
        ParamProblem::NotPositive(v) => format!("{p} must be a positive number, got {v}"),
        ParamProblem::AboveMax { got, max } => format!("{p} {got} is above the supported {max} px"),
        ParamProblem::BelowModelMinimum { got, min } => {
            format!("{p} {got} is below the model's minimum size {min}")
        }
        ParamProblem::Zero => format!("{p} must be at least 1"),
        ParamProblem::NeedsFilter => format!(
            "{p} needs the post-filter ({} > 0)",
            names.param(Param::FilterRadius)
        ),
        ParamProblem::Empty => format!("{p} list is empty"),
        ParamProblem::Memory { need_mib, avail_mib } => format!(
            "{p} needs at least {:.1} GiB for one graph run but {:.1} GiB are available; use a smaller {p}",
            need_mib as f64 / 1024.0,
            avail_mib as f64 / 1024.0
        ),
    }
}

fn range_fact(e: &RangeError) -> String {
    match *e {
        RangeError::Empty { range: (a, b) } => format!("disparity range [{a}, {b}) is empty"),
        RangeError::TooWide {
            range: (a, b),
            model: (mmin, mmax),
        } => format!(
            "disparity range [{a}, {b}) is {} px wide but the model searches at most {} px ([{mmin}, {mmax}))",
            b - a,
            mmax - mmin
        ),
        RangeError::Unaligned {
            range: (a, b),
            model: (mmin, mmax),
            shift,
        } => format!(
            "disparity range [{a}, {b}) does not fit the model's [{mmin}, {mmax}) after a whole-pixel shift of {shift}; make it at least 1 px narrower"
        ),
        RangeError::OutsideScene {
            range: (a, b),
            width,
        } => format!(
            "disparity range [{a}, {b}) reaches beyond the scene's width of {width} px, where no pixel can match"
        ),
        RangeError::EvalEmpty { range: (a, b) } => format!("evaluated range [{a}, {b}) is empty"),
    }
}

fn output_message(
    names: &dyn Naming,
    output: OutputKind,
    path: &Path,
    problem: &OutputProblem,
) -> String {
    let what = names.output(output);
    match problem {
        OutputProblem::MissingFolder(parent) => format!(
            "{what} {}: output folder {} does not exist",
            path.display(),
            parent.display()
        ),
        OutputProblem::IsFolder => {
            format!("{what} {} is a folder, not a file name", path.display())
        }
        OutputProblem::SameFileAs(other) => {
            format!("{what} and {} name the same file", names.output(*other))
        }
        OutputProblem::OverwritesInput => format!("{what} would overwrite an input"),
        OutputProblem::NotRegular(kind) => format!(
            "{what} {} exists and is {kind}; outputs replace only regular files",
            path.display()
        ),
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.render(&PlainNames))
    }
}

impl std::error::Error for Error {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Error::Data(e) => Some(e),
            Error::Ort { source, .. } => Some(source),
            Error::Json(e) => Some(e),
            Error::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}
