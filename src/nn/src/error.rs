//! The network side's error type: configurations that cannot build a network, and candle's own.

/// Everything that can go wrong while building or running a network.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A preset name that does not exist.
    #[error("unknown {family} preset {name:?} (expected {known})")]
    UnknownPreset {
        /// Which family of presets ("model", "CBEM", "training").
        family: &'static str,
        /// The name asked for.
        name: String,
        /// The names that exist, for the message.
        known: &'static str,
    },
    /// A configuration whose values the network cannot be built with.
    #[error("model configuration: {field}: {reason}")]
    Config {
        /// The offending field.
        field: &'static str,
        /// Why its value does not work.
        reason: String,
    },
    /// An error from candle.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
}

/// The network side's result alias.
pub type Result<T> = std::result::Result<T, Error>;
