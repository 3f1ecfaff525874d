//! The command-line side shared by `cbem` and `cbem-run` (feature `cli`): clap's usage errors
//! as exactly one line, built from clap's error kind and context rather than its rendered text.

use clap::error::{ContextKind, ErrorKind};
use clap::ValueEnum;
use std::process::ExitCode;

/// Help and version output go to stdout as usual; every other clap error becomes one line, because
/// clap's own rendering spans several lines with a usage block.
pub fn clap_exit(e: clap::Error, bin: &str) -> ExitCode {
    match e.kind() {
        ErrorKind::DisplayHelp | ErrorKind::DisplayVersion => {
            print_quietly(&e);
            ExitCode::SUCCESS
        }
        ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand => {
            print_quietly(&e);
            ExitCode::FAILURE
        }
        _ => {
            eprintln!("error: {} (see {bin} --help)", usage_line(&e));
            ExitCode::FAILURE
        }
    }
}

/// Help text on stdout; a closed pipe (`cbem --help | head`) is no error worth a panic.
fn print_quietly(e: &clap::Error) {
    use std::io::Write;
    let _ = write!(std::io::stdout(), "{}", e.render());
}

/// One line from clap's error kind and context (the same words as clap's own first paragraph).
pub fn usage_line(e: &clap::Error) -> String {
    let ctx = |k: ContextKind| e.get(k).map(|v| v.to_string());
    let arg = ctx(ContextKind::InvalidArg).unwrap_or_default();
    let value = ctx(ContextKind::InvalidValue).unwrap_or_default();
    let msg = match e.kind() {
        ErrorKind::MissingRequiredArgument => {
            format!("the following required arguments were not provided: {arg}")
        }
        ErrorKind::InvalidValue if value.is_empty() => {
            format!("a value is required for '{arg}' but none was supplied")
        }
        ErrorKind::InvalidValue => {
            let mut m = format!("invalid value '{value}' for '{arg}'");
            if let Some(valid) = ctx(ContextKind::ValidValue) {
                m += &format!(" [possible values: {valid}]");
            }
            m
        }
        ErrorKind::ValueValidation => {
            let mut m = format!("invalid value '{value}' for '{arg}'");
            if let Some(source) = std::error::Error::source(e) {
                m += &format!(": {source}");
            }
            m
        }
        ErrorKind::UnknownArgument => format!("unexpected argument '{arg}' found"),
        ErrorKind::InvalidSubcommand => {
            let sub = ctx(ContextKind::InvalidSubcommand).unwrap_or_default();
            format!("unrecognized subcommand '{sub}'")
        }
        ErrorKind::ArgumentConflict => match ctx(ContextKind::PriorArg) {
            Some(prior) if prior != arg => {
                format!("the argument '{arg}' cannot be used with '{prior}'")
            }
            _ => format!("the argument '{arg}' cannot be used multiple times"),
        },
        ErrorKind::TooManyValues => {
            format!("unexpected value '{value}' for '{arg}' found; no more were expected")
        }
        ErrorKind::MissingSubcommand => {
            let sub = ctx(ContextKind::InvalidSubcommand).unwrap_or_default();
            format!("'{sub}' requires a subcommand but one was not provided")
        }
        // The remaining kinds carry no context worth quoting; clap's description of the kind
        // still says what went wrong.
        kind => kind.as_str().unwrap_or("invalid arguments").to_string(),
    };
    if let Some(suggested) = ctx(ContextKind::SuggestedArg) {
        return format!("{msg}; did you mean '{suggested}'?");
    }
    msg
}

/// Dataset layouts (`--format`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FormatArg {
    /// US3D track-2: `*_LEFT_RGB.tif`, `*_RIGHT_RGB.tif`, optional `*_LEFT_DSP.tif`.
    Us3d,
    /// WHU-Stereo: `left/`, `right/`, `disp/`.
    Whu,
    /// `left/`, `right/`, optional `disp/` with equal file stems.
    Folder,
    /// SceneFlow: `frames_cleanpass/` or `frames_finalpass/`, `disparity/`.
    Sceneflow,
}

impl FormatArg {
    /// The dataset layout.
    pub fn format(self) -> crate::dataset::Format {
        use crate::dataset::Format;
        match self {
            FormatArg::Us3d => Format::Us3d,
            FormatArg::Whu => Format::Whu,
            FormatArg::Folder => Format::Folder,
            FormatArg::Sceneflow => Format::SceneFlow,
        }
    }

    /// The name saved in run configurations.
    pub fn name(self) -> String {
        self.format().to_string()
    }
}
