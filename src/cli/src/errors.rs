//! The CLI's side of errors: the libraries' errors as one line, with the flag that fixes them
//! where there is one, and clap's own errors as one line from their kind and context.

use cbem_train::Error as TrainError;
use clap::error::{ContextKind, ContextValue, ErrorKind};
use std::error::Error as _;
use std::process::ExitCode;

/// The library's message, plus the command-line hint that goes with its variant.
fn with_hint(e: &anyhow::Error) -> String {
    let msg = e.to_string();
    match e.downcast_ref::<TrainError>() {
        Some(TrainError::RunExists { .. }) => {
            format!("{msg}; pass --resume to continue it or choose another --out")
        }
        Some(TrainError::ConfigChanged { .. }) => format!("--resume: {msg}"),
        Some(TrainError::NeedsLabelled) => format!("{msg} (--labelled)"),
        _ => msg,
    }
}

/// The error and those of its causes that it does not already spell out, on one line.
pub fn one_line(e: &anyhow::Error) -> String {
    let mut msg = with_hint(e);
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !msg.contains(&c) {
            msg = format!("{msg}: {c}");
        }
    }
    msg.replace('\n', " ")
}

fn context(e: &clap::Error, kind: ContextKind) -> Option<String> {
    match e.get(kind)? {
        ContextValue::String(s) => Some(s.clone()),
        ContextValue::Strings(v) => Some(v.join(", ")),
        ContextValue::StyledStr(s) => Some(s.to_string()),
        ContextValue::StyledStrs(v) => Some(
            v.iter()
                .map(|s| s.to_string())
                .collect::<Vec<_>>()
                .join(", "),
        ),
        ContextValue::Number(n) => Some(n.to_string()),
        _ => None,
    }
}

/// One line for a usage error, built from clap's error kind and context.
pub fn clap_line(e: &clap::Error) -> String {
    let arg = context(e, ContextKind::InvalidArg);
    let value = context(e, ContextKind::InvalidValue);
    let valid = context(e, ContextKind::ValidValue);
    let mut msg = match (e.kind(), &arg, &value) {
        (ErrorKind::InvalidValue, Some(a), Some(v)) => format!("invalid value '{v}' for '{a}'"),
        (ErrorKind::ValueValidation, Some(a), Some(v)) => {
            let why = e.source().map(|s| format!(": {s}")).unwrap_or_default();
            format!("invalid value '{v}' for '{a}'{why}")
        }
        (ErrorKind::UnknownArgument, Some(a), _) => format!("unexpected argument '{a}'"),
        (ErrorKind::InvalidSubcommand, _, _) => format!(
            "unrecognized subcommand '{}'",
            context(e, ContextKind::InvalidSubcommand).unwrap_or_default()
        ),
        (ErrorKind::MissingRequiredArgument, Some(a), _) => {
            format!("missing required argument(s): {a}")
        }
        (ErrorKind::ArgumentConflict, Some(a), _) => format!(
            "'{a}' cannot be used with '{}'",
            context(e, ContextKind::PriorArg).unwrap_or_default()
        ),
        (kind, Some(a), _) => format!("{kind} ('{a}')"),
        (kind, None, _) => kind.to_string(),
    };
    if let Some(v) = valid {
        msg = format!("{msg} (possible values: {v})");
    }
    msg
}

/// Prints help and version as clap does; any other parse error as one line, exit code 1.
pub fn clap_exit(e: clap::Error, bin: &str) -> ExitCode {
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
            eprintln!("error: {} (see {bin} --help)", clap_line(&e));
            ExitCode::FAILURE
        }
    }
}
