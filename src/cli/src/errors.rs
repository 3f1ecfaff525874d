//! The CLI's side of errors: the libraries' errors as one line, with the flag that fixes them
//! where there is one (clap's usage errors: `cbem_core::cli`).

use cbem_train::Error as TrainError;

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
