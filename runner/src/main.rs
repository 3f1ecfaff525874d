//! `cbem-run` entry point: every failure ends as one `error: ...` line on stderr and exit code 1.

use clap::error::{ContextKind, ErrorKind};
use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    let cli = match cbem_runner::cli::Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => return clap_exit(e),
    };
    match cbem_runner::cli::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", cbem_runner::cli::message(&e));
            ExitCode::FAILURE
        }
    }
}

/// Help and version output go to stdout as usual; every other clap error becomes one line, because
/// clap's own rendering spans several lines with a usage block.
fn clap_exit(e: clap::Error) -> ExitCode {
    match e.kind() {
        ErrorKind::DisplayHelp | ErrorKind::DisplayVersion => {
            print!("{}", e.render());
            ExitCode::SUCCESS
        }
        ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand => {
            print!("{}", e.render());
            ExitCode::FAILURE
        }
        _ => {
            eprintln!("error: {} (see cbem-run --help)", clap_message(&e));
            ExitCode::FAILURE
        }
    }
}

/// One line from clap's error kind and context (the same words as clap's own first paragraph).
fn clap_message(e: &clap::Error) -> String {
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
