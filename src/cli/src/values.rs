//! The closed sets of values the `cbem` options take, as clap `ValueEnum`s: clap lists them in
//! `--help` and refuses anything else with its own error, before any work starts.

pub use cbem_core::cli::FormatArg;
use clap::ValueEnum;

/// Core model and schedule presets (`--preset`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PresetArg {
    /// Stage 1 only, seconds to train: the quick start and CI.
    Tiny,
    /// The tiny cascade (tests).
    Tiny3,
    /// The CPU default cascade.
    Small,
    /// The paper's widths and schedule.
    Paper,
    /// The small cascade's stage 1 alone.
    Small1,
    /// The paper cascade's stage 1 alone.
    Paper1,
}

impl PresetArg {
    /// The preset's name.
    pub fn name(self) -> &'static str {
        match self {
            PresetArg::Tiny => "tiny",
            PresetArg::Tiny3 => "tiny3",
            PresetArg::Small => "small",
            PresetArg::Paper => "paper",
            PresetArg::Small1 => "small1",
            PresetArg::Paper1 => "paper1",
        }
    }
}

/// CBEM presets (`--cbem-preset`, `train-cbem --preset`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum CbemPresetArg {
    /// About 48 k weights.
    Tiny,
    /// About 190 k weights.
    Small,
}

impl CbemPresetArg {
    /// The preset's name.
    pub fn name(self) -> &'static str {
        match self {
            CbemPresetArg::Tiny => "tiny",
            CbemPresetArg::Small => "small",
        }
    }
}

/// Steps of the routine (`--stages`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum StageArg {
    /// Supervised pretraining on synthetic pairs with ground truth.
    Pretrain,
    /// The core without ground truth.
    Core,
    /// CBEM on labelled pairs, core frozen.
    Cbem,
    /// The CBEM-masked fine-tuning.
    Finetune,
}

impl StageArg {
    /// The routine's step.
    pub fn stage(self) -> cbem_train::routine::Stage {
        use cbem_train::routine::Stage;
        match self {
            StageArg::Pretrain => Stage::Pretrain,
            StageArg::Core => Stage::Core,
            StageArg::Cbem => Stage::Cbem,
            StageArg::Finetune => Stage::Finetune,
        }
    }
}

/// Synthetic scene domains (`synth --domain`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DomainArg {
    /// The training default.
    CityA,
    /// Another sensor, sun and city: CBEM's labelled domain.
    CityB,
    /// Unseen by training, for evaluation.
    CityC,
}

impl DomainArg {
    /// The domain's name.
    pub fn name(self) -> &'static str {
        match self {
            DomainArg::CityA => "city-a",
            DomainArg::CityB => "city-b",
            DomainArg::CityC => "city-c",
        }
    }
}
