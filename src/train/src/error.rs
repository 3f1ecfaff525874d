//! The training side's one error type. Messages are one line and never name a command-line flag;
//! the `cbem` CLI adds the flag where it helps (docs/DESIGN.md §9, "Errors").

use std::path::PathBuf;

/// Everything that can go wrong while training, fine-tuning or exporting.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Data, manifest or file errors from the candle-free core.
    #[error(transparent)]
    Core(#[from] cbem_core::Error),
    /// A network configuration that cannot be built.
    #[error(transparent)]
    Nn(#[from] cbem_nn::Error),
    /// An error from candle.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// Writing an ONNX graph failed.
    #[error("ONNX export: {0}")]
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
    /// A weights or optimizer-state file could not be read, written or matched to the model.
    #[error("{}: {source}", path.display())]
    Weights {
        /// The safetensors file.
        path: PathBuf,
        /// candle's error.
        source: candle_core::Error,
    },
    /// A checkpoint that is readable but does not fit the run.
    #[error("{}: {reason}", path.display())]
    Checkpoint {
        /// The checkpoint file.
        path: PathBuf,
        /// What does not fit.
        reason: String,
    },
    /// A fresh run was asked for in a folder that already holds one.
    #[error("{} already holds a run", dir.display())]
    RunExists {
        /// The run folder.
        dir: PathBuf,
    },
    /// A run was resumed with a configuration that differs from the one it was started with.
    #[error("{}: the {what} configuration differs from the run's", dir.display())]
    ConfigChanged {
        /// The run folder.
        dir: PathBuf,
        /// Which part changed ("model", "CBEM", "fine-tuning").
        what: &'static str,
    },
    /// The run to start from (or fine-tune) has another model configuration.
    #[error("{}: its model configuration differs from this run's", run.display())]
    InitMismatch {
        /// The run folder started from.
        run: PathBuf,
    },
    /// The loss stopped being finite.
    #[error("{what} became {value} at step {step}; lower the learning rate")]
    Diverged {
        /// Which loss.
        what: &'static str,
        /// The 0-based step.
        step: usize,
        /// Its value.
        value: f32,
    },
    /// A schedule the trainer cannot run.
    #[error("training schedule: {reason}")]
    Schedule {
        /// What is wrong with it.
        reason: String,
    },
    /// A data set the step cannot train on.
    #[error("{}: {reason}", path.display())]
    Data {
        /// The data folder.
        path: PathBuf,
        /// What is missing or wrong.
        reason: String,
    },
    /// A labelled pair without ground truth.
    #[error("{pair}: no ground truth")]
    NoGroundTruth {
        /// The pair's name.
        pair: String,
    },
    /// A step that needs the core cascade got a single-stage core.
    #[error("{what} needs a cascaded core (preset tiny3, small or paper)")]
    NeedsCascade {
        /// The step.
        what: &'static str,
    },
    /// The CBEM step of the routine has no labelled pairs.
    #[error("the cbem stage needs labelled pairs")]
    NeedsLabelled,
    /// The pretrain step of the routine has no labelled pairs to pretrain on.
    #[error("the pretrain stage needs labelled pairs (synthetic pairs with ground truth)")]
    NeedsPretrainData,
    /// A routine step whose input step has not finished.
    #[error("the {step} step has not finished ({} is missing); run it first", missing.display())]
    NotFinished {
        /// The unfinished step.
        step: &'static str,
        /// Its missing final weights.
        missing: PathBuf,
    },
    /// An unknown routine step name.
    #[error("unknown stage {name:?} (expected pretrain, core, cbem or finetune)")]
    UnknownStage {
        /// The name given.
        name: String,
    },
    /// A routine step list that is empty or repeats a step.
    #[error("stages: {reason}")]
    Stages {
        /// What is wrong with the list.
        reason: String,
    },
    /// A model folder without core weights to check a CBEM run against.
    #[error("{}: model.json lists no core weights to check the CBEM run's core against", model_dir.display())]
    NoCoreWeights {
        /// The model folder.
        model_dir: PathBuf,
    },
    /// A model folder whose core is not the one CBEM was trained on.
    #[error("{}: its core weights differ from those of {}, the core CBEM was trained on (or fine-tuned under it)", model_dir.display(), core_run.display())]
    CoreMismatch {
        /// The model folder.
        model_dir: PathBuf,
        /// The core run CBEM names.
        core_run: PathBuf,
    },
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
