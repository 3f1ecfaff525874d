//! `cbem-run` entry point: every failure ends as one `error: ...` line on stderr and exit code 1.

use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    let cli = match cbem_runner::cli::Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => return cbem_core::cli::clap_exit(e, "cbem-run"),
    };
    match cbem_runner::cli::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", cbem_runner::cli::message(&e));
            ExitCode::FAILURE
        }
    }
}
